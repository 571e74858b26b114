"""Find the copies of a labeled part in the same scan ("Label copies").

CAD objects repeat their parts: four legs, mirrored doors, rows of drawers, oven knobs. Once one
instance is labeled, its copies are the places where the same geometry occurs again, translated
and turned about an axis or mirrored. The scans are axis-aligned, so the turns tried are the 48
signed axis permutations (rotations and mirrors; no axis is assumed up).

For each turn R, translations t = q - R p are Hough-voted over pairs of a template point p and a
free scan point q whose normals agree; the peaks are refined by translation-only ICP and scored
by the share of template points with a free scan point within NEAR spacings and an agreeing
normal. A copy's points are the free points within NEAR of the placed template (with agreeing
normals). Guards keep false copies out:
- size: the copy holds SIZE times the template's points or it is not one;
- context: a flat part matches anywhere on a larger flat panel. A placement whose border runs on
  smoothly into coplanar free points, where the template's border does not, is no copy (CONTEXT);
- apart and fill: copies of a solid do not overlap (APART: a drawer is not its own housing), and
  a copy fills its box as the template fills its own (FILL);
- colour: a copy's mean colour is near the template's (COLOR_GAP). Of 128 candidate placements from
  ground-truth templates on the tuning shapes (Table 1-6, StorageFurniture 1-8, Oven_101808 and
  _101917), the guards without colour kept 25-33 with 14-16 of them junk; with COLOR_GAP 20 and
  CONTEXT 0.45 they keep 17, 1 of them junk (`feat.py`).
Measured (fused PartNet-Mobility scans, 50k points):
- from ground-truth templates it finds real copies: Table_23372's legs (IoU 0.92 / 0.87 / 0.88)
  and its door's mirror (0.93), Table_26387's legs (0.95 / 0.94 / 0.94), mirrored doors
  (StorageFurniture_44781 0.91), Oven_101917's knobs (0.98 / 0.97 / 0.93); handles and most
  knobs (under ~100 points) are not found;
- the simulated annotator (app.annotator.COPIES; the press counted as a click; clicks include
  junk removals; `traj.py`, an earlier session's script that counts them, lost with its machine):
  from nothing, held-out set (Table 7, StorageFurniture 8, Refrigerator 4, Oven 4: 163 instances),
  COPIES off 1247 clicks (7.65 a instance) -> on 1190 (7.30): 23 presses; the legs of
  Table_26657 / _28164 / _32932 come as 3 copies at IoU 0.91-0.97 (-22 clicks each), but door
  copies at IoU 0.83 cost more to finish than a fresh door (StorageFurniture_45354 +5, _46120 +4).
  Tuning set (Table 1-6, StorageFurniture 1-8: 97 instances): off 754 (7.77) -> on 766 (7.90;
  earlier guards and pressing after every first instance: 785, 8.09). Store replays, 4+ stored
  (`rp.py`, an earlier session's store replay with settings reaching this module; `tests.replay` is its successor): Oven 154 -> 161,
  StorageFurniture 252 -> 264 (267 with copies on unlabeled points only), Refrigerator 138 -> 141,
  Table 672 -> 652 (its legs), Bottle 46 -> 46; mean of the five per instance 5.88 -> 5.95.
  The annotator presses after a first instance that reached the target in 3+ clicks
  (COPIES_DONE, COPIES_MIN_CLICKS: a leg capped at IoU 0.4-0.7 repeats badly, a door is 1-2
  clicks anyway); most presses still find nothing and cost a click. COPIES stays off: it
  gains on legs (from nothing on the held-out set, and Table with a store) and loses on doors
  and drawers (Oven, StorageFurniture, Refrigerator with a store); the lead's call.
- after walls/BAND (main 7aee14f; s8h12c; from nothing `traj.py $TUNE|$HELD COPIES=...`, store
  `MIN_STORED=4 ... rp.py CAP/C hand COPIES=...`; total clicks, presses and junk
  removals included): COPIES off: tuning 715 (97 instances), held-out 1110 (163); store Refrigerator
  112, Oven 142, StorageFurniture 180, Table 641 (1075). Pressing as before (COPIES=True alone):
  734, 1115; 115, 148, 201, 655 (1119). Most presses found nothing; a flat drawer front's press
  on Table_23372 made 9 junk copies on the body's back, bottom and side panels (all facing another
  way: FACING keeps them out) beside its one real copy; door copies at IoU 0.84-0.87 cost more to
  finish than a fresh door (Oven_101924's +19). With FACING 0.7 and the annotator's press
  conditions (app.annotator COPIES_POINTS, _COVERED, _LIKE, _FREE: no doors, tabletops or handles):
  tuning 714, held-out see app.annotator; store 113, 144, 182, 642 (1081: +6, each a press that
  found nothing: knobs, handles, a door). `finish_copies` (REPEAT_SOLVE, off): on the
  StorageFurniture store replays with the old press rule 201 -> 198 (a drawer copy 0.55 -> 0.71,
  a door 0.87 -> 0.89), from nothing one door 0.85 -> 0.59; not measured further.
- latency (`lat.py`, loaded machine): 0.77-0.95 s CPU on a 50k fused scan,
  0.68-0.76 s on a 300k demo scan (the search subsamples to WORK points).
Plain numpy and scipy's cKDTree: open3d's registration refines one pose at a time, and here
hundreds of candidate poses are scored at once.
"""

from __future__ import annotations

from itertools import permutations, product

import numpy as np
from scipy.spatial import cKDTree

NEAR = 2.5  # spacings: a template point is covered by a scan point this near
AGREE = 0.8  # cos: normals agree
COVER = 0.85  # share of template points covered for a copy
SIZE = (0.7, 1.4)  # copy points / template points
SAME = 0.7  # candidates whose boxes overlap this much are one place (only the best scored is tried)
APART = 0.3  # boxes of two copies (or a copy and the template) overlap at most this much
FILL = 0.15  # a copy may fill its box this much less than the template fills its own
CONTEXT = 0.45  # a copy's border may run on smoothly this much more often than the template's
COLOR_GAP = 20.0  # a copy's mean colour lies this near the template's (RGB 0-255, Euclidean)
FLAT = 0.8  # a template whose mean normal is this long faces one way (a drawer front, a door panel) ...
FACING = 0.7  # ... and its copies face that way too: their mean normals agree this much (cos; -2: off)
TEMPLATE = 300  # template points scored
ANCHORS = 40  # template points that vote
SAMPLE = 4000  # free points that vote
PEAKS = 12  # vote peaks kept per turn
VOTES = 0.3  # of those, refined: the ones with at least this share of the best peak's votes
WORK = 60_000  # free points searched at most (a larger scan is subsampled for the search)
EDGE = 0.9  # a point whose neighbours' mean normal is shorter than this lies on an edge or corner
MATCH = 0.15  # two points' neighbourhood mean normals this close (after the turn) may correspond
MIN_POINTS = 20  # a smaller instance has no reliable shape


def turns() -> np.ndarray:
    """(48, 3, 3): every signed axis permutation, the identity first."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1, -1), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            out.append(m)
    return np.array(out)


TURNS = turns()
_SIDE, _HALF = 1 << 12, 1 << 11  # vote cells per axis in a key (a scan spans far fewer)


def estimate_spacing(xyz: np.ndarray, sample: int = 2000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (on a sample of the points)."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(xyz), min(sample, len(xyz)), replace=False)
    d = cKDTree(xyz).query(xyz[pick], k=2)[0][:, 1]
    return float(np.median(d)) or 1e-3


def find_copies(
    xyz: np.ndarray,
    normal: np.ndarray,
    mask: np.ndarray,
    free: np.ndarray,
    spacing: float | None = None,
    seed: int = 0,
    rgb: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Boolean point masks, one per copy of the `mask` points found among the `free` points; the
    copies overlap neither `mask` nor each other, best first. With `rgb` (N, 3) a copy's mean
    colour must be within COLOR_GAP of the template's."""
    xyz = np.asarray(xyz, np.float64)
    normal = np.asarray(normal, np.float64)
    mask = np.asarray(mask, bool)
    free = np.asarray(free, bool) & ~mask
    if mask.sum() < MIN_POINTS or free.sum() < MIN_POINTS:
        return []
    rng = np.random.default_rng(seed)
    spacing = float(spacing) if spacing else estimate_spacing(xyz, seed=seed)
    near = NEAR * spacing
    inst = np.flatnonzero(mask)
    tpl = inst if len(inst) <= TEMPLATE else rng.choice(inst, TEMPLATE, replace=False)
    center = xyz[inst].mean(axis=0)
    p, pn = xyz[tpl] - center, normal[tpl]
    pool = np.flatnonzero(free)
    work = pool if len(pool) <= WORK else rng.choice(pool, WORK, replace=False)
    work_spacing = spacing * np.sqrt(len(pool) / len(work))  # the subsample's own spacing (surface)
    tree = cKDTree(xyz[work])
    rate = len(work) / len(pool)  # the template's signature from its own points, as dense as the search's
    own = inst if rate >= 1 else rng.choice(inst, max(int(rate * len(inst)), min(len(inst), 16)), replace=False)
    shape_p = _mean_normals(cKDTree(xyz[own]), normal[own], xyz[tpl])
    edgy = np.flatnonzero(np.linalg.norm(shape_p, axis=1) < EDGE)  # anchors on edges and corners vote
    if len(edgy) < 5:
        edgy = np.arange(len(tpl))
    anchors = rng.choice(edgy, min(ANCHORS, len(edgy)), replace=False)
    vote = work if len(work) <= 4 * SAMPLE else rng.choice(work, 4 * SAMPLE, replace=False)
    shape_q = _mean_normals(tree, normal[work], xyz[vote])
    keep = np.linalg.norm(shape_q, axis=1) < EDGE
    vote, shape_q = vote[keep], shape_q[keep]
    if len(vote) > SAMPLE:
        pick = rng.choice(len(vote), SAMPLE, replace=False)
        vote, shape_q = vote[pick], shape_q[pick]
    q = xyz[vote]
    bin_size = max(2.0 * spacing * np.sqrt(len(pool) / max(len(vote), 1)), 2 * near)
    sq_q = (shape_q**2).sum(axis=1)
    peaks = []  # (votes, turn, cell centre)
    for k, turn in enumerate(TURNS):
        pa, sa = p[anchors] @ turn.T, shape_p[anchors] @ turn.T
        dist2 = (sa**2).sum(axis=1)[:, None] + sq_q[None] - 2 * sa @ shape_q.T
        a, b = np.nonzero(dist2 < MATCH**2)
        if not len(a):
            continue
        cell = np.floor((q[b] - pa[a]) / bin_size).astype(np.int64) + _HALF  # cells as one int64 key
        key = (cell[:, 0] * _SIDE + cell[:, 1]) * _SIDE + cell[:, 2]
        key = np.unique(a * _SIDE**3 + key) % _SIDE**3  # one vote per anchor and cell
        keys, counts = np.unique(key, return_counts=True)
        for j in np.argsort(-counts)[:PEAKS]:
            if counts[j] < max(3, 0.2 * len(anchors)):
                break
            c = np.array([keys[j] // _SIDE**2, keys[j] // _SIDE % _SIDE, keys[j] % _SIDE]) - _HALF
            peaks.append((int(counts[j]), k, (c + 0.5) * bin_size))
    candidates = []  # (score, turn, t)
    top = max((v for v, _, _ in peaks), default=0)
    for votes, k, t0 in peaks:
        if votes < VOTES * top:
            continue
        t1, score = _refine(tree, xyz[work], normal[work], p @ TURNS[k].T, pn @ TURNS[k].T, t0, near, work_spacing)
        if score >= COVER:
            candidates.append((score, k, t1))
    return _accept(xyz, normal, mask, free, inst, candidates, spacing, near, rgb)


def _mean_normals(tree, normals, at, k: int = 16) -> np.ndarray:
    """The mean normal of each point's k nearest searched points: a unit vector on a flat face,
    shorter on an edge or corner, and it turns with the part (a rotation-equivariant signature)."""
    j = tree.query(at, k=min(k, tree.n))[1]
    return normals[j].mean(axis=1)


def _refine(tree, wx, wn, p, pn, t, near, work_spacing, steps: int = 4):
    """Translation-only ICP from `t`; returns (t, share of template points covered)."""
    reach = max(3 * near, 2 * work_spacing)
    for _ in range(steps):
        d, j = tree.query(p + t, distance_upper_bound=reach)
        ok = np.isfinite(d)
        ok[ok] &= np.einsum("ij,ij->i", wn[j[ok]], pn[ok]) > AGREE
        if ok.sum() < 0.3 * len(p):
            return t, 0.0
        t = t + _plane_step(wx[j[ok]] - (p[ok] + t), wn[j[ok]])
        reach = max(near, work_spacing)
    d, j = tree.query(p + t, distance_upper_bound=max(near, work_spacing * NEAR))
    ok = np.isfinite(d)
    ok[ok] &= np.einsum("ij,ij->i", wn[j[ok]], pn[ok]) > AGREE
    return t, float(ok.mean())


def _plane_step(residual: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The translation that best closes point-to-plane residuals (a long part slides along its
    axis under point-to-point matching; its end faces pin it here)."""
    a = np.einsum("ij,ik->jk", normals, normals)
    b = np.einsum("ij,ik,ik->j", normals, normals, residual)
    return np.linalg.solve(a + 1e-3 * np.trace(a) * np.eye(3), b)


def _accept(xyz, normal, mask, free, inst, candidates, spacing, near, rgb=None) -> list[np.ndarray]:
    """The copy masks of the candidates that pass the size and context guards, greedily best first."""
    base = inst if len(inst) <= 5000 else inst[:: len(inst) // 5000 + 1]
    center = xyz[inst].mean(axis=0)
    own_box = xyz[inst].min(axis=0), xyz[inst].max(axis=0)
    own = _continuation(xyz, normal, mask, spacing, *own_box)
    own_fill = _fill(xyz, mask, *own_box)
    colour = None if rgb is None else np.asarray(rgb, np.float64)
    facing = normal[inst].mean(axis=0)
    facing = facing / np.linalg.norm(facing) if np.linalg.norm(facing) >= FLAT else None
    taken = mask.copy()
    boxes = [(xyz[inst].min(axis=0) - near, xyz[inst].max(axis=0) + near)]  # the template's, then each copy's
    tried: list[tuple[np.ndarray, np.ndarray]] = []
    copies: list[np.ndarray] = []
    for score, k, t in sorted(candidates, key=lambda c: -c[0]):
        placed = (xyz[base] - center) @ TURNS[k].T + t
        placed_n = normal[base] @ TURNS[k].T
        lo, hi = placed.min(axis=0) - near, placed.max(axis=0) + near
        box = np.flatnonzero(free & ~taken & np.all((xyz >= lo) & (xyz <= hi), axis=1))
        if any(_overlap((lo, hi), other) > SAME for other in tried):
            continue  # the same place under another turn or peak, scored lower
        tried.append((lo, hi))
        if not len(box) or any(_overlap((lo, hi), other) > APART for other in boxes):
            continue
        d, j = cKDTree(placed).query(xyz[box], k=4, distance_upper_bound=near)
        hit = np.isfinite(d)
        agree = np.einsum("ij,ikj->ik", normal[box], placed_n[np.minimum(j, len(placed) - 1)]) > AGREE
        ok = np.any(hit & agree, axis=1)
        copy = np.zeros(len(xyz), bool)
        copy[box[ok]] = True
        if not SIZE[0] <= copy.sum() / len(inst) <= SIZE[1]:
            continue
        if colour is not None and np.linalg.norm(colour[copy].mean(axis=0) - colour[inst].mean(axis=0)) > COLOR_GAP:
            continue
        if facing is not None and normal[copy].mean(axis=0) @ facing < FACING * np.linalg.norm(normal[copy].mean(axis=0)):
            continue  # a flat part repeats facing its way (drawer fronts, doors), not on a panel round the corner
        if _fill(xyz, copy, lo + near, hi - near) < own_fill - FILL:
            continue
        if _continuation(xyz, normal, copy, spacing, lo + near, hi - near) > own + CONTEXT:
            continue
        copies.append(copy)
        boxes.append((lo, hi))
        taken |= copy
    return copies


def _overlap(a, b) -> float:
    """Shared volume of two boxes (lo, hi) over the smaller one's: two copies of a solid part do
    not occupy the same space (a drawer does not repeat as its own housing)."""
    side = np.clip(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]), 0, None)
    return float(np.prod(side) / min(np.prod(a[1] - a[0]), np.prod(b[1] - b[0])))


def _fill(xyz, mask, lo, hi) -> float:
    """Share of the scan's points inside the box [lo, hi] that belong to the region: a copy fills
    its box as the template fills its own (a drawer "matched" inside a tabletop does not)."""
    inside = np.all((xyz >= lo) & (xyz <= hi), axis=1)
    return float(mask[inside].mean()) if inside.any() else 0.0


def _continuation(xyz, normal, mask, spacing, lo, hi, sample: int = 300) -> float:
    """Share of a region's border points whose surface runs on past its box [lo, hi]: a point
    outside the box within NEAR spacings, on the same plane and facing the same way. (Outside the
    box, not just outside the region: a copy that missed a few of its own points must not count
    them as a surface running on.)"""
    reach = NEAR * spacing
    inside = np.flatnonzero(mask)
    out = np.flatnonzero(~np.all((xyz >= lo - 0.5 * spacing) & (xyz <= hi + 0.5 * spacing), axis=1))
    if not len(out) or not len(inside):
        return 0.0
    tree = cKDTree(xyz[out])
    d, _ = tree.query(xyz[inside], distance_upper_bound=reach)
    border = np.isfinite(d)
    if not border.any():
        return 0.0
    pts = inside[border]
    if len(pts) > sample:
        pts = pts[:: len(pts) // sample + 1]
    runs = 0
    for p, h in zip(pts, tree.query_ball_point(xyz[pts], reach)):
        o = out[np.asarray(h, np.int64)]
        flat = np.abs((xyz[o] - xyz[p]) @ normal[p]) < 0.3 * spacing
        runs += bool(np.any(flat & (normal[o] @ normal[p] > 0.95)))
    return runs / len(pts)


def finish_copies(
    graph, levels, xyz: np.ndarray, copies: list[np.ndarray], held: np.ndarray, free: np.ndarray, other: np.ndarray,
    logodds: np.ndarray | None = None, price: float | None = None, agree: float = 0.6, drop: bool = False,
) -> list[np.ndarray]:
    """Each copy as the region graph sees it: the region (pipeline.region.region) a click at the
    copy's core selects, at the template's size `price` (None: its own sweep), with the copy as a
    proposal's base (what a first click on a proposal gets), the template `held`, the other
    copies and `other` (N,) (other instances' weights) kept out, within the `free` points. So a
    copy's border follows the scan's creases rather than the placed template's. Where the solved
    region agrees with the copy under `agree` (IoU) the copy is kept as found (`drop`: left out)."""
    from pipeline.region import region

    out: list[np.ndarray] = []
    for k, copy in enumerate(copies):
        rest = [c for j, c in enumerate(copies) if j != k] + out
        mine = np.maximum(np.asarray(other, np.float64), held.astype(np.float64))
        if rest:
            mine[np.any(rest, axis=0)] = 1.0
        mask, _ = region(graph, levels, np.array([_core(xyz, copy)]), np.zeros(0, np.int64), copy, mine, logodds, price)
        allowed = free & ~held & (~np.any(out, axis=0) if out else True)
        mask &= allowed
        if (mask & copy).sum() / max((mask | copy).sum(), 1) >= agree:
            out.append(mask)
        elif not drop:
            out.append(copy & allowed)
    return [c for c in out if c.any()]


def _core(xyz: np.ndarray, mask: np.ndarray, sample: int = 2000) -> int:
    """The point of `mask` farthest from the points near it outside it: where a user clicks to
    mean the whole region."""
    idx = np.flatnonzero(mask)
    lo, hi = xyz[idx].min(axis=0), xyz[idx].max(axis=0)
    pad = 0.25 * float(np.max(hi - lo)) + 1e-6
    near = np.all((xyz >= lo - pad) & (xyz <= hi + pad), axis=1) & ~mask
    cand = idx if len(idx) <= sample else idx[:: len(idx) // sample + 1]
    if not near.any():
        return int(cand[np.argmin(np.linalg.norm(xyz[cand] - xyz[idx].mean(axis=0), axis=1))])
    return int(cand[np.argmax(cKDTree(xyz[near]).query(xyz[cand])[0])])
