"""Label transfer: part labels carried over from the stored shapes, aligned to the new scan.

PartNet-like shapes of one category share a layout (lids on top, doors in front, legs at the
corners), so after the canonical frame (`pipeline.detectors.prototype.orient`) each point of a new
scan mostly has the label of the nearest point of a stored shape in the same place. Both clouds
are first scaled to their bounding boxes ([-1, 1] per axis: a wide cabinet and a narrow one then
put their doors at the same coordinates), then refined by a few ICP steps of a per-axis scale and
shift. Every stored shape (and its mirror in x: parts are mostly symmetric) votes; a shape that fits
the scan better (symmetric chamfer distance) votes more, and a point far from any stored point
votes little. The votes are per superpoint: the share of its sampled points' weight per class.

It is one member of the prototype's ensemble (with the MLP, kNN and LightGBM on superpoint
descriptors, `pipeline.ensemble`). Tried and dropped as an instance cue (two superpoints landing
on different instances of the best-fitting stored shapes = two instances): dev split seed 0,
StorageFurniture/Table/Oven/Refrigerator, mAP50 22.8 -> 24.4 at K=4 but 22.8 -> 22.1 at K=8, and
Bottle at K=1 43.7 -> 28.6 (stored bottles with a two-piece lid split test lids in two).

Own code over scipy's cKDTree: a few thousand points per shape need no registration pipeline.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

REF_POINTS = 2048  # points kept per stored shape (in the prompt)
PER_SUPERPOINT = 12  # points of each scan superpoint that vote
ICP_STEPS = 4
# Threads the alignments of one transfer run on (cKDTree's queries release the GIL): the proposal
# of a 50k-point scan that aligns it to 8 stored shapes and their mirrors took 0.47 s with one and
# 0.32 s with two (busy machine, interleaved). The votes are the same either way. 1: one after
# the other (the batch workers: pipeline.batch.one_thread).
ALIGN_THREADS = 2
TEMPERATURE = 0.02  # chamfer distance (box-normalized units) that costs a shape a factor e of its vote
BANDWIDTH = 0.08  # distance at which a point's vote falls to exp(-1/2)


@dataclass(frozen=True, eq=False)
class References:
    xyz: np.ndarray  # (R*P, 3) float32 box-normalized points of every stored shape
    cls: np.ndarray  # (R*P,) int32 class (0 = other, j + 1 = part j)
    key: np.ndarray  # (R*P,) int32 instance key (-1 = other), unique per shape
    start: np.ndarray  # (R + 1,) offsets of each shape's points


def box_normalized(xyz: np.ndarray, hull: np.ndarray | None = None) -> np.ndarray:
    """Points scaled to the bounding box of `hull` (default: the points), [-1, 1] per axis."""
    ref = xyz if hull is None else hull
    lo, hi = ref.min(axis=0), ref.max(axis=0)
    return (xyz - (lo + hi) / 2) / np.maximum((hi - lo) / 2, 1e-6)


def reference(xyz: np.ndarray, cls: np.ndarray, key: np.ndarray, seed: int = 0) -> tuple[np.ndarray, ...]:
    """One stored shape's subsample: box-normalized points, their class and instance key."""
    pick = np.random.default_rng(seed).permutation(len(xyz))[:REF_POINTS]
    pick.sort()
    return box_normalized(np.asarray(xyz, np.float64))[pick].astype(np.float32), cls[pick].astype(np.int32), key[pick].astype(np.int32)


def references(shapes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], seed: int = 0) -> References:
    """The references of several stored shapes, each shape's instance keys made unique."""
    xyz, cls, key, start = [], [], [], [0]
    for i, (p, c, k) in enumerate(shapes):
        a, b, kk = reference(p, c, k, seed + i)
        xyz.append(a)
        cls.append(b)
        key.append(np.where(kk >= 0, kk + (i << 20), -1).astype(np.int32))
        start.append(start[-1] + len(a))
    return References(np.concatenate(xyz), np.concatenate(cls), np.concatenate(key), np.asarray(start, np.int64))


def shape_references(shapes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]], seed: int = 0) -> dict[str, np.ndarray]:
    """The prompt tensors of stored shapes given as (xyz, sem, ins, confirmed): class 0 = other;
    a point the user never confirmed that was left as other gets -1 and teaches nothing."""
    rows = []
    for xyz, sem, ins, confirmed in shapes:
        sem = np.asarray(sem, np.int64)
        cls = sem + 1
        if confirmed is not None and np.shape(confirmed) == sem.shape:
            cls = np.where((sem < 0) & ~np.asarray(confirmed, bool), -1, cls)
        ins = np.asarray(ins if ins is not None else np.zeros(len(sem)), np.int64)
        rows.append((xyz, cls, np.where(sem >= 0, sem * 1000 + np.clip(ins, 0, 999), -1)))
    return as_tensors(references(rows, seed))


def sparse_references(shapes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]], classes: int, seed: int = 0) -> dict[str, np.ndarray]:
    """`shape_references` for sparse scans and scans without normals only (a store past the
    few-shot sizes, pipeline.ensemble.SPARSE_TRANSFER; dense scans too with DENSE_TRANSFER): also
    each class's `leave_one_out` trust, and the flag that tells them from the few-shot references."""
    t = shape_references(shapes, seed)
    trust = leave_one_out(from_tensors(t), classes)
    return {**t, "transfer_sparse": np.ones(1, np.int8), "transfer_trust": trust.astype(np.float32)}


def as_tensors(refs: References) -> dict[str, np.ndarray]:
    return {"transfer_xyz": refs.xyz, "transfer_cls": refs.cls, "transfer_key": refs.key, "transfer_start": refs.start}


def from_tensors(t: dict[str, np.ndarray]) -> References | None:
    if "transfer_xyz" not in t:
        return None
    return References(t["transfer_xyz"], t["transfer_cls"], t["transfer_key"], t["transfer_start"].astype(np.int64))


def voters(labels: np.ndarray, count: int, per: int = PER_SUPERPOINT, seed: int = 0) -> np.ndarray:
    """Indices of at most `per` seeded random points of each superpoint (every superpoint votes)."""
    order = np.random.default_rng(seed).permutation(len(labels))
    order = order[np.argsort(labels[order], kind="stable")]
    first = np.searchsorted(labels[order], np.arange(count))
    rank = np.arange(len(order)) - first[labels[order]]
    return np.sort(order[rank < per])


def _align(q: np.ndarray, r: np.ndarray, tree: cKDTree, fit: int = 0) -> tuple[np.ndarray, float]:
    """q under a per-axis scale and shift fitted by ICP onto r (both directions), and its chamfer;
    `fit` > 0: fitted on (and the chamfer of) every k-th point of q, at most `fit` of them, the
    rest moved alike (the fit's cost grows with the points, the shift and scale barely do)."""
    if 0 < fit < len(q):
        sub = q[:: -(-len(q) // fit)]
        _, chamfer, (scale, mu_s, mu_d) = _fit_align(sub, r, tree)
        return (q - mu_s) * scale + mu_d, chamfer
    moved, chamfer, _ = _fit_align(q, r, tree)
    return moved, chamfer


def _fit_align(q: np.ndarray, r: np.ndarray, tree: cKDTree) -> tuple[np.ndarray, float, tuple[np.ndarray, ...]]:
    """`_align` on all of q: moved q, its chamfer and the (scale, source mean, target mean)."""
    moved = q.copy()
    scale = np.ones(3)
    mu_s = mu_d = np.zeros(3)
    back = cKDTree(moved)
    for _ in range(ICP_STEPS):
        _, to_r = tree.query(moved)
        _, to_q = back.query(r)
        src = np.vstack([q, q[to_q]])
        dst = np.vstack([r[to_r], r])
        mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
        cs, cd = src - mu_s, dst - mu_d
        scale = np.clip((cs * cd).sum(axis=0) / np.maximum((cs * cs).sum(axis=0), 1e-12), 0.7, 1.4)
        moved = (q - mu_s) * scale + mu_d
        back = cKDTree(moved)
    d_r, _ = tree.query(moved)
    d_q, _ = back.query(r)
    return moved, float(d_r.mean() + d_q.mean()) / 2, (scale, mu_s, mu_d)


@dataclass(frozen=True, eq=False)
class Transfer:
    votes: np.ndarray  # (S, C) class shares per superpoint (rows of zeros: no stored point near)
    points: np.ndarray  # (V,) the voting points (indices into the scan)
    nearest: np.ndarray  # (F, V) per fit (a stored shape or its mirror), each voting point's nearest reference point
    weight: np.ndarray  # (F,) each fit's share of the vote


def transfer(
    refs: References, xyz: np.ndarray, hull: np.ndarray, labels: np.ndarray, count: int, classes: int, mirror: bool = True, fit: int = 0,
) -> Transfer:
    """Class shares per superpoint from the stored shapes (the scan already in their frame);
    `fit`: each alignment fitted on at most that many voting points (`_align`)."""
    pts = voters(labels, count)
    q = box_normalized(np.asarray(xyz, np.float64)[pts], np.asarray(hull, np.float64))

    def one(job: tuple[int, float]) -> tuple[np.ndarray, np.ndarray, float]:
        r, flip = job
        lo, hi = refs.start[r], refs.start[r + 1]
        target = refs.xyz[lo:hi].astype(np.float64) * np.array([flip, 1.0, 1.0])
        tree = cKDTree(target)
        moved, chamfer = _align(q, target, tree, fit)
        d, nn = tree.query(moved)
        return nn + lo, d, chamfer

    jobs = [(r, flip) for r in range(len(refs.start) - 1) for flip in ((1.0, -1.0) if mirror else (1.0,))]
    if ALIGN_THREADS > 1 and len(jobs) > 1:  # each alignment is independent: the same votes, in order
        with ThreadPoolExecutor(max_workers=ALIGN_THREADS) as pool:
            fits = list(pool.map(one, jobs))
    else:
        fits = [one(job) for job in jobs]
    near, dist, cost = zip(*fits)
    cost = np.asarray(cost)
    w = np.exp(-(cost - cost.min()) / TEMPERATURE)
    w /= w.sum()
    votes = np.zeros((len(pts), classes))
    for nn, d, wr in zip(near, dist, w):
        cls = refs.cls[nn]
        ok = cls >= 0  # -1: a point the user never confirmed as other teaches nothing
        np.add.at(votes, (np.flatnonzero(ok), cls[ok]), wr * np.exp(-0.5 * (d[ok] / BANDWIDTH) ** 2))
    per = np.zeros((count, classes))
    np.add.at(per, labels[pts], votes)
    per /= np.maximum(per.sum(axis=1, keepdims=True), 1e-12)
    return Transfer(per, pts, np.stack(near), w)


LOO_POINTS = 512  # points of each stored shape's reference that the others label in `leave_one_out`


def leave_one_out(refs: References, classes: int) -> np.ndarray:
    """(classes,) how well the transfer labels each class on the stored shapes themselves: each
    shape's reference, cut to LOO_POINTS seeded random points (a reference keeps its points in the
    scan's order, which may run part by part or view by view, so not its first ones; fewer points
    make the tune's 8 x 7 alignments cheap), labeled by the others' cut references (no mirror),
    the IoU of each class over all of them (0 for a class never seen; points of class -1 teach
    and count nothing)."""
    inter, union = np.zeros(classes), np.zeros(classes)
    shapes = len(refs.start) - 1
    if shapes < 2:
        return inter
    picks = [int(refs.start[i]) + np.sort(np.random.default_rng(i).permutation(int(refs.start[i + 1] - refs.start[i]))[:LOO_POINTS]) for i in range(shapes)]
    for i in range(shapes):
        rest = picks[:i] + picks[i + 1 :]
        keep = np.concatenate(rest)
        start = np.r_[0, np.cumsum([len(p) for p in rest])].astype(np.int64)
        others = References(refs.xyz[keep], refs.cls[keep], refs.key[keep], start)
        q = refs.xyz[picks[i]].astype(np.float64)
        votes = transfer(others, q, q, np.arange(len(q)), len(q), classes, mirror=False).votes
        pred, truth = votes.argmax(axis=1), refs.cls[picks[i]]
        ok = truth >= 0
        for c in range(classes):
            inter[c] += np.sum(ok & (pred == c) & (truth == c))
            union[c] += np.sum(ok & ((pred == c) | (truth == c)))
    return inter / np.maximum(union, 1)
