"""Region clicks: the whole part instance under a click, solved on the superpoint graph.

A click is a seed. The region is a minimum cut of the superpoint adjacency graph whose edge
capacities are summed point-level boundary affinities (normal change, concave creases weighted
more than convex ones, color contrast, gaps), so cutting along a crease or a gap is cheap and
cutting through a flat, uniform surface is dear. Positive clicks are tied to the region, negative
ones (Ctrl-clicks) to the outside; points of other instances cost more to take, points the
instance held before its first click (a proposal) cost less, and where a detector gives per-point
part probabilities their log-odds are added.

Which region? Without a detector nothing says how big a part is, so a size price `lam` per point
is swept over a geometric grid: the cut of each `lam` is the best region of that price, and the
regions are nested. The answer is the region that stays optimal over the widest range of prices
(the most stable one, as in MSER), not the seed alone (optimal for every large price) nor the
whole object (every small one). This needs no scale constant: a cabinet door and its handle are
both stable, and the handle's own seed picks it.

Below superpoint level: the superpoints on both sides of the chosen cut form a band; a point-level
cut inside it (its outer points tied to their side, seeds tied to theirs) moves the border inside
superpoints, so a superpoint the cut runs through is split along the weakest surface.

Graph cut (PyMaxflow) or a random walker (scipy sparse solve) give the superpoint region; see
METHOD for which is the default and why.
"""

from __future__ import annotations

from dataclasses import dataclass

import maxflow
import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from pipeline.scan import Scan
from pipeline.superpoints import Superpoints, knn_edges

CONCAVE = 10.0  # a concave crease (parts meet there) weighs this much more than a convex bend
BEND = 1.0  # affinity falls as exp(-BEND * (1 - cos angle)) across a convex bend
COLOR = 8.0  # ... and as exp(-COLOR * |rgb difference| / 255 / sqrt 3)
GAP = 2.0  # ... and as exp(-GAP * (d / median d - 1)) beyond the typical point spacing
OTHER = 1.0  # extra size price (in units of lam) of points held by another instance
BASE = 2.0  # size refund (in units of lam) of points the instance held before its clicks
PROB = 0.5  # weight of a detector's per-point log-odds, in affinity units per point
LAMBDAS = np.geomspace(1e-3, 3.0, 28)  # size prices swept, in affinity units per point
METHOD = "cut"  # "cut" or "walk"
CREASE = 0.05  # point edges below this affinity split a superpoint into atoms
MIN_ATOM = 5  # smaller pieces of a superpoint are specks, not atoms
STAY = 0.5  # point-level refinement: price per band point of leaving its side (affinity units)


@dataclass(frozen=True, eq=False)
class PointGraph:
    """The scan's kNN graph with a boundary affinity in (0, 1] per edge (1 = same smooth surface)."""

    edges: np.ndarray  # (E, 2) int64, u < v
    affinity: np.ndarray  # (E,) float64
    degree: np.ndarray  # (N,) float64, summed affinity of each point's edges

    @property
    def n(self) -> int:
        return len(self.degree)


@dataclass(frozen=True, eq=False)
class Level:
    """One granularity: superpoints split along the creases inside them ("atoms"), with the
    summed point affinities between adjacent atoms."""

    superpoints: Superpoints
    labels: np.ndarray  # (N,) int64 atom per point: a superpoint, or a piece of one between creases
    pairs: np.ndarray  # (P, 2) int64 adjacent atoms
    capacity: np.ndarray  # (P,) float64 summed affinity of the point edges between them
    size: np.ndarray  # (S,) float64 points
    volume: np.ndarray  # (S,) float64 summed point degree

    @property
    def count(self) -> int:
        return len(self.size)


def point_graph(scan: Scan, k: int = 10) -> PointGraph:
    """kNN edges and their affinities; computed once per scan."""
    edges = knn_edges(scan.xyz, k)
    u, v = edges[:, 0], edges[:, 1]
    x, n = scan.xyz.astype(np.float64), scan.normal.astype(np.float64)
    delta = x[v] - x[u]
    d = np.linalg.norm(delta, axis=1)
    cos = np.clip(np.einsum("ij,ij->i", n[u], n[v]), -1.0, 1.0)
    # concave: one point lies above the other's tangent plane (outward normals); robust at corners,
    # where the kNN edge runs diagonally and the normals' convergence test says convex
    concave = np.maximum(np.einsum("ij,ij->i", delta, n[u]), -np.einsum("ij,ij->i", delta, n[v])) > 0
    bend = BEND * (1.0 - cos) * np.where(concave, CONCAVE, 1.0)
    color = COLOR * np.linalg.norm(scan.rgb[u].astype(np.float64) - scan.rgb[v], axis=1) / (255.0 * np.sqrt(3.0))
    gap = GAP * np.maximum(d / max(float(np.median(d)), 1e-12) - 1.0, 0.0)
    affinity = np.exp(-(bend + color + gap))
    degree = np.bincount(u, affinity, scan.n) + np.bincount(v, affinity, scan.n)
    return PointGraph(edges, affinity, degree)


def atoms(graph: PointGraph, labels: np.ndarray, min_size: int = MIN_ATOM) -> np.ndarray:
    """(N,) pieces of each superpoint between its inner creases: the connected components of its
    points over edges with affinity >= CREASE; pieces under `min_size` points rejoin their
    superpoint's largest piece. So a cut can run through a superpoint that straddles a crease."""
    e = graph.edges
    keep = (labels[e[:, 0]] == labels[e[:, 1]]) & (graph.affinity >= CREASE)
    n = graph.n
    adj = sparse.coo_matrix((np.ones(int(keep.sum())), (e[keep, 0], e[keep, 1])), shape=(n, n))
    comp = connected_components(adj, directed=False)[1].astype(np.int64)
    size = np.bincount(comp)
    # per superpoint, its largest piece takes the specks
    order = np.lexsort((-size[comp], labels))
    first = np.r_[True, labels[order][1:] != labels[order][:-1]]
    biggest = np.zeros(int(labels.max()) + 1, np.int64)
    biggest[labels[order][first]] = comp[order][first]
    comp = np.where(size[comp] < min_size, biggest[labels], comp)
    return np.unique(comp, return_inverse=True)[1].ravel().astype(np.int64)


def level(graph: PointGraph, superpoints: Superpoints) -> Level:
    """Aggregate the point graph onto one superpoint partition, split along inner creases."""
    labels = atoms(graph, superpoints.labels.astype(np.int64))
    s = int(labels.max()) + 1 if labels.size else 0
    a, b = labels[graph.edges[:, 0]], labels[graph.edges[:, 1]]
    cross = a != b
    key = np.minimum(a[cross], b[cross]) * s + np.maximum(a[cross], b[cross])
    keys, inverse = np.unique(key, return_inverse=True)
    capacity = np.bincount(inverse.ravel(), graph.affinity[cross], len(keys))
    pairs = np.stack([keys // s, keys % s], axis=1)
    size = np.bincount(labels, minlength=s).astype(np.float64)
    volume = np.bincount(labels, graph.degree, s)
    return Level(superpoints, labels, pairs, capacity, size, volume)


def region(
    graph: PointGraph,
    levels: list[Level],
    positive: np.ndarray,
    negative: np.ndarray = np.zeros(0, np.int64),
    base: np.ndarray | None = None,
    other: np.ndarray | None = None,
    logodds: np.ndarray | None = None,
    method: str = METHOD,
    refine: bool = True,
) -> np.ndarray:
    """(N,) bool: the region of the instance seeded by `positive` point indices.

    `negative` point indices stay out; `base` (N,) bool points the instance held before its clicks,
    `other` (N,) bool points of other instances, `logodds` (N,) a detector's log(p / (1 - p)) for
    the instance's part. `levels` are tried coarse to fine: the first where no superpoint holds
    seeds of both signs is used."""
    positive = np.asarray(positive, np.int64)
    negative = np.asarray(negative, np.int64)
    if not len(positive):
        return np.zeros(graph.n, bool)
    chosen = levels[-1]
    for lv in levels:
        if not np.intersect1d(lv.labels[positive], lv.labels[negative]).size:
            chosen = lv
            break
    lab = chosen.labels
    s = chosen.count
    grow, keep = _unaries(chosen, lab, s, base, other, logodds)
    pos_sp, neg_sp = np.unique(lab[positive]), np.unique(lab[negative])
    neg_sp = np.setdiff1d(neg_sp, pos_sp)
    solve = _cut_solve if method == "cut" else _walk_solve
    inside = _most_stable(chosen, pos_sp, neg_sp, grow, keep, solve)
    mask = inside[lab]
    if refine:
        mask = refine_points(graph, chosen, inside, mask, positive, negative)
    return mask


def _unaries(lv: Level, lab, s, base, other, logodds) -> tuple[np.ndarray, np.ndarray]:
    """Per superpoint: the size price factor (times lam) and a lam-free log-odds term (in > 0)."""
    grow = lv.size.copy()
    if other is not None:
        grow += OTHER * np.bincount(lab, other.astype(np.float64), s)
    if base is not None:
        grow -= BASE * np.bincount(lab, base.astype(np.float64), s)
    keep = np.zeros(s)
    if logodds is not None:
        keep = PROB * np.bincount(lab, np.asarray(logodds, np.float64), s)
    return grow, keep


def _most_stable(lv: Level, pos_sp, neg_sp, grow, keep, solve) -> np.ndarray:
    """The region optimal over the most grid prices, neither the seeds alone nor everything free."""
    found: dict[bytes, list] = {}
    for lam in LAMBDAS:
        inside = solve(lv, pos_sp, neg_sp, lam * grow - keep)
        key = np.packbits(inside).tobytes()
        found.setdefault(key, [inside, 0])[1] += 1
    seeds_only = np.zeros(lv.count, bool)
    seeds_only[pos_sp] = True
    everything = np.ones(lv.count, bool)
    everything[neg_sp] = False
    ranked = sorted(found.values(), key=lambda item: -item[1])
    for inside, _ in ranked:
        if not (np.array_equal(inside, seeds_only) or np.array_equal(inside, everything)):
            return inside
    return ranked[0][0] if len(ranked) == 1 else min((r[0] for r in ranked), key=lambda m: m.sum())


def _cut_solve(lv: Level, pos_sp, neg_sp, price: np.ndarray) -> np.ndarray:
    """Min cut: pay `price` per superpoint taken (negative price: paid when left out) + the cut."""
    s = lv.count
    g = maxflow.Graph[float](s, len(lv.pairs))
    nodes = g.add_nodes(s)
    g.add_edges(nodes[lv.pairs[:, 0]], nodes[lv.pairs[:, 1]], lv.capacity, lv.capacity)
    source = np.maximum(-price, 0.0)  # paid when left out
    sink = np.maximum(price, 0.0)  # paid when taken
    big = float(lv.capacity.sum() + np.abs(price).sum() + 1.0)
    source[pos_sp], sink[pos_sp] = big, 0.0
    source[neg_sp], sink[neg_sp] = 0.0, big
    g.add_grid_tedges(nodes, source, sink)
    g.maxflow()
    return g.get_grid_segments(nodes) == 0  # 0 = source side


def _walk_solve(lv: Level, pos_sp, neg_sp, price: np.ndarray) -> np.ndarray:
    """Random walker with a ground: a walk from each superpoint is absorbed by the seeds, or by
    the outside with rate `price` (or by the inside with rate -price); inside = reaches it first."""
    s = lv.count
    w = sparse.coo_matrix((np.r_[lv.capacity, lv.capacity], (np.r_[lv.pairs[:, 0], lv.pairs[:, 1]], np.r_[lv.pairs[:, 1], lv.pairs[:, 0]])), shape=(s, s)).tocsr()
    out_rate, in_rate = np.maximum(price, 0.0), np.maximum(-price, 0.0)
    fixed = np.zeros(s, bool)
    fixed[pos_sp] = fixed[neg_sp] = True
    value = np.zeros(s)
    value[pos_sp] = 1.0
    free = np.flatnonzero(~fixed)
    if not len(free):
        return value > 0.5
    deg = np.asarray(w.sum(axis=1)).ravel()
    lap = sparse.diags(deg + out_rate + in_rate) - w
    a = lap[free][:, free].tocsc()
    rhs = w[free][:, np.flatnonzero(fixed)] @ value[fixed] + in_rate[free]
    value[free] = spsolve(a, rhs)
    return value > 0.5


def refine_points(graph: PointGraph, lv: Level, inside: np.ndarray, mask: np.ndarray, positive, negative) -> np.ndarray:
    """Move the border inside superpoints: a point-level min cut in the band of superpoints on
    both sides of the superpoint cut; band points next to the rest keep their side."""
    pairs = lv.pairs
    border = inside[pairs[:, 0]] != inside[pairs[:, 1]]
    lab = lv.labels
    both = np.intersect1d(lab[positive], lab[negative]) if len(negative) else np.zeros(0, np.int64)
    band_sp = np.zeros(lv.count, bool)
    band_sp[pairs[border].ravel()] = True
    band_sp[both] = True  # a superpoint holding seeds of both signs is always cut
    if not band_sp.any():
        return mask
    band = band_sp[lab]
    idx = np.flatnonzero(band)
    local = np.full(graph.n, -1, np.int64)
    local[idx] = np.arange(len(idx))
    e, aff = graph.edges, graph.affinity
    bu, bv = band[e[:, 0]], band[e[:, 1]]
    g = maxflow.Graph[float](len(idx), int((bu & bv).sum()))
    nodes = g.add_nodes(len(idx))
    inner = bu & bv
    g.add_edges(nodes[local[e[inner, 0]]], nodes[local[e[inner, 1]]], aff[inner], aff[inner])
    here = mask[idx]
    source, sink = STAY * here, STAY * ~here  # a border moves only where that saves cut
    for a_in, b_out in ((bu & ~bv, 1), (bv & ~bu, 0)):  # edges leaving the band tie to that side
        p, q = e[a_in, 1 - b_out], e[a_in, b_out]
        side = mask[q]
        np.add.at(source, local[p[side]], aff[a_in][side])
        np.add.at(sink, local[p[~side]], aff[a_in][~side])
    big = float(aff.sum() + 1.0)
    for seeds, to in ((positive, source), (negative, sink)):
        seeds = seeds[band[seeds]]
        to[local[seeds]] = big
    neg_band = negative[band[negative]]
    source[local[neg_band]] = 0.0
    g.add_grid_tedges(nodes, source, sink)
    g.maxflow()
    out = mask.copy()
    out[idx] = g.get_grid_segments(nodes) == 0
    return out


def part_logodds(probabilities: np.ndarray, part: int, eps: float = 1e-3) -> np.ndarray:
    """(N,) log(p / (1 - p)) of `part` from (N, parts) per-point probabilities, clipped."""
    p = np.clip(probabilities[:, part].astype(np.float64), eps, 1 - eps)
    return np.log(p / (1 - p))
