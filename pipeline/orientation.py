"""Which way is up: every scan is turned y-up before views, superpoints, proposals and the store
see it, and the turn is kept with the scan (Scan.rotation) so exports go back to the file's own
coordinates.

The turn for a z-up file is the one glTF and Blender use: a z-up point (x, y, z) becomes
(x, z, -y). Rotations here are 3x3 matrices acting on column vectors (p' = R p); a Scan stores
rows, so its points turn as xyz @ R.T.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.errors import ScanError
from pipeline.scan import Scan

UP_AXES = ("y", "-y", "z", "-z", "x", "-x")
_UP = {
    "y": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-y": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),  # half a turn about x
    "z": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),  # (x, y, z) -> (x, z, -y), glTF / Blender
    "-z": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),  # (x, y, z) -> (x, -z, y)
    "x": ((0, -1, 0), (1, 0, 0), (0, 0, 1)),  # (x, y, z) -> (-y, x, z)
    "-x": ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),  # (x, y, z) -> (y, -x, z)
}


def check_up(up: str) -> str:
    if up not in _UP:
        raise ScanError(f"up axis {up!r} is not one of {', '.join(UP_AXES)}")
    return up


def up_rotation(up: str) -> np.ndarray:
    """The rotation taking the `up` axis of a file to +y (identity for "y")."""
    return np.array(_UP[check_up(up)], np.float64)


def rotate90(axis: str) -> np.ndarray:
    """A quarter turn about x, y or z (right hand, counter-clockwise looking down the axis);
    "-x", "-y", "-z" turn the other way."""
    sign = -1.0 if axis.startswith("-") else 1.0
    name = axis.lstrip("-")
    if name not in ("x", "y", "z"):
        raise ScanError(f"rotation axis {axis!r} is not one of x, y, z, -x, -y, -z")
    i = "xyz".index(name)
    j, k = (i + 1) % 3, (i + 2) % 3
    r = np.zeros((3, 3))
    r[i, i] = 1.0
    r[k, j], r[j, k] = sign, -sign  # e_j -> sign * e_k
    return r


def check_rotation(r: object, where: str = "rotation") -> np.ndarray:
    """`r` as a proper rotation (3x3, orthonormal, determinant +1), or a one-line ScanError."""
    try:
        r = np.asarray(r, np.float64)
    except (TypeError, ValueError):
        raise ScanError(f"{where}: is not a 3x3 matrix of numbers") from None
    if r.shape != (3, 3) or not np.isfinite(r).all():
        raise ScanError(f"{where}: must be a 3x3 matrix of finite numbers, got shape {r.shape}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or not np.isclose(np.linalg.det(r), 1.0, atol=1e-6):
        raise ScanError(f"{where}: is not a rotation (orthonormal with determinant +1); mirror images are not allowed")
    return r


def reorient(scan: Scan, r: np.ndarray) -> Scan:
    """The scan turned by `r` about its center: points and normals turn, labels and point order
    stay, and scan.rotation composes (r @ old) so `original_xyz()` still gives the file's points."""
    r = check_rotation(r)
    if np.array_equal(r, np.eye(3)):
        return scan
    return replace(
        scan,
        xyz=(scan.xyz.astype(np.float64) @ r.T).astype(np.float32),
        normal=(scan.normal.astype(np.float64) @ r.T).astype(np.float32),
        rotation=r @ np.asarray(scan.rotation, np.float64),
    )


def manhattan_frames(normals: np.ndarray, weights: np.ndarray, count: int = 2, seeds: int = 6, steps: int = 10, inlier_deg: float = 25.0) -> np.ndarray:
    """(C, 3, 3) rotations F (rows: the scan's three dominant orthogonal surface directions, best
    first) such that `xyz @ F.T` lines the scan's flat faces up with the coordinate axes.

    Man-made objects are mostly boxes of flat faces meeting at right angles (a Manhattan frame),
    and PartNet's canonical frame is axis-aligned with them, so an arbitrarily rotated scan needs
    only this frame and then one of the 24 axis rotations. `normals` are sign-free plane normals
    (S, 3) with `weights` (S,) (a superpoint's points times its flatness): no file normals needed.
    Each seed direction (the heaviest normals, 20 degrees apart) with its heaviest near-
    perpendicular partner starts a frame, refined by weighted Kabsch on the normals within
    `inlier_deg` of an axis; frames score by the inlier weight."""
    n = np.asarray(normals, np.float64)
    w = np.asarray(weights, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    order = np.argsort(-w)
    picked: list[np.ndarray] = []
    for i in order:
        if len(picked) == seeds:
            break
        if all(abs(n[i] @ a) < np.cos(np.radians(20)) for a in picked):
            picked.append(n[i])
    frames, scores = [], []
    cos_in = np.cos(np.radians(inlier_deg))
    for a in picked:
        perp = np.abs(n @ a) < np.sin(np.radians(20))
        b = n[order[perp[order]][0]] if perp.any() else np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
        b = b - (b @ a) * a
        b /= np.linalg.norm(b)
        frame = np.stack([a, b, np.cross(a, b)])
        for _ in range(steps):
            coord = n @ frame.T
            axis = np.argmax(np.abs(coord), axis=1)
            value = coord[np.arange(len(n)), axis]
            inlier = np.abs(value) >= cos_in
            if not inlier.any():
                break
            target = np.eye(3)[axis] * np.sign(value)[:, None]
            mat = np.einsum("s,si,sj->ij", w * inlier, target, n)  # sum w t n^T
            u, _, vt = np.linalg.svd(mat)
            frame = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
        coord = np.abs(n @ frame.T).max(axis=1)
        frames.append(frame)
        scores.append(float(w @ (coord >= cos_in)))
    if not frames:
        return np.eye(3)[None]
    out: list[np.ndarray] = []
    for i in np.argsort(scores)[::-1]:  # distinct frames (up to the 24 axis rotations), best first
        if all(_axis_distance(frames[i], f) > 5.0 for f in out):
            out.append(frames[i])
        if len(out) == count:
            break
    return np.stack(out)


def _axis_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees between two frames up to a permutation and flip of the axes (0 = the same axes)."""
    m = np.abs(a @ b.T)  # |cos| between every pair of axes
    return float(np.degrees(np.arccos(np.clip(np.sort(m.max(axis=1))[0], -1, 1))))
