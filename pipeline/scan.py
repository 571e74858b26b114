"""The Scan: a colored point cloud in the unit sphere, with optional part labels.

Every loader ends in `make_scan`, so validation (NaN, empty, label lengths, the point limit,
colors as floats or bytes, missing normals) lives in one place.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pipeline.errors import ScanError

DEFAULT_POINT_LIMIT = 2_000_000
GRAY = np.array([160, 160, 160], dtype=np.uint8)


@dataclass(frozen=True, eq=False)
class Scan:
    """Points in the unit sphere, turned y-up; `(xyz @ rotation) * scale + center` gives the
    file's own coordinates (rotation: pipeline.orientation, identity unless the file was not y-up)."""

    xyz: np.ndarray  # (N, 3) float32, unit sphere
    rgb: np.ndarray  # (N, 3) uint8
    normal: np.ndarray  # (N, 3) float32, unit length
    sem: np.ndarray | None = None  # (N,) int32 index into parts, -1 = none
    ins: np.ndarray | None = None  # (N,) int32 part-instance id, -1 = none
    parts: tuple[str, ...] = ()
    category: str | None = None
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) float64
    scale: float = 1.0
    source: str = ""
    notices: tuple[str, ...] = ()  # things the user should be told (downsampled, no colors, ...)
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # (3, 3) file -> shown (y-up), p' = R p

    @property
    def n(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def labeled(self) -> bool:
        return self.sem is not None

    def original_xyz(self) -> np.ndarray:
        """Points back in the file's own coordinates (float64), for exports."""
        return (self.xyz.astype(np.float64) @ self.rotation) * self.scale + self.center

    def original_normal(self) -> np.ndarray:
        """Normals back in the file's own orientation (float32), for exports."""
        return (self.normal.astype(np.float64) @ self.rotation).astype(np.float32)

    def with_labels(self, sem: np.ndarray, ins: np.ndarray, parts: tuple[str, ...] | None = None) -> Scan:
        sem = np.asarray(sem, dtype=np.int32)
        ins = np.asarray(ins, dtype=np.int32)
        if sem.shape != (self.n,) or ins.shape != (self.n,):
            raise ScanError(f"{self.source}: label arrays have {sem.shape[0]}/{ins.shape[0]} entries for {self.n} points")
        return replace(self, sem=sem, ins=ins, parts=tuple(parts) if parts is not None else self.parts)

    def subset(self, idx: np.ndarray) -> Scan:
        """The scan restricted to `idx` (same transform)."""
        return replace(
            self,
            xyz=self.xyz[idx],
            rgb=self.rgb[idx],
            normal=self.normal[idx],
            sem=None if self.sem is None else self.sem[idx],
            ins=None if self.ins is None else self.ins[idx],
        )


KNN_NORMALS_MAX = 250_000  # above this many points, kNN queries cost seconds: use the voxel grid


def smallest_eigenvectors(cov: np.ndarray) -> np.ndarray:
    """Unit eigenvectors of the smallest eigenvalue of symmetric 3x3 matrices given as rows
    (xx, yy, zz, xy, xz, yz) of a (6, M) array: closed form (trigonometric eigenvalue, then the
    largest cross product of two rows of A - lambda I), ten times faster than batched eigh."""
    a11, a22, a33, a12, a13, a23 = np.asarray(cov, dtype=np.float64)
    q = (a11 + a22 + a33) / 3
    b11, b22, b33 = a11 - q, a22 - q, a33 - q
    p = np.sqrt((b11 * b11 + b22 * b22 + b33 * b33 + 2 * (a12 * a12 + a13 * a13 + a23 * a23)) / 6)
    safe_p = np.where(p > 0, p, 1.0)
    half_det = (b11 * (b22 * b33 - a23 * a23) - a12 * (a12 * b33 - a23 * a13) + a13 * (a12 * a23 - b22 * a13)) / (2 * safe_p**3)
    lam = q + 2 * p * np.cos(np.arccos(np.clip(half_det, -1.0, 1.0)) / 3 + 2 * np.pi / 3)
    d1, d2, d3 = a11 - lam, a22 - lam, a33 - lam
    crosses = (
        np.stack([a12 * a23 - a13 * d2, a13 * a12 - d1 * a23, d1 * d2 - a12 * a12]),
        np.stack([a12 * d3 - a13 * a23, a13 * a13 - d1 * d3, d1 * a23 - a12 * a13]),
        np.stack([d2 * d3 - a23 * a23, a23 * a13 - a12 * d3, a12 * a23 - d2 * a13]),
    )
    best, best_len = crosses[0], (crosses[0] ** 2).sum(axis=0)
    for c in crosses[1:]:
        length = (c**2).sum(axis=0)
        best = np.where(length > best_len, c, best)
        best_len = np.maximum(best_len, length)
    length = np.sqrt(best_len)
    ok = length > 0
    out = np.where(ok, best / np.where(ok, length, 1.0), np.array([[0.0], [0.0], [1.0]]))
    return out.T


def _covariances(moments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(count, sum x y z, sum xx yy zz xy xz yz) rows -> (count, covariance rows)."""
    count = np.maximum(moments[0], 1.0)
    mean = moments[1:4] / count
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    cov = np.stack([moments[4 + i] / count - mean[a] * mean[b] for i, (a, b) in enumerate(pairs)])
    return moments[0], cov


def _neighbourhood_normals(p: np.ndarray) -> np.ndarray:
    """PCA normals of (M, k, 3) neighbourhoods."""
    p = p - p.mean(axis=1, keepdims=True)
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    return smallest_eigenvectors(np.stack([np.einsum("mk,mk->m", p[:, :, a], p[:, :, b]) / p.shape[1] for a, b in pairs]))


def _knn_normals(xyz: np.ndarray, k: int) -> np.ndarray:
    _, nbr = cKDTree(xyz).query(xyz, k=k, workers=-1)
    return _neighbourhood_normals(xyz.astype(np.float64)[nbr])


def _voxel_keys(q: np.ndarray, dims: np.ndarray) -> np.ndarray:
    return (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]


def _unique_inverse(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.unique(key, return_inverse=True) for non-negative int64 keys, about twice as fast:
    the point index rides in the low bits, so a plain sort replaces the argsort."""
    n = len(key)
    bits = max(int(n - 1).bit_length(), 1)
    if n == 0 or int(key.max()).bit_length() + bits > 62:
        return np.unique(key, return_inverse=True)
    packed = (key << bits) | np.arange(n, dtype=np.int64)
    packed.sort()
    sorted_key = packed >> bits
    first = np.empty(n, bool)
    first[0] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=first[1:])
    inverse = np.empty(n, np.int64)
    inverse[packed & ((1 << bits) - 1)] = np.cumsum(first) - 1
    return sorted_key[first], inverse


def _voxel_size(x: np.ndarray, per_voxel: float, extent: float, seed: int, sample_size: int = 50_000) -> float:
    """Voxel side giving about `per_voxel` points per occupied voxel, calibrated on a random
    sample (on a surface, occupancy grows with density * side^2, so side scales by sqrt)."""
    rng = np.random.default_rng(seed)
    sample = x[rng.integers(0, len(x), sample_size)] if len(x) > sample_size else x
    shrink = np.sqrt(len(sample) / len(x))
    h = extent * np.sqrt(per_voxel / len(sample))
    low = sample.min(axis=0)
    for _ in range(8):
        q = np.floor((sample - low) / h).astype(np.int64)
        occupancy = len(sample) / len(np.unique(_voxel_keys(q, q.max(axis=0) + 1)))
        if abs(occupancy / per_voxel - 1) < 0.1:
            break
        h *= float(np.clip(np.sqrt(per_voxel / occupancy), 0.5, 2.0))
    return h * shrink


def _corner_block_normals(x: np.ndarray, h: float, min_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the PCA normal over the 2x2x2 voxels (side h) around its nearest voxel
    corner, a 2h cube with the point in its central half; and the points whose block holds
    fewer than `min_count` points.

    Moment sums per voxel are prefix-summed in key order, so each of the block's 4 (x, y)
    columns is one contiguous key range: 8 binary searches per corner, no per-point loop."""
    low = x.min(axis=0)
    half = ((x.astype(np.float32) - low.astype(np.float32)) * np.float32(2.0 / h)).astype(np.int32)  # half voxels, >= 0
    fine = (half >> 1) + 1
    corner = ((half + 1) >> 1) + 1  # the block of corner c is voxels c-1 and c on each axis
    dims = corner.max(axis=0).astype(np.int64) + 1
    keys, voxel = _unique_inverse(_voxel_keys(fine.astype(np.int64), dims))
    v = len(keys)
    cols = (None, x[:, 0], x[:, 1], x[:, 2], x[:, 0] * x[:, 0], x[:, 1] * x[:, 1], x[:, 2] * x[:, 2],
            x[:, 0] * x[:, 1], x[:, 0] * x[:, 2], x[:, 1] * x[:, 2])
    sums = np.zeros((10, v + 1))
    for i, c in enumerate(cols):
        sums[i, 1:] = np.bincount(voxel, c, minlength=v)
    prefix = np.ascontiguousarray(np.cumsum(sums, axis=1).T)
    corners, point_corner = _unique_inverse(_voxel_keys(corner.astype(np.int64), dims))
    block = np.zeros((len(corners), 10))
    for dx in (-1, 0):
        for dy in (-1, 0):
            top = corners + (dx * dims[1] + dy) * dims[2]  # voxel (cx+dx, cy+dy, cz); the range is cz-1..cz
            block += np.take(prefix, np.searchsorted(keys, top, side="right"), axis=0)
            block -= np.take(prefix, np.searchsorted(keys, top - 1, side="left"), axis=0)
    count, cov = _covariances(block.T)
    normal = smallest_eigenvectors(cov).astype(np.float32)[point_corner]
    return normal, np.flatnonzero((count < min_count)[point_corner])


def _grid_normals(xyz: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Normals for clouds too large for kNN: voxels holding about 3k/8 points each (a 2x2x2 block
    over a surface then holds about 1.5k); points whose block holds fewer than k/2 (sparse areas,
    borders) take kNN normals among themselves and a random sample of the cloud instead."""
    x = xyz.astype(np.float64)
    n = len(x)
    extent = float((x.max(axis=0) - x.min(axis=0)).max())
    if extent == 0:
        return np.tile(np.array([0.0, 0.0, 1.0], np.float32), (n, 1))
    per_voxel = max(3 * k / 8, 1.0)
    normal, sparse = _corner_block_normals(x, _voxel_size(x, per_voxel, extent, seed), max(k // 2, 3))
    if len(sparse):
        # Sparse points mostly neighbour each other; a random sample adds the dense context.
        sample = np.union1d(sparse, np.random.default_rng(seed).integers(0, n, min(n, 20_000)))
        _, nbr = cKDTree(x[sample]).query(x[sparse], k=min(k, len(sample)), workers=-1)
        normal[sparse] = _neighbourhood_normals(x[sample][nbr])
    return normal


NORMALS_K = 16  # neighbours of a PCA normal (superpoints.normals_estimated recomputes them)


def estimate_normals(xyz: np.ndarray, k: int = NORMALS_K) -> np.ndarray:
    """PCA normals (k nearest neighbours, or a voxel block above KNN_NORMALS_MAX points so a
    1M-point PLY loads in about a second), oriented away from the centroid."""
    n = xyz.shape[0]
    if n < 3:
        return np.tile(np.array([0, 0, 1], np.float32), (n, 1))
    normal = _knn_normals(xyz, min(k, n)) if n <= KNN_NORMALS_MAX else _grid_normals(xyz, k)
    flip = np.einsum("ni,ni->n", normal, xyz - xyz.mean(axis=0)) < 0
    normal[flip] *= -1
    return normal.astype(np.float32)


def _as_colors(rgb: np.ndarray, source: str) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 2 or rgb.shape[1] < 3:
        raise ScanError(f"{source}: colors must be (N, 3), got shape {rgb.shape}")
    rgb = rgb[:, :3]
    if rgb.dtype == np.uint8:
        return rgb.copy()
    rgb = rgb.astype(np.float64)
    if not np.isfinite(rgb).all():
        raise ScanError(f"{source}: colors contain NaN or infinite values")
    if rgb.size and rgb.max() <= 1.0:
        rgb = rgb * 255.0
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def make_scan(
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    normal: np.ndarray | None = None,
    sem: np.ndarray | None = None,
    ins: np.ndarray | None = None,
    parts: tuple[str, ...] | list[str] = (),
    category: str | None = None,
    source: str | Path = "",
    point_limit: int = DEFAULT_POINT_LIMIT,
    normalize: bool = True,
    seed: int = 0,
) -> Scan:
    """Validate raw arrays and build a Scan: the one door every loader goes through."""
    source = str(source)
    notices: list[str] = []
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ScanError(f"{source}: points must be (N, 3), got shape {xyz.shape}")
    if xyz.shape[0] == 0:
        raise ScanError(f"{source}: the file holds zero points")
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz).all(axis=1)).sum())
        raise ScanError(f"{source}: {bad} points have NaN or infinite coordinates; clean the file and load it again")
    n = xyz.shape[0]
    for name, arr in (("colors", rgb), ("normals", normal), ("semantic labels", sem), ("instance labels", ins)):
        if arr is not None and len(arr) != n:
            raise ScanError(f"{source}: {len(arr)} {name} for {n} points; the label/attribute file does not match this scan")
    if (sem is None) != (ins is None):
        if sem is None:
            raise ScanError(f"{source}: instance labels without semantic labels")
        ins = np.full(n, -1, np.int32)
    if n > point_limit:
        keep = np.sort(np.random.default_rng(seed).choice(n, point_limit, replace=False))
        notices.append(f"downsampled from {n:,} to {point_limit:,} points (the point limit)")
        xyz = xyz[keep]
        rgb = None if rgb is None else np.asarray(rgb)[keep]
        normal = None if normal is None else np.asarray(normal)[keep]
        sem = None if sem is None else np.asarray(sem)[keep]
        ins = None if ins is None else np.asarray(ins)[keep]
        n = point_limit
    center = xyz.mean(axis=0) if normalize else np.zeros(3)
    offset = xyz - center
    scale = float(np.sqrt(np.einsum("ij,ij->i", offset, offset).max())) if normalize else 1.0
    scale = scale or 1.0
    unit = (offset / scale).astype(np.float32)
    if rgb is None:
        colors = np.tile(GRAY, (n, 1))
        notices.append("the file has no colors: shown in neutral gray")
    else:
        colors = _as_colors(rgb, source)
    if normal is None:
        normals = estimate_normals(unit)
    else:
        normals = np.asarray(normal, dtype=np.float32)
        length = np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
        if not np.isfinite(normals).all() or (length < 1e-8).mean() > 0.5:
            normals = estimate_normals(unit)
        else:
            normals = normals / np.maximum(length, 1e-8)
    if sem is not None:
        sem = np.asarray(sem).astype(np.int32)
        ins = np.asarray(ins).astype(np.int32)
        if len(parts) and sem.max(initial=-1) >= len(parts):
            raise ScanError(f"{source}: semantic label {int(sem.max())} but only {len(parts)} part names")
    return Scan(
        xyz=unit,
        rgb=colors,
        normal=normals,
        sem=sem,
        ins=ins,
        parts=tuple(parts),
        category=category,
        center=center,
        scale=scale,
        source=source,
        notices=tuple(notices),
    )
