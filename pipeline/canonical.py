"""The canonical frame of a scan: the rotation that brings it into the frame of a category's stored shapes.

Scanners and CAD tools export z-up or any way round, and a few-shot detector trained on y-up
shapes labels a z-up scan as garbage (issue 11: 7.9 mIoU at K=8 against 60.6 upright). Nothing is
declared by the user: the scan is compared with reference clouds of the stored shapes under
candidate rotations: the 24 axis-aligned ones, and the 24 that map the scan's principal axes onto
each reference's (an arbitrarily rotated scan), each refined by a few ICP steps; the candidate
with the smallest symmetric chamfer distance wins. A scan already in the references' frame keeps
it unless another rotation fits clearly better (IDENTITY_MARGIN), so canonical input is not
disturbed by symmetric shapes whose flipped fit is about as good.

The clouds are centred on their centroid and scaled to unit RMS radius (both rotation invariant).
Own code, not open3d's registration: a few hundred points and 48 candidates need a vectorised
chamfer over one KD-tree per reference, not per-call pipelines.
"""

from __future__ import annotations

import itertools
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

REFERENCE_POINTS = 512  # points kept per reference cloud (in the prompt)
SCAN_POINTS = 512  # points of the scan compared with the references
ICP_STEPS = 8
IDENTITY_MARGIN = 0.9  # another rotation must fit at least 10% better than the scan as it lies
TOP = 4  # candidates refined by ICP per reference


def rotations24() -> np.ndarray:
    """(24, 3, 3): the proper rotations that permute and flip the axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.stack(out)


CUBE = rotations24()


def normalized(xyz: np.ndarray) -> np.ndarray:
    """Centred on the centroid, unit RMS radius (float64)."""
    p = np.asarray(xyz, np.float64)
    p = p - p.mean(axis=0)
    return p / max(float(np.sqrt((p * p).sum(axis=1).mean())), 1e-9)


def sample(xyz: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """A seeded random subset of at most `count` points, normalized."""
    p = normalized(xyz)
    if len(p) > count:
        p = p[np.sort(np.random.default_rng(seed).choice(len(p), count, replace=False))]
    return p


def principal_axes(p: np.ndarray) -> np.ndarray:
    """(3, 3) rows = principal directions, largest spread first, right-handed."""
    _, vec = np.linalg.eigh(np.cov(p.T))
    axes = vec[:, ::-1].T.copy()
    if np.linalg.det(axes) < 0:
        axes[2] *= -1
    return axes


def _chamfers(p: np.ndarray, p_tree: cKDTree, rots: np.ndarray, ref: np.ndarray, ref_tree: cKDTree) -> np.ndarray:
    """(C,) symmetric chamfer between `p @ R.T` and `ref` for every R in `rots`, two KD queries in all:
    the distance from ref to the rotated p is the distance from `ref @ R` to p."""
    c, n, m = len(rots), len(p), len(ref)
    d1, _ = ref_tree.query(np.einsum("cij,nj->cni", rots, p).reshape(-1, 3), k=1)
    d2, _ = p_tree.query(np.einsum("cji,mj->cmi", rots, ref).reshape(-1, 3), k=1)
    return (d1 * d1).reshape(c, n).mean(axis=1) + (d2 * d2).reshape(c, m).mean(axis=1)


def _icp(p: np.ndarray, rot: np.ndarray, tree: cKDTree, ref: np.ndarray, steps: int = ICP_STEPS) -> np.ndarray:
    """Refine a rotation (about the centroids, no translation) by point-to-point ICP (Kabsch)."""
    for _ in range(steps):
        _, idx = tree.query(p @ rot.T, k=1)
        u, _, vt = np.linalg.svd(p.T @ ref[idx])
        d = np.sign(np.linalg.det(vt.T @ u.T))
        rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rot


def candidates(p: np.ndarray, refs: Sequence[np.ndarray]) -> np.ndarray:
    """(C, 3, 3): the 24 axis-aligned rotations, and per reference the 24 that map the scan's
    principal axes onto the reference's."""
    own = principal_axes(p)
    return np.concatenate([CUBE, *(np.einsum("ji,cjk,kl->cil", principal_axes(r), CUBE, own) for r in refs)])


def estimate_rotation(xyz: np.ndarray, references: Sequence[np.ndarray], seed: int = 0) -> tuple[np.ndarray, float]:
    """(R, chamfer): `xyz @ R.T` lies in the references' frame; R is identity when nothing fits
    clearly better. References are normalized clouds (see `sample`); a candidate's score is its
    mean chamfer over all of them, so one odd reference does not decide."""
    refs = [np.asarray(r, np.float64) for r in references if len(r) >= 8]
    if not refs or len(xyz) < 8:
        return np.eye(3), float("nan")
    p = sample(xyz, SCAN_POINTS, seed)
    p_tree = cKDTree(p)
    trees = [cKDTree(r) for r in refs]
    cands = candidates(p, refs)
    scores = np.mean([_chamfers(p, p_tree, cands, r, t) for r, t in zip(refs, trees)], axis=0)
    refined = []
    for i in np.argsort(scores)[:TOP]:
        rot = cands[i]
        for r, t in zip(refs, trees):
            rot = _icp(p, rot, t, r, max(1, ICP_STEPS // len(refs)))
        refined.append(rot)
    refined.append(np.eye(3))
    final = np.mean([_chamfers(p, p_tree, np.stack(refined), r, t) for r, t in zip(refs, trees)], axis=0)
    best = int(np.argmin(final[:-1]))
    if final[best] >= IDENTITY_MARGIN * final[-1]:
        return np.eye(3), float(final[-1])
    return refined[best], float(final[best])


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees of the rotation a^T b (0 = same)."""
    c = (np.trace(a.T @ b) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))
