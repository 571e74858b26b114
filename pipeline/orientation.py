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
