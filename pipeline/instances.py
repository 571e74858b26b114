"""Instances apart: which adjacent same-part superpoints belong to one part instance.

Connected components of same-part superpoints join two doors of a cabinet or legs that touch a
stretcher into one instance, and mAP50 counts each such join as a miss. An edge classifier trained
on the stored shapes' own instance boundaries (issue 11, item 4) says, for every edge between two
superpoints of one part, whether both lie in one instance; superpoints are then merged by average
linkage (the pair of groups whose edges say "same" most on average first, while that mean is over
one half), so one wrongly "same" edge does not join two doors the way a connected component does.

An edge is described by where its two superpoints sit relative to each other and to the object's
mid-planes (doors meet at x = 0), how their normals and sizes differ, and the part.
"""

from __future__ import annotations

import numpy as np

from pipeline.superpoints import Superpoints, majority

POS, SIZE, NORMAL = slice(0, 3), 8, slice(21, 24)  # columns of pipeline.features.features
SAME = 0.5  # average-linkage threshold on P(same instance)
LEAST = 0.5  # a group under this share of its part's smallest stored instance is a fragment


def edge_features(x: np.ndarray, edges: np.ndarray, part: np.ndarray, parts: int) -> np.ndarray:
    """(E, F) float32 symmetric descriptors of edges (u, v) between superpoints of `part` (index >= 0)."""
    u, v = edges[:, 0], edges[:, 1]
    pu, pv = x[u, POS], x[v, POS]
    nu, nv = x[u, NORMAL], x[v, NORMAL]
    su, sv = x[u, SIZE], x[v, SIZE]
    onehot = np.eye(parts + 1)[np.clip(part[u], 0, parts)]
    return np.hstack(
        [
            np.abs(pu - pv), pu * pv, np.abs(pu + pv) / 2, (nu * nv).sum(axis=1, keepdims=True),
            np.abs(su - sv)[:, None], np.maximum(su, sv)[:, None], onehot,
        ]
    ).astype(np.float32)


def instance_targets(sp: Superpoints, sem: np.ndarray, ins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S,) majority part (-1 other) and majority instance key per superpoint of a labeled shape."""
    key = np.where(sem >= 0, sem.astype(np.int64) * 100_003 + np.maximum(ins, 0), -1)
    return majority(sp.labels, sem, sp.count), majority(sp.labels, key, sp.count)


def edge_samples(x: np.ndarray, sp: Superpoints, part: np.ndarray, key: np.ndarray, parts: int) -> tuple[np.ndarray, np.ndarray]:
    """Training rows: every edge between two superpoints of one part; class 1 = one instance."""
    e = sp.edges.astype(np.int64)
    keep = (part[e[:, 0]] >= 0) & (part[e[:, 0]] == part[e[:, 1]]) if e.size else np.zeros(0, bool)
    e = e[keep]
    return edge_features(x, e, part, parts), (key[e[:, 0]] == key[e[:, 1]]).astype(np.int64)


def typical_sizes(sem: np.ndarray, ins: np.ndarray, parts: int) -> list[list[float]]:
    """Per part, the fractions of the shape's points in each of its instances (for `group`)."""
    out: list[list[float]] = [[] for _ in range(parts)]
    for j in range(parts):
        mine = sem == j
        if mine.any():
            out[j] += list(np.unique(ins[mine], return_counts=True)[1] / len(sem))
    return out


SHARE_STEP = 0.05  # stored instance shares are kept on a log2 grid this fine (a prompt's meta stays short)
SHARES_KEY = "instance_shares"  # prompt.meta[SHARES_KEY]: {part name: [share, ...]}


def instance_shares(shapes: list[tuple[np.ndarray, np.ndarray | None]], parts) -> dict[str, list[float]]:
    """{part name: the shares of their shape's points that the stored instances of the part hold, one
    per instance}, for a prompt's meta (region clicks pick a region of such a size: pipeline.region.SIZE_TOL);
    `shapes`: (sem, ins) per stored shape, sem indexing `parts`."""
    out: dict[str, list[float]] = {str(p): [] for p in parts}
    for sem, ins in shapes:
        sem = np.asarray(sem)
        for j, found in enumerate(typical_sizes(sem, np.asarray(ins if ins is not None else np.zeros(len(sem))), len(parts))):
            out[str(parts[j])] += [round(float(2.0 ** (SHARE_STEP * round(np.log2(f) / SHARE_STEP))), 8) for f in found if f > 0]
    return {p: sorted(v) for p, v in out.items() if v}


def shares_of(prompt, parts) -> dict[int, np.ndarray]:
    """{index into `parts`: the stored instance shares a prompt carries for it} ({} for a prompt
    without them, e.g. one tuned before they were kept, or another detector's)."""
    meta = getattr(prompt, "meta", None) or {}
    return _by_index(meta.get(SHARES_KEY), parts)


def stored_shares(shapes: list[tuple[np.ndarray, np.ndarray | None]], parts, asked=None) -> dict[int, np.ndarray]:
    """What `shares_of(prompt, asked)` reads from a prompt tuned on `shapes` ((sem, ins) each, sem
    indexing `parts`; `asked` defaults to `parts`), without tuning one: the sizes a session gets
    (`EditSession.set_sizes`) in the dev tools and benchmarks that need a store's sizes but no detector."""
    return _by_index(instance_shares(shapes, parts), parts if asked is None else asked)


def _by_index(table, parts) -> dict[int, np.ndarray]:
    """A meta table {part name: [share, ...]} by index into `parts`, dropping malformed entries."""
    if not isinstance(table, dict):
        return {}
    out = {}
    for j, p in enumerate(parts):
        v = table.get(str(p))
        if isinstance(v, list) and v and all(isinstance(f, (int, float)) and f > 0 for f in v):
            out[j] = np.asarray(v, np.float64)
    return out


def smallest_instances(shapes: list[tuple[np.ndarray, np.ndarray | None]], parts: int) -> np.ndarray:
    """(parts,) float32 per part, the smallest instance of the stored shapes (share of its
    shape's points; 0 = the part was never stored). `shapes`: (sem, ins) per shape."""
    sizes = [typical_sizes(np.asarray(sem), np.asarray(ins if ins is not None else np.zeros(len(sem))), parts) for sem, ins in shapes]
    return np.array([min((f for s in sizes for f in s[j]), default=0.0) for j in range(parts)], np.float32)


def size_factor(part: np.ndarray, share: np.ndarray, least: np.ndarray, floor: float) -> np.ndarray:
    """(I,) factor in [0.05, 1] on each instance's score: an instance under `floor` of its part's
    smallest stored instance (`least`, per part) scores in proportion, so fragments rank below
    whole instances (mAP50 counts each fragment as a false positive; ranking them last costs
    little). Parts with no stored instance, and "other" (-1), keep 1."""
    limit = floor * np.r_[least, 0.0][np.where(part >= 0, part, len(least))]
    return np.where(limit > 0, np.clip(share / np.maximum(limit, 1e-12), 0.05, 1.0), 1.0)


def group(
    sp: Superpoints, pred: np.ndarray, same: np.ndarray | None = None, size: np.ndarray | None = None, least: np.ndarray | None = None
) -> np.ndarray:
    """(S,) instance id per superpoint, -1 for other. `same` is P(same instance) per edge of
    sp.edges (None: every same-part edge joins, i.e. connected components). With `size` (points
    per superpoint, as a fraction of the scan) and `least` (per part, the smallest plausible
    instance), a group below its part's least size joins the neighbour it is most linked to:
    the edge classifier alone cut doors into fragments (2 doors became up to 12)."""
    e = sp.edges.astype(np.int64)
    ok = (pred[e[:, 0]] >= 0) & (pred[e[:, 0]] == pred[e[:, 1]]) if e.size else np.zeros(0, bool)
    p = np.ones(len(e)) if same is None else np.asarray(same, np.float64)
    e, p = e[ok], p[ok]
    root = np.arange(sp.count)
    # links between groups: (a, b) -> [sum of P(same), edge count]
    links: dict[tuple[int, int], list[float]] = {}
    for (a, b), q in zip(e.tolist(), p.tolist()):
        link = links.setdefault((a, b) if a < b else (b, a), [0.0, 0.0])
        link[0] += q
        link[1] += 1
    members = {i: [i] for i in range(sp.count)}
    while links:
        (a, b), (total, count) = max(links.items(), key=lambda kv: kv[1][0] / kv[1][1])
        if total / count <= SAME:
            break
        # merge b into a; b's links move to a, summed
        del links[(a, b)]
        for key in [k for k in links if b in k]:
            total_k, count_k = links.pop(key)
            other = key[0] if key[1] == b else key[1]
            merged = links.setdefault((a, other) if a < other else (other, a), [0.0, 0.0])
            merged[0] += total_k
            merged[1] += count_k
        root[members[b]] = a
        members[a] += members.pop(b)
    if size is not None and least is not None and p.size:
        root = _absorb_small(root, e, p, pred, size, least)
    ids, inverse = np.unique(np.where(pred >= 0, root, -1), return_inverse=True)
    out = inverse.ravel() - (1 if ids.size and ids[0] == -1 else 0)
    return np.where(pred >= 0, out, -1)


def _absorb_small(root: np.ndarray, e: np.ndarray, p: np.ndarray, pred: np.ndarray, size: np.ndarray, least: np.ndarray) -> np.ndarray:
    """Merge groups smaller than their part's least instance size into their most-linked
    neighbour (summed P(same)), the smallest first."""
    root = root.copy()
    part = np.full(len(root), -1)
    part[root] = pred  # every member of a group has the group's part
    while True:
        mass = np.bincount(root, weights=size, minlength=len(root))
        a, b = root[e[:, 0]], root[e[:, 1]]
        cross = a != b
        small = (part >= 0) & (mass > 0) & (mass < least[np.maximum(part, 0)])
        touching = np.unique(np.r_[a[cross & small[a]], b[cross & small[b]]])
        if touching.size == 0:
            return root
        g = touching[np.argmin(mass[touching])]
        out, back = cross & (a == g), cross & (b == g)
        uniq, inv = np.unique(np.r_[b[out], a[back]], return_inverse=True)
        root[root == g] = uniq[np.argmax(np.bincount(inv, weights=np.r_[p[out], p[back]]))]


# Contact between two superpoints: the share of the smaller one's cross-superpoint kNN pairs
# (k = CONTACT_K) that reach the other. Two doors side by side, stacked drawers or a lid on its
# box touch along a seam, a thin line of few point pairs; two pieces of one door share a long
# border. Measured on the dev split's StorageFurniture test shapes (true parts): same-instance
# edges have median 0.23, different-instance ones 0.02; cutting edges under CONTACT = 0.04 (and
# absorbing fragments under LEAST of the smallest stored instance) took mAP50 from 44.9 to 57.9
# (Box 35.7 -> 100, Camera 63.7 -> 67.3, Table 59.7 -> 59.7; 0.08: 57.5, 0.15: 45.2).
CONTACT = 0.04
CONTACT_K = 10


def contact(xyz: np.ndarray, sp: Superpoints, k: int = CONTACT_K) -> np.ndarray:
    """(E,) contact strength of each superpoint edge of sp.edges (0 = no kNN pair crosses it)."""
    from scipy.spatial import cKDTree

    e = sp.edges.astype(np.int64)
    if e.size == 0:
        return np.zeros(0)
    _, nn = cKDTree(xyz).query(xyz, k=k + 1, workers=2)
    a = np.repeat(sp.labels.astype(np.int64), k)
    b = sp.labels.astype(np.int64)[nn[:, 1:].ravel()]
    cross = a != b
    lo, hi = np.minimum(a[cross], b[cross]), np.maximum(a[cross], b[cross])
    n = sp.count
    pairs, counts = np.unique(lo * n + hi, return_counts=True)
    total = np.bincount(np.r_[lo, hi], minlength=n)
    key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
    at = np.clip(np.searchsorted(pairs, key), 0, max(len(pairs) - 1, 0))
    found = (pairs[at] == key) if len(pairs) else np.zeros(len(e), bool)
    strength = np.where(found, counts[at] / np.maximum(np.minimum(total[e[:, 0]], total[e[:, 1]]), 1), 0.0)
    return strength
