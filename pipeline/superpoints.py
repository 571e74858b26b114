"""Superpoints: a partition of the scan into small, geometrically and chromatically coherent pieces.

PartSLIP votes and groups per superpoint instead of per point, so a superpoint must not straddle
two parts. The partition is the official one: L0 cut pursuit (Landrieu & Obozinski) on the kNN
graph with features [normal, 0.3 * rgb] and edge weights (1 / (1 + d/mean(d) + f/mean(f)))^2,
via pycut-pursuit's `cp_d0_dist` (cut-pursuit-py ignores its regularization argument).

One measured deviation: the fitted values also carry the point position times POSITION_WEIGHT.
With exact mesh normals and flat material colors, two coplanar same-colored doors are one
constant region, so the official features alone leave them in one superpoint (purity 0.968 on
../shared/data/fused, under the 0.97 target); the position term bounds a superpoint's extent
(0.2: purity 0.98, about 1.5x the superpoints, +5% CPU). `position_weight=0` is the official cut.

Large scans (issue 14): cut pursuit costs about N^1.5, so a scan of more than CUT_POINTS points
is cut on a voxel subsample of that many, each sample's fit weighted by the points it stands for,
and every point then joins a superpoint of its nearest samples. Measured (`partslip bench
superpoints --dense 1000000 --shapes 12` on ../shared/data/raw): purity 0.9964 at 1M points vs
0.9964 on the same shapes' fused 50k scans; 3.1 s CPU per 1M-point scan (was ~35 s).
"""

from __future__ import annotations

import contextlib
import hashlib
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from pipeline.scan import Scan

COLOR_WEIGHT = 0.3  # relative weight of rgb/255 against the unit normal in the features
POSITION_WEIGHT = 0.2  # weight of xyz (unit sphere) in the fitted values, not in the edge weights
# Cut pursuit on one OpenMP thread: its partition depends on the thread count (2 threads and 1 gave
# different partitions of the same scan, moving eval scores by up to 2 points), and a superpoint
# cut must be the same for a given scan on every machine. One thread costs ~0.4 s on 100k points.
THREADS = 1
# Cut-pursuit effort: one k-means++ init, one partition-and-update pass per split and a 1e-2
# stopping tolerance instead of (3, 2, 1e-3) cost 40% less CPU in cut pursuit on a 100k-point
# scan (1.48 s vs 2.50 s, measured on the loaded 2-core machine) for the same purity (0.9941 vs
# 0.9951 over 10 fused shapes) and superpoint count.
CP_OPTIONS = {"kmpp_init_num": 1, "split_iter_num": 1, "cp_dif_tol": 1e-2}
# Cut pursuit costs about N^1.5 (1.1 s at 100k points, 23 s at 800k): larger scans are cut on a
# voxel subsample of CUT_POINTS points, and the other points join a superpoint of their ASSIGN_K
# nearest sampled points (measured: see compute_superpoints and `partslip bench superpoints`).
CUT_POINTS = 100_000
ASSIGN_K = 4
ASSIGN_CHUNK = 65_536
# kNN queries on 2 threads: each query point's answer is computed alone, so the result is the
# same on any number of threads (unlike cut pursuit's).
KNN_WORKERS = 2
# Sparse scans (issue 11): below DENSE_POINTS points the merge size (min_size) shrinks with the
# point count, down to SPARSE_MIN_SIZE: a piece of a surface holds fewer points the sparser the
# scan (scans are unit-sphere normalized: the count is the density), and with min_size=10 a
# 10k-point scan's handles were cut off their doors and then merged back. Majority-label
# ("oracle": each superpoint labeled with its true majority part) mIoU on the dev split's 16
# StorageFurniture test shapes: 84.3 at 50k, 59.4 at 10k; min_size 2 at 10k: 66.3. A smaller k
# at 10k lifted the oracle further ((k, min_size) = (6, 2) 77.0, (3, 2) 84.4) but the detector
# then labeled its fragments worse (StorageFurniture at 10k, K=8 seed 0: k=3 35.9, k=6 36.9,
# k=10 42.7 mIoU; pooled metric); re-measured with today's detector below (SPARSE_K). Lower reg did not help (0.022: oracle 60.4). Scans of DENSE_POINTS points or more
# are cut exactly as before.
DENSE_POINTS = 50_000
SPARSE_MIN_SIZE = 2
# ... and below DENSE_POINTS the kNN graph has SPARSE_K neighbours instead of k (h11n, with this
# session's detector): at 10k points 10 neighbours reach across a handle's standoff, so handles
# share superpoints with their doors. Oracle handle IoU (official, per shape) on the dev split's
# StorageFurniture test shapes at 10k: k=10 29.7, 6 53.9, 5 56.8, 4 65.3 (70.4 at 50k). The
# detector (K=8 seed 0, dev split, 10k copies; 58.2 canonical): k=10 50.4, 6 53.3, 4 54.2, 3 50.4
# mIoU; handle IoU 25 -> 52 at k=4. The 10k training variants are cut the same way.
SPARSE_K = 4
# Scans whose normals the loader estimated (pipeline.scan.estimate_normals; `normals_estimated`
# tells them) are cut with their normals weighted by ESTIMATED_NORMAL_WEIGHT (issue 11): PCA
# normals vary more than a file's on small curved parts and on fused panels, so the cut followed
# that noise (h11c: StorageFurniture_35059 199 superpoints with the file's normals, 540 with
# estimated ones, 290 at 0.3; Bottle_3615's lid 31, 116, 75). The prototype's training variant
# without normals is still cut at weight 1 (`pipeline.detectors.prototype.input_variants`), so
# scans with a file's normals are cut, described and labeled exactly as before.
ESTIMATED_NORMAL_WEIGHT = 0.3
ESTIMATED_SAMPLE = 200  # points whose normals `normals_estimated` recomputes
ESTIMATED_MATCH = 0.99999  # |cos| of a recomputed normal and the scan's that counts as the same
ESTIMATED_SHARE = 0.99  # share of the sample that must match


def is_sparse(n: int, dense_points: int = DENSE_POINTS) -> bool:
    """Whether a scan of n points is cut as a sparse one (`dense_points` 0: never)."""
    return 0 < dense_points and n < dense_points


def sparse_min_size(n: int, min_size: int, dense_points: int = DENSE_POINTS, least: int = SPARSE_MIN_SIZE) -> int:
    """The merge size for a scan of n points: `min_size` from `dense_points` points on, below it
    scaled by n / dense_points (at least `least`, never above `min_size`)."""
    if not is_sparse(n, dense_points):
        return min_size
    return min(min_size, max(least, round(min_size * n / dense_points)))


@dataclass(frozen=True, eq=False)
class Superpoints:
    labels: np.ndarray  # (N,) int32 superpoint id per point, 0..count-1, every id used
    edges: np.ndarray  # (E, 2) int32 pairs (u < v) of superpoints adjacent in the kNN graph

    @property
    def count(self) -> int:
        return int(self.labels.max()) + 1 if self.labels.size else 0


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    """Sorted distinct values: sort + mask, 70x faster than np.unique on 1M int64 keys (numpy 2.4)."""
    a = np.sort(a)
    return a[np.r_[True, a[1:] != a[:-1]]] if a.size else a


def knn_edges(xyz: np.ndarray, k: int = 10) -> np.ndarray:
    """Undirected kNN edges (E, 2) int64, u < v, sorted and unique (the forward-star order)."""
    n = xyz.shape[0]
    k = min(k, n - 1)
    if k < 1:
        return np.zeros((0, 2), np.int64)
    _, nbr = cKDTree(xyz).query(xyz, k=k + 1, workers=KNN_WORKERS)
    src = np.repeat(np.arange(n, dtype=np.int64), k + 1)
    dst = nbr.reshape(-1).astype(np.int64)
    keep = src != dst  # drops self (duplicate points may push self out of column 0)
    u, v = np.minimum(src[keep], dst[keep]), np.maximum(src[keep], dst[keep])
    key = _sorted_unique(u * n + v)
    return np.stack([key // n, key % n], axis=1)


def point_features(scan: Scan, normal_weight: float = 1.0) -> np.ndarray:
    """(N, 6) float32 [normal_weight * normal, 0.3 * rgb / 255]: what a superpoint is constant in."""
    normal = scan.normal if normal_weight == 1.0 else normal_weight * scan.normal
    return np.hstack([normal, COLOR_WEIGHT * scan.rgb.astype(np.float32) / 255.0]).astype(np.float32)


def normals_estimated(scan: Scan) -> bool:
    """Whether the scan carries the loader's estimated normals (`pipeline.scan.estimate_normals`,
    its kNN PCA, used up to KNN_NORMALS_MAX points) rather than its file's: recomputed on a seeded
    sample of ESTIMATED_SAMPLE points they all match (|cos| > ESTIMATED_MATCH). A file's normals
    match the PCA ones on flat faces too, never near creases: on the 129 dev-split scans of
    ../shared/data/fused at most 93% of the sample (Box_100162) match even to 0.999, while the
    loader's match on 100% to 0.99999, also on 10k-point scans (h11c). The scan does not record
    where its normals came from. Above KNN_NORMALS_MAX points (voxel-block normals) this says False."""
    from pipeline.scan import KNN_NORMALS_MAX, NORMALS_K, _neighbourhood_normals

    n = scan.n
    if n < 32 or n > KNN_NORMALS_MAX:
        return False
    key = scan_digest(scan)
    known = _ESTIMATED.get(key)  # the scene's cut asked first; each Propose asks again (the kNN costs ~30 ms at 50k points)
    if known is not None:
        return known
    idx = np.random.default_rng(0).choice(n, min(ESTIMATED_SAMPLE, n), replace=False)
    _, nbr = cKDTree(scan.xyz).query(scan.xyz[idx], k=min(NORMALS_K, n), workers=KNN_WORKERS)
    est = _neighbourhood_normals(scan.xyz.astype(np.float64)[nbr])
    answer = _ESTIMATED[key] = float(np.mean(np.abs(np.einsum("ni,ni->n", est, scan.normal[idx])) > ESTIMATED_MATCH)) >= ESTIMATED_SHARE
    while len(_ESTIMATED) > 64:
        with contextlib.suppress(KeyError):  # another thread may have evicted it first
            _ESTIMATED.pop(next(iter(_ESTIMATED)))
    return answer


_ESTIMATED: dict[str, bool] = {}  # normals_estimated's answers by the scan's points, normals and colors


def scan_digest(scan: Scan) -> str:
    """SHA-1 of the scan's points, normals and colors (what its cut depends on), remembered per
    scan object (scans are frozen): `normals_estimated` and `second_cut` key
    their caches by it, and each Propose asked both, so a 50k-point scan was hashed twice."""
    known = _DIGESTS.get(scan)
    if known is None:
        digest = hashlib.sha1()
        for a in (scan.xyz, scan.normal, scan.rgb):
            digest.update(np.ascontiguousarray(a).tobytes())
        known = _DIGESTS[scan] = digest.hexdigest()
    return known


_DIGESTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # scan_digest's, while the scan lives


SECOND_CUTS = 4  # scans whose second cut is remembered
_SECOND: OrderedDict[str, Superpoints] = OrderedDict()


def second_cut(scan: Scan, cut_with=None) -> Superpoints:
    """The scan cut with its normals at full weight (as the prototype's training variant without
    normals; it labels a scan with estimated normals on this cut too: `SECOND_CUT_SHARE`).
    Remembered per scan (SECOND_CUTS). `cut_with`: as compute_superpoints' (the preparation cuts a
    large scan in the cut worker)."""
    digest = scan_digest(scan)
    sp = _SECOND.get(digest)
    if sp is None:
        sp = _SECOND[digest] = compute_superpoints(scan, estimated_normal_weight=1.0, cut_with=cut_with)
        while len(_SECOND) > SECOND_CUTS:
            with contextlib.suppress(KeyError):  # another thread's Propose may have evicted it first
                _SECOND.popitem(last=False)
    return sp


def prepare_second_cut(scan: Scan, cut_with=None) -> bool:
    """Make the scan's `second_cut` now when its normals were estimated (the preparation's thread,
    after its superpoints: the first Propose on such a scan cost 1.2 s more for it), so Propose
    finds it remembered. Whether it did."""
    if not normals_estimated(scan):
        return False
    second_cut(scan, cut_with)
    return True


def edge_weights(xyz: np.ndarray, features: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(1 / (1 + d/mean(d) + f/mean(f)))^2: cheap to cut between far or dissimilar points."""
    d = np.linalg.norm(xyz[edges[:, 0]] - xyz[edges[:, 1]], axis=1)
    f = np.linalg.norm(features[edges[:, 0]] - features[edges[:, 1]], axis=1)
    w = 1.0 / (1.0 + d / max(float(d.mean()), 1e-12) + f / max(float(f.mean()), 1e-12))
    return (w * w).astype(np.float32)


def compute_superpoints(
    scan: Scan,
    reg: float = 0.05,
    k: int = 10,
    min_size: int = 10,
    position_weight: float = POSITION_WEIGHT,
    max_points: int = CUT_POINTS,
    dense_points: int = DENSE_POINTS,
    sparse_least: int = SPARSE_MIN_SIZE,
    sparse_k: int = SPARSE_K,
    estimated_normal_weight: float = ESTIMATED_NORMAL_WEIGHT,
    progress: Callable[[float, str], None] | None = None,
    cut_with: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None,
) -> Superpoints:
    """PartSLIP superpoints (official settings plus the position term): deterministic for a scan.

    Scans of more than `max_points` points are cut on a voxel subsample of about that many points
    and every point then joins the best-fitting superpoint among its nearest sampled points
    (`assign_to_samples`), so the cost grows linearly with the scan instead of as N^1.5.
    Scans of fewer than `dense_points` points merge smaller pieces (`sparse_min_size`) and cut on
    at most `sparse_k` neighbours (SPARSE_K). Scans with estimated normals (`normals_estimated`)
    weigh their normals by `estimated_normal_weight` (ESTIMATED_NORMAL_WEIGHT; 1: as a file's).
    `progress(fraction, text)` hears of each stage (the app's progress bar). `cut_with` runs
    `cut` (same arguments, same result; default: `cut` itself; the app's preparation passes
    pipeline.apart.cut_apart, which runs it in the cut worker process: cut pursuit holds the GIL).
    """
    report = progress or (lambda fraction, text: None)
    cut_with = cut_with or cut
    n = scan.n
    if n == 0:
        return Superpoints(np.zeros(0, np.int32), np.zeros((0, 2), np.int32))
    features = point_features(scan, estimated_normal_weight if estimated_normal_weight != 1.0 and normals_estimated(scan) else 1.0)
    values = np.hstack([features, position_weight * scan.xyz]) if position_weight else features
    if n <= max_points:
        report(0.0, f"superpoints of {n:,} points")
        kk = min(k, sparse_k) if is_sparse(n, dense_points) else k
        labels, edges = cut_with(scan.xyz, features, values, reg, kk, sparse_min_size(n, min_size, dense_points, sparse_least))
        report(1.0, "superpoints done")
        return Superpoints(labels, adjacency(labels, edges) if edges.size else np.zeros((0, 2), np.int32))
    report(0.0, f"sampling {max_points:,} of {n:,} points")
    grid = voxel_sample(scan.xyz, max_points)
    sample, represented = grid.idx, grid.counts
    report(0.1, f"superpoints of {sample.size:,} sampled points")
    # Each sample stands for the points of its voxel. Weighting its fit by that count times
    # sqrt(M/N) keeps the balance of fit (grows as N) and cut length (as sqrt(N)) that cut
    # pursuit on all N points would see: dense scans get finer superpoints, as they did when
    # cut whole (unweighted, a 1M-point scan was cut like a 100k one: dense-scan purity fell).
    weight = represented * np.sqrt(sample.size / n)
    sub_labels, sub_edges = cut_with(scan.xyz[sample], features[sample], values[sample], reg, k, min_size, weight)
    report(0.6, f"assigning {n:,} points to superpoints")
    # A point whose voxel and all 26 neighbouring voxels are sampled into one superpoint joins
    # it (its nearest samples lie there); only points near a boundary are matched by fit.
    labels = np.empty(n, np.int32)
    rest = np.arange(n)
    if grid.voxel is not None:
        settled = interior_voxels(grid, sub_labels)[grid.voxel]
        labels[settled] = sub_labels[grid.voxel[settled]]
        rest = np.flatnonzero(~settled)
    labels[rest] = assign_to_samples(scan.xyz, values, sample, sub_labels, points=rest)
    report(1.0, "superpoints done")
    # ids in order of each superpoint's first point of the whole scan; the adjacency is the
    # subsample graph's (a boundary between two superpoints is sampled on both sides)
    order = _relabel(labels)
    rank = np.zeros(int(sub_labels.max()) + 1, np.int32)
    rank[labels] = order
    return Superpoints(order, _sorted_pairs(rank[adjacency(sub_labels, sub_edges)], int(order.max()) + 1))


def sample_of_points(grid: VoxelSample, xyz: np.ndarray) -> np.ndarray:
    """(N,) int64 the sample standing for each point: its voxel's (the nearest sample off a grid)."""
    if grid.voxel is not None:
        return grid.voxel
    return cKDTree(xyz[grid.idx]).query(xyz, k=1, workers=KNN_WORKERS)[1].astype(np.int64)


def cut(
    xyz: np.ndarray,
    features: np.ndarray,
    values: np.ndarray,
    reg: float,
    k: int,
    min_size: int,
    vertex_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cut pursuit on the kNN graph of `xyz`, small pieces merged: (labels (N,) int32, edges (E, 2))."""
    from pycut_pursuit.cp_d0_dist import cp_d0_dist

    n = xyz.shape[0]
    edges = knn_edges(xyz, k)
    if edges.shape[0] == 0:
        return np.zeros(n, np.int32), edges
    weights = edge_weights(xyz, features, edges)
    first_edge = np.searchsorted(edges[:, 0], np.arange(n + 1)).astype(np.uint32)
    comp, _ = cp_d0_dist(
        values.shape[1],
        np.asfortranarray(values.T, dtype=np.float32),
        first_edge,
        edges[:, 1].astype(np.uint32),
        edge_weights=(reg * weights).astype(np.float32),
        vert_weights=None if vertex_weights is None else np.asarray(vertex_weights, np.float32),
        verbose=False,
        max_num_threads=THREADS,
        **CP_OPTIONS,
    )
    return merge_small(comp.astype(np.int64), edges, weights, min_size), edges


@dataclass(frozen=True, eq=False)
class VoxelSample:
    idx: np.ndarray  # (M,) sorted indices of the sampled points, one per occupied voxel
    counts: np.ndarray  # (M,) points in each sample's voxel
    voxel: np.ndarray | None  # (N,) which sample's voxel each point is in (None: not a grid)
    cells: np.ndarray | None  # (M, 3) integer voxel coordinates of each sample


def voxel_sample(xyz: np.ndarray, target: int) -> VoxelSample:
    """One point per occupied voxel, at most `target` of them (and near it).

    The voxel size is fitted to the target (a surface's occupied voxels grow as 1/size^2); the
    point kept in a voxel is its lowest-indexed one, so the sample depends on the scan alone.
    """
    n = xyz.shape[0]
    if n <= target:
        return VoxelSample(np.arange(n), np.ones(n, np.int64), None, None)
    lo = xyz.min(axis=0)
    extent = float((xyz.max(axis=0) - lo).max()) or 1.0
    size = extent / np.sqrt(target)
    if n > 8 * target:  # fit the size on every k-th point first (each voxel still holds several)
        size = _fit_voxel_size(xyz[:: n // (4 * target)] - lo, target, size)
    best = None
    for _ in range(8):
        cell = np.floor((xyz - lo) / size).astype(np.int64)
        dims = cell.max(axis=0) + 1
        key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        order, sorted_key = _stable_order(key)
        is_start = np.r_[True, sorted_key[1:] != sorted_key[:-1]]
        starts = np.flatnonzero(is_start)
        if starts.size <= target:
            best = (order, starts, is_start, cell)
            if starts.size >= 0.9 * target:
                break
            size *= max(np.sqrt(starts.size / target), 0.8)
        else:
            size *= max(np.sqrt(starts.size / target), 1.02)
    if best is None:  # did not get under the target (e.g. a line of points): thin evenly
        picked = np.linspace(0, n - 1, target).astype(np.int64)
        return VoxelSample(picked, np.diff(np.r_[picked, n]), None, None)
    order, starts, is_start, cell = best
    first, counts = order[starts], np.diff(np.r_[starts, n])  # per voxel, in key order
    rank = np.argsort(first)  # key order -> index order
    position = np.empty(rank.size, np.int64)
    position[rank] = np.arange(rank.size)
    voxel = np.empty(n, np.int64)
    voxel[order] = position[np.cumsum(is_start) - 1]
    return VoxelSample(first[rank], counts[rank], voxel, cell[first[rank]])


def _stable_order(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(stable argsort, sorted keys) of non-negative int64 keys: one plain sort of key * n + index
    (numpy's SIMD sort is ~10x faster than a stable argsort at 2M points)."""
    n = key.size
    if n and int(key.max()) < (2**62) // n:
        packed = np.sort(key * n + np.arange(n, dtype=np.int64))
        return packed % n, packed // n
    order = np.argsort(key, kind="stable")
    return order, key[order]


def _fit_voxel_size(xyz: np.ndarray, target: int, size: float) -> float:
    """A voxel size at which `xyz` (corner at 0) occupies 0.9-1.0 x `target` voxels."""
    for _ in range(8):
        cell = np.floor(xyz / size).astype(np.int64)
        dims = cell.max(axis=0) + 1
        count = _sorted_unique((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]).size
        if 0.9 * target <= count <= target:
            break
        size *= float(np.clip(np.sqrt(count / target), 0.8, 1.25)) if count < 0.9 * target else max(np.sqrt(count / target), 1.02)
    return size


def interior_voxels(grid: VoxelSample, labels: np.ndarray) -> np.ndarray:
    """(M,) True where every occupied voxel of the 26 around a sample's has its label."""
    cells = grid.cells
    dims = cells.max(axis=0) + 3  # room for the -1 / +1 neighbours after a shift by one
    key = lambda c: ((c[:, 0] + 1) * dims[1] + (c[:, 1] + 1)) * dims[2] + (c[:, 2] + 1)  # noqa: E731
    own = key(cells)
    order = np.argsort(own)
    sorted_keys = own[order]
    interior = np.ones(cells.shape[0], bool)
    for d in np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(-1, 3):
        if not d.any():
            continue
        probe = key(cells + d)
        at = np.minimum(np.searchsorted(sorted_keys, probe), sorted_keys.size - 1)
        found = sorted_keys[at] == probe
        interior &= ~found | (labels[order[at]] == labels)
    return interior


def assign_to_samples(
    xyz: np.ndarray,
    values: np.ndarray,
    sample: np.ndarray,
    sample_labels: np.ndarray,
    k: int = ASSIGN_K,
    points: np.ndarray | None = None,
) -> np.ndarray:
    """int32 labels of `points` (default all): each joins the superpoint, among those of its `k`
    nearest sampled points, whose mean value (normal, color, position: what cut pursuit fitted)
    is nearest its own.

    Nearest-sample alone would cut straight through a sampled voxel at a color or crease
    boundary; the fit decides there, while the k nearest samples keep every choice local.
    A sampled point is its own nearest sample and keeps its label.
    """
    points = np.arange(xyz.shape[0]) if points is None else np.asarray(points, np.int64)
    count = int(sample_labels.max()) + 1
    sums = np.zeros((count, values.shape[1]), np.float64)
    np.add.at(sums, sample_labels, values[sample])
    means = (sums / np.bincount(sample_labels, minlength=count)[:, None]).astype(np.float32)
    k = min(k, sample.size)
    labels = np.empty(points.size, np.int32)
    if not points.size:
        return labels
    _, nbr = cKDTree(xyz[sample]).query(xyz[points], k=k, workers=KNN_WORKERS)
    nbr = nbr.reshape(points.size, k)
    for start in range(0, points.size, ASSIGN_CHUNK):  # chunks bound the (chunk, k, D) temporary
        stop = min(start + ASSIGN_CHUNK, points.size)
        cand = sample_labels[nbr[start:stop]]  # (c, k) candidate superpoints
        miss = ((means[cand] - values[points[start:stop], None, :]) ** 2).sum(axis=2)
        miss[:, 0] = np.where(sample[nbr[start:stop, 0]] == points[start:stop], -1.0, miss[:, 0])
        labels[start:stop] = cand[np.arange(stop - start), miss.argmin(axis=1)]
    return labels


def _sorted_pairs(pairs: np.ndarray, count: int) -> np.ndarray:
    """Unordered pairs as sorted unique (u < v) rows, int32."""
    u, v = np.minimum(pairs[:, 0], pairs[:, 1]).astype(np.int64), np.maximum(pairs[:, 0], pairs[:, 1]).astype(np.int64)
    key = _sorted_unique(u * count + v)
    return np.stack([key // max(count, 1), key % max(count, 1)], axis=1).astype(np.int32)


def _relabel(labels: np.ndarray) -> np.ndarray:
    """Ids 0..S-1 in order of each superpoint's first point, so equal partitions get equal ids."""
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(first.size, np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    return rank[inverse].astype(np.int32)


def merge_small(labels: np.ndarray, edges: np.ndarray, weights: np.ndarray, min_size: int) -> np.ndarray:
    """Merge components of `min_size` points or fewer into the neighbour they are most tied to.

    "Most tied" = the largest total kNN edge weight to it, i.e. the nearest and most similar
    neighbouring component. Repeats until no small component has a neighbour left to join.
    """
    labels = _relabel(labels).astype(np.int64)
    while True:
        count = int(labels.max()) + 1
        size = np.bincount(labels, minlength=count)
        small = size <= min_size
        if not small.any():
            break
        a, b = labels[edges[:, 0]], labels[edges[:, 1]]
        cross = a != b
        a, b, w = a[cross], b[cross], weights[cross].astype(np.float64)
        # tie strength from each small component to every neighbour (both directions of an edge)
        src, dst, ww = np.concatenate([a, b]), np.concatenate([b, a]), np.concatenate([w, w])
        sel = small[src]
        tie = sparse.coo_matrix((ww[sel], (src[sel], dst[sel])), shape=(count, count)).tocsr()
        tie.sum_duplicates()
        has = np.diff(tie.indptr) > 0
        rows = np.flatnonzero(small & has)
        if rows.size == 0:
            break
        target = np.arange(count)
        best = np.asarray(tie[rows].argmax(axis=1)).ravel()
        # a pair of small components pointing at each other: the smaller id absorbs the other
        target[rows] = best
        mutual = (target[best] == rows) & (best > rows)
        target[best[mutual]] = best[mutual]
        # follow chains (a -> b -> c) to their end
        for _ in range(count):
            nxt = target[target]
            if np.array_equal(nxt, target):
                break
            target = nxt
        labels = _relabel(target[labels]).astype(np.int64)
    return labels.astype(np.int32)


def adjacency(labels: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Superpoint pairs (u < v) joined by at least one kNN edge, sorted, int32."""
    a, b = labels[edges[:, 0]].astype(np.int64), labels[edges[:, 1]].astype(np.int64)
    cross = a != b
    u, v = np.minimum(a[cross], b[cross]), np.maximum(a[cross], b[cross])
    s = int(labels.max()) + 1 if labels.size else 0
    key = _sorted_unique(u * s + v)
    return np.stack([key // max(s, 1), key % max(s, 1)], axis=1).astype(np.int32)


def majority(labels: np.ndarray, values: np.ndarray, count: int | None = None) -> np.ndarray:
    """(S,) the most frequent value among each superpoint's points (-1 counts as a value).

    Ties go to the smallest value, so the result is deterministic.
    """
    labels = labels.astype(np.int64)
    values = np.asarray(values).astype(np.int64)
    count = int(labels.max()) + 1 if count is None else count
    if labels.size == 0:
        return np.zeros(count, np.int64)
    vals, inverse = np.unique(values, return_inverse=True)
    pair, tally = np.unique(labels * vals.size + inverse, return_counts=True)
    sp, val = pair // vals.size, pair % vals.size
    order = np.lexsort((val, -tally, sp))  # per superpoint: most points first, then smallest value
    sp, val = sp[order], val[order]
    first = np.r_[True, sp[1:] != sp[:-1]]
    out = np.full(count, -1, np.int64)
    out[sp[first]] = vals[val[first]]
    return out


def transfer_labels(superpoints: Superpoints, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-point label arrays moved onto a new partition: each superpoint takes its majority.

    The arrays vote jointly (e.g. `sem, ins`), so a superpoint gets one consistent (part,
    instance) pair; used when the granularity slider re-cuts with another `reg`.
    """
    if not arrays:
        return ()
    stacked = np.stack([np.asarray(a).astype(np.int64) for a in arrays], axis=1)
    combos, key = np.unique(stacked, axis=0, return_inverse=True)
    winner = majority(superpoints.labels, key.ravel(), superpoints.count)
    per_point = combos[winner[superpoints.labels]]
    return tuple(per_point[:, i].astype(np.asarray(a).dtype) for i, a in enumerate(arrays))


def purity(superpoints: Superpoints, ins: np.ndarray) -> float:
    """Share of points whose superpoint's majority instance (-1 its own class) is their own."""
    if superpoints.labels.size == 0:
        return 1.0
    best = majority(superpoints.labels, ins, superpoints.count)
    return float((best[superpoints.labels] == np.asarray(ins)).mean())
