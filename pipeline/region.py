"""Region clicks: the whole part instance under a click, solved on the superpoint graph.

A click is a seed. The region is a minimum cut of the superpoint adjacency graph whose edge
capacities are summed point-level boundary affinities (normal change, concave creases weighted
more than convex ones, color contrast, gaps), so cutting along a crease or a gap is cheap and
cutting through a flat, uniform surface is dear. Positive clicks are tied to the region, negative
ones (Ctrl-clicks) to the outside; points of other instances cost more to take, points the
instance held before its first click (a proposal) cost less, and where a detector gives per-point
part probabilities their log-odds are added.

Where the category has a store, the affinity is learned from it as well (pipeline.borders): the
hand-made one times a small classifier's P(same instance), fit on the stored shapes' labeled
edges, and atoms split below LEARNED_CREASE instead of CREASE; the hand-made terms alone let a
fifth of the edges crossing a true instance border join the two sides.

Which region? Without a detector nothing says how big a part is, so a size price `lam` per point
is swept over a geometric grid: the cut of each `lam` is the best region of that price, and the
regions are nested. The answer is the region that stays optimal over the widest range of prices
(the most stable one, as in MSER), not the seed alone (optimal for every large price) nor the
whole object (every small one). This needs no scale constant: a cabinet door and its handle are
both stable, and the handle's own seed picks it.

Further clicks on an instance: a Ctrl-click's region is what its seed would select on its own
(`negative_region`), kept out, also by the point-level border (FIX_REMOVED), until a further click
lies nearer to it than to the Ctrl-click (UNREMOVE: a re-solve had taken the instance's own); a further click adds
what its seed would select on its own (`positive_region`, ADD) at the instance's price, rather than
re-solving at lower prices (that jumped to the next stable region, often the whole object). A
region over MAX_SHARE of the scan is never taken for a part (a flush drawer's first click took 91%
of a cabinet, the one larger stable region on offer). Points other instances hold only as proposed
cost PROPOSED of what confirmed ones cost, so a click can grow over a wrong proposal.

Below superpoint level: the superpoints on both sides of the chosen cut form a band; a point-level
cut inside it (its outer points tied to their side, seeds tied to theirs) moves the border inside
superpoints, so a superpoint the cut runs through is split along the weakest surface.

Graph cut (PyMaxflow) or a random walker (scipy sparse solve) give the superpoint region; the cut
is the default (METHOD), by measurement. At the point level the walker is used (no pull towards
short borders there).

The graph (point_graph, walls, level, compute_levels, RegionCache) and its constants are built in
pipeline.region_graph; this module solves on it (region, negative_region, positive_region,
refine_points) and holds the click rules app.editing applies (nearer, near_click, near_instance,
lip, farthest_point). Each further-click rule answers a measured failure; those measurements,
what was tried and not kept, and the speed work are in docs/region.md.
"""

from __future__ import annotations

import maxflow
import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve
from scipy.spatial import ConvexHull, QhullError, cKDTree

from pipeline.region_graph import Level, PointGraph, RegionCache, atoms, compute_levels, level, point_graph, walls  # noqa: F401 (callers import them from here)
from pipeline.scan import Scan
from pipeline.superpoints import Superpoints

OTHER = 4.0  # extra size price (in units of lam) of points held by another instance
ADD = True  # a further positive click adds its seed's own region (positive_region) instead of a re-solve at lower prices
MAX_SHARE = 0.75  # regions over this share of the scan's points are the object, not a part (a flush drawer's click took 91%)
FIX_REMOVED = True  # the point-level border keeps out what a Ctrl-click's region and the cut left out
PROPOSED = 0.25  # share of OTHER for points another instance holds only as proposed (the user never confirmed them)
REMOVED = 50.0  # ... and of points in the region of one of the instance's negative clicks
BASE = 2.0  # size refund (in units of lam) of points the instance held before its clicks
PROB = 0.3  # a detector's per-point log-odds lower the size price by this share each
LAMBDAS = np.geomspace(1e-3, 3.0, 28)  # size prices swept, in affinity units per point
METHOD = "cut"  # "cut" or "walk"
STAY = 0.02  # point-level refinement: tie of each band point to its atom-level side, per unit degree
ADD_KEEPS_REMOVED = True  # positive_region prices what the instance's Ctrl-clicks removed
ANCHOR = True  # app.editing: a Ctrl-click on a never-clicked proposal keeps its point farthest from the click
VORONOI = True  # a further click's own region reaches no point nearer to a seed of the other sign (nearer)
ADD_AT_PRICE = True  # positive_region solves at the instance's own size price (None: its own sweep)
ADD_LIMIT = 3.0  # app.editing: a further click adds at most this many times the points the instance holds (0: no limit)
ONLY_REMOVES = True  # app.editing: a Ctrl-click's re-solve never adds points to the instance
NEAR_CLICK = 1.5  # app.editing: where a further click's piece is over ADD_LIMIT even at the finest level, it adds what lies this near (near_click)
ONLY_ADDS = True  # app.editing: a positive click's re-solve never takes points away from the instance
SPLIT_FREE = True  # points of an atom holding seeds of both signs are not tied to the atom-level side
CG_STEPS = 60  # conjugate-gradient steps of the point-level walker (warm-started at the atom cut)
RINGS = 6  # point-level refinement reaches this many kNN hops from the atom-level border
LIP = 3.0  # app.editing: a click's planar region takes the faces standing proud round it, facing its way, up to this many spacings in front (lip; 0: off)
LIP_REACH = 6.0  # ... and this many spacings from it
LIP_ENDS = True  # ... only faces that end within LIP_REACH (not a frame or a neighbour going on past it)
LIP_OUTSIDE = False  # ... only outside the region's outline (its convex hull in its plane), not a handle plate on it
LIP_PLANAR = 0.7  # ... where at least this share of the region faces along its main normal (|cos| > 0.9)
BAND = 2.5  # app.editing: a further click adds only what lies within BAND times its distance to the instance (near_instance; 0: off)
UNREMOVE = True  # app.editing: a further click frees what earlier Ctrl-clicks removed that lies nearer to it than to them (the REMOVED price and FIX_REMOVED; False: kept out)


def region(
    graph: PointGraph,
    levels: list[Level],
    positive: np.ndarray,
    negative: np.ndarray = np.zeros(0, np.int64),
    base: np.ndarray | None = None,
    other: np.ndarray | None = None,
    logodds: np.ndarray | None = None,
    price: float | None = None,
    removed: np.ndarray | None = None,
    grow_only: bool = False,
    method: str = METHOD,
    refine: bool = True,
) -> tuple[np.ndarray, float]:
    """(mask (N,) bool over the scan's points, size price): `_region` on the graph's nodes. On a
    sampled graph (a large scan) each seed goes to the node that shares its superpoints in the
    most levels, the per-point inputs are read at the nodes, and every point takes the side of its
    nearest node of its own superpoint in the level the click used (Level.node)."""
    if graph.sample is None:
        return _region(graph, levels, positive, negative, base, other, logodds, price, removed, grow_only, method, refine)[:2]
    at = graph.sample
    pick = lambda a: None if a is None else np.asarray(a)[at]  # noqa: E731
    inside, price, chosen = _region(
        graph, levels, _seed_nodes(graph, levels, positive), _seed_nodes(graph, levels, negative),
        pick(base), pick(other), pick(logodds), price, pick(removed), grow_only, method, refine,
    )
    return inside[chosen.node], price


def _seed_nodes(graph: PointGraph, levels: list[Level], points) -> np.ndarray:
    """The node of each clicked point: of its own-superpoint nodes in the levels (Level.node),
    the one in the same superpoint as the point in the most levels (the finest level first on a tie)."""
    points = np.asarray(points, np.int64)
    if not len(points):
        return points
    cand = np.stack([lv.node[points] for lv in levels[::-1]], axis=1)  # (P, L) finest first
    agree = np.zeros(cand.shape, np.int64)
    for lv in levels:
        labels = lv.superpoints.labels
        agree += labels[graph.sample[cand]] == labels[points][:, None]
    return cand[np.arange(len(points)), agree.argmax(axis=1)]


def _region(
    graph: PointGraph,
    levels: list[Level],
    positive: np.ndarray,
    negative: np.ndarray = np.zeros(0, np.int64),
    base: np.ndarray | None = None,
    other: np.ndarray | None = None,
    logodds: np.ndarray | None = None,
    price: float | None = None,
    removed: np.ndarray | None = None,
    grow_only: bool = False,
    method: str = METHOD,
    refine: bool = True,
) -> tuple[np.ndarray, float, Level]:
    """(mask (N,) bool, size price, the level used): the region of the instance seeded by `positive` point indices.

    `negative` point indices stay out; `base` (N,) bool points the instance held before its clicks,
    `other` (N,) bool points of other instances, `logodds` (N,) a detector's log(p / (1 - p)) for
    the instance's part. `price`: the size price of the instance's first click, which its later
    clicks keep, so a positive seed only adds and a negative one only removes (nested min cuts);
    None sweeps for the most stable region; with `grow_only` (a positive click) the sweep runs over
    prices up to `price`, so the region only grows, to the most stable larger one. `removed` (N,) bool: the regions of the negative
    clicks (`negative_region`), kept out unless a positive seed says otherwise. `levels` are tried
    coarse to fine: the first where no atom holds seeds of both signs is used."""
    positive = np.asarray(positive, np.int64)
    negative = np.asarray(negative, np.int64)
    if not len(positive) and (base is None or not base.any()):
        return np.zeros(graph.n, bool), 0.0 if price is None else price, levels[0]
    chosen = _fitting_level(levels, positive, negative, other, removed)
    lab = chosen.labels
    grow, keep = _unaries(chosen, lab, chosen.count, base, other, logodds, removed)
    pos_sp, neg_sp = np.unique(lab[positive]), np.unique(lab[negative])
    neg_sp = np.setdiff1d(neg_sp, pos_sp)
    solve = _cut_solve if method == "cut" else _walk_solve
    if price is None:
        inside, price = _most_stable(chosen, pos_sp, neg_sp, grow, keep, solve, LAMBDAS)
    elif grow_only:
        inside, price = _most_stable(chosen, pos_sp, neg_sp, grow, keep, solve, np.r_[LAMBDAS[LAMBDAS < price], price])
    else:
        inside = solve(chosen, pos_sp, neg_sp, price * grow - keep)
    mask = inside[lab]
    if refine:
        held_out = None
        if FIX_REMOVED and removed is not None:
            held_out = np.flatnonzero((removed > 0) & ~mask)  # a Ctrl-click's region the cut left out stays out
        mask = refine_points(graph, chosen, inside, mask, positive, negative if held_out is None else np.union1d(negative, held_out))
    return mask, float(price), chosen


def negative_region(graph: PointGraph, levels: list[Level], negative: np.ndarray, positive: np.ndarray) -> np.ndarray:
    """(N,) bool: what a Ctrl-click takes away: the region its seed would select on its own (the
    instance's positive seeds kept out), so one click removes a whole wrongly included piece."""
    return region(graph, levels, np.asarray(negative, np.int64), np.asarray(positive, np.int64), refine=False)[0]


def positive_region(
    graph: PointGraph, levels: list[Level], positive: np.ndarray, negative: np.ndarray, other=None, logodds=None, removed=None,
    price: float | None = None, limit: int | None = None,
) -> np.ndarray:
    """(N,) bool: what a further click adds to an instance: the region its seed would select on
    its own (the instance's negative seeds kept out), so a click on a missed piece adds that
    piece rather than re-solving the whole instance at a lower size price. `removed` (N,) bool:
    what the instance's Ctrl-clicks took away, priced as in the re-solve (REMOVED), so a click
    on a missed knob does not bring back the door panel a Ctrl-click removed."""
    removed = removed if ADD_KEEPS_REMOVED else None
    price = price if ADD_AT_PRICE else None
    solve = lambda p, lv: region(  # noqa: E731
        graph, lv, np.asarray(positive, np.int64), np.asarray(negative, np.int64), other=other, logodds=logodds, price=p,
        removed=removed, refine=False,
    )[0]
    got = solve(price, levels)
    if limit is None or price is None or got.sum() <= limit:
        return got
    prices = np.r_[price, LAMBDAS[LAMBDAS > price]]
    for start in range(len(levels)):  # coarse to fine: a coarse atom may hold the piece and what lies beyond it
        top = solve(prices[-1], levels[start:])
        if top.sum() > limit:
            got = top
            continue
        lo, hi, got = 0, len(prices) - 1, top  # the cheapest price whose piece fits: regions are nested, so bisect
        while lo < hi:
            mid = (lo + hi) // 2
            here = solve(prices[mid], levels[start:])
            if here.sum() <= limit:
                hi, got = mid, here
            else:
                lo = mid + 1
        return got
    return got


def nearer(xyz: np.ndarray, point: int, others: np.ndarray, among: np.ndarray) -> np.ndarray:
    """(N,) bool: the points of `among` (N,) bool nearer to `point` than to every one of `others`
    (all of them when there are none, or VORONOI is off). Where no crease separates two parts,
    what a further click claims stops halfway to the clicks of the other sign, so clicks on either
    side of a flush border converge on it instead of taking each other's regions back and forth."""
    others = np.asarray(others, np.int64)
    if not VORONOI or not len(others):
        return among
    idx = np.flatnonzero(among)
    x = xyz[idx].astype(np.float64)
    own = np.linalg.norm(x - xyz[point], axis=1)
    nearest = cKDTree(xyz[others].astype(np.float64)).query(x)[0]
    out = np.zeros(len(xyz), bool)
    out[idx[own < nearest]] = True
    return out


def near_click(xyz: np.ndarray, point: int, held: np.ndarray, scale: float | None = None) -> np.ndarray:
    """(N,) bool: the points within `scale` (NEAR_CLICK) times the click's distance to the instance
    `held` (N,) bool. A click goes to the middle of what it means, so a missed piece adjoining the
    instance reaches about that far; used where the click's finest atom is too big to add whole."""
    scale = NEAR_CLICK if scale is None else scale
    x = xyz.astype(np.float64)
    d = float(np.sqrt(((x[held] - x[point]) ** 2).sum(axis=1).min())) if held.any() else np.inf
    return ((x - x[point]) ** 2).sum(axis=1) <= (scale * d) ** 2


def near_instance(xyz: np.ndarray, point: int, held: np.ndarray, among: np.ndarray, scale: float | None = None) -> np.ndarray:
    """(N,) bool: the points of `among` (N,) bool within `scale` (BAND) times the click's distance
    to the instance `held` (N,) bool of it. The annotator clicks, and a user does, in the middle of
    what is missing: a missed strip along the instance is about twice as thick as that distance,
    and what lies farther is a flush neighbour the piece ran into."""
    scale = BAND if scale is None else scale
    out = among & held
    cand = np.flatnonzero(among & ~held)
    idx = np.flatnonzero(held)
    if not len(idx):
        out[cand] = True
        return out
    at = xyz[point].astype(np.float64)
    reach = scale * float(np.sqrt(((xyz[idx].astype(np.float64) - at) ** 2).sum(axis=1).min()))
    if len(cand):  # only the instance's points near the candidates are asked (a click runs this)
        xc = xyz[cand].astype(np.float64)
        lo, hi = xc.min(axis=0) - reach, xc.max(axis=0) + reach
        near = idx[np.all((xyz[idx] >= lo) & (xyz[idx] <= hi), axis=1)]
        if len(near):
            out[cand[_within(xyz[near].astype(np.float64), xc, reach)]] = True
    out[point] = True
    return out


def _within(points: np.ndarray, query: np.ndarray, reach: float, cells: int = 8) -> np.ndarray:
    """(Q,) bool: `query` points whose nearest of `points` lies within `reach` (the nearest
    distance cKDTree reports, <= reach). Most are settled on a voxel sample of `points` (one per
    cube of side reach / `cells`, so every point lies within sqrt 3 sides of a sample point): a
    sample point within reach says yes, none within reach + sqrt 3 sides says no; only the rest
    ask every point. Exact, and cheap where the answer is clear: a nearest point 15 spacings off
    on a dense surface cost a full tree's query about 20 us."""
    side = reach / cells
    slack = np.sqrt(3.0) * side * (1 + 1e-6)  # float margins: voxels are found by rounding
    if not len(points) or not len(query) or not side > 0:
        return cKDTree(points).query(query, distance_upper_bound=reach * (1 + 1e-9))[0] <= reach if len(points) else np.zeros(len(query), bool)
    vox = np.floor((points - points.min(axis=0)) / side).astype(np.int64)
    dims = vox.max(axis=0) + 1
    first = np.unique((vox[:, 0] * dims[1] + vox[:, 1]) * dims[2] + vox[:, 2], return_index=True)[1]
    d = _fast_tree(points[first]).query(query, distance_upper_bound=reach + 2 * slack)[0]
    yes = d <= reach * (1 - 1e-9)
    ask = ~yes & (d - slack <= reach * (1 + 1e-6))  # no: every point lies farther than reach
    if ask.any():
        yes[ask] = _fast_tree(points).query(query[ask], distance_upper_bound=reach * (1 + 1e-9))[0] <= reach
    return yes


def lip(xyz: np.ndarray, normal: np.ndarray, graph: PointGraph, mask: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(N,) bool: `free` points facing the planar region's way (|cos| > 0.9), 0.5 to LIP point
    spacings in front of its surface and within LIP_REACH spacings of it: a door panel's raised
    frame, which meets the panel at a concave step and so is cut off from it."""
    out = np.zeros(len(mask), bool)
    idx = np.flatnonzero(mask)
    if LIP <= 0 or len(idx) < 50 or graph.spacing <= 0:
        return out
    n = normal[idx].astype(np.float64)
    axis = np.linalg.eigh(n.T @ n)[1][:, -1]
    if np.mean(np.abs(n @ axis) > 0.9) < LIP_PLANAR:
        return out
    reach = LIP_REACH * graph.spacing
    xi = xyz[idx].astype(np.float64)  # only the region's and the nearby points in float64: this runs on every click
    lo, hi = xi.min(axis=0) - 2 * reach, xi.max(axis=0) + 2 * reach
    near = _in_box(xyz, lo, hi, free & ~mask)
    near = near[np.abs(normal[near].astype(np.float64) @ axis) > 0.9]
    if not len(near):
        return out
    near = _facing_near(xi, n @ axis, xyz[near].astype(np.float64), normal[near].astype(np.float64) @ axis, near, 2 * reach)
    if not len(near):
        return out
    xn = xyz[near].astype(np.float64)
    d, j = _nearest(xi, xn, 2 * reach)
    ok = np.isfinite(d)
    near, j, d, xn = near[ok], j[ok], d[ok], xn[ok]
    h = -np.einsum("ij,ij->i", xn - xi[j], normal[idx[j]].astype(np.float64)) / graph.spacing
    same = np.einsum("ij,ij->i", normal[near].astype(np.float64), normal[idx[j]].astype(np.float64)) > 0.9
    keep = same & (h <= -0.5) & (h >= -LIP)
    near, d = near[keep], d[keep]
    if not len(near):
        return out
    if graph.sample is None and LIP_ENDS:  # a face that goes on past LIP_REACH is a frame or a neighbour, not the region's lip
        cand = np.zeros(len(mask), bool)
        cand[near] = True
        e = graph.edges
        inner = cand[e[:, 0]] & cand[e[:, 1]]
        comp = connected_components(sparse.coo_matrix((np.ones(int(inner.sum())), (e[inner, 0], e[inner, 1])), shape=(len(mask), len(mask))), directed=False)[1][near]
        far = np.zeros(int(comp.max()) + 1)
        np.maximum.at(far, comp, d)
        near, d, comp = near[far[comp] <= reach], d[far[comp] <= reach], comp[far[comp] <= reach]
    else:
        comp = np.arange(len(near))
    near, comp = near[d <= reach], comp[d <= reach]
    if LIP_OUTSIDE and len(near):  # a frame lies round the region's outline; a handle plate on it lies within
        u = np.linalg.svd(np.eye(3) - np.outer(axis, axis))[0][:, :2]  # the region's plane
        try:
            hull = ConvexHull(xi @ u)
        except QhullError:
            return out
        inside = (hull.equations[:, :2] @ (xyz[near].astype(np.float64) @ u).T + hull.equations[:, 2:3] <= 0.5 * graph.spacing).all(axis=0)
        _, comp = np.unique(comp, return_inverse=True)
        share = np.bincount(comp, inside) / np.bincount(comp)  # a face mostly within the outline is a plate on it
        near = near[share[comp] <= 0.5]
    out[near] = True
    return out


def _in_box(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray, among: np.ndarray) -> np.ndarray:
    """np.flatnonzero(np.all((xyz >= lo) & (xyz <= hi), axis=1) & among) for float64 `lo`, `hi`,
    one axis at a time on the points still in, and for float32 `xyz` in float32 with the bounds
    rounded inwards (x >= lo exactly where x >= the least float32 >= lo): a click ran the
    float64 test over every point of the scan."""
    if xyz.dtype == np.float32:
        lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
        lo32 = np.where(lo32.astype(np.float64) < lo, np.nextafter(lo32, np.float32(np.inf)), lo32)
        hi32 = np.where(hi32.astype(np.float64) > hi, np.nextafter(hi32, np.float32(-np.inf)), hi32)
        lo, hi = lo32, hi32
    col = xyz[:, 0]
    idx = np.flatnonzero((col >= lo[0]) & (col <= hi[0]) & among)
    for axis in (1, 2):
        col = xyz[idx, axis]
        idx = idx[(col >= lo[axis]) & (col <= hi[axis])]
    return idx


def _fast_tree(points: np.ndarray) -> cKDTree:
    """A kd-tree for queries on flat regions: 64-point leaves, midpoint splits (about half the
    default tree's CPU there). Its distances are the default tree's; among equally near points it
    may pick another."""
    return cKDTree(points, leafsize=64, balanced_tree=False)


def _nearest(points: np.ndarray, query: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """cKDTree(points).query(query, distance_upper_bound=bound) at about half its CPU: a tree of
    64-point leaves, midpoint splits (the region is flat: its default tree's queries were most of
    a large click). The nearest point is the same wherever it is unique; where the two nearest are
    equally far (the default tree's choice among them depends on its layout), the default tree answers."""
    dd, jj = _fast_tree(points).query(query, k=2, distance_upper_bound=bound)
    d, j = dd[:, 0].copy(), jj[:, 0].copy()
    tie = np.isfinite(dd[:, 1]) & (dd[:, 1] == dd[:, 0])
    if tie.any():
        d[tie], j[tie] = cKDTree(points).query(query[tie], distance_upper_bound=bound)
    return d, j


def _facing_near(xi: np.ndarray, along: np.ndarray, xn: np.ndarray, near_along: np.ndarray, near: np.ndarray, bound: float) -> np.ndarray:
    """`near` without the points that cannot pass `lip`'s facing test: a point facing one way
    along the axis (|cos| > 0.9) keeps its nearest region point only where that one faces it
    (cos > 0.9), so that one faces the same way (cos along the axis over 0.5 for unit normals:
    2 acos 0.9 < acos 0.5); where no such region point lies within `bound`, the nearest
    region point cannot face it. Exact, and cheap where few region points face that way (a
    seat's underside, 16 spacings below it, was most of lip's nearest-point queries)."""
    keep = np.ones(len(near), bool)
    if max(np.abs(along).max(initial=0.0), np.abs(near_along).max(initial=0.0)) > 1.001:  # not unit normals: the bound fails
        return near
    for sign in (1.0, -1.0):
        group = np.flatnonzero(sign * near_along > 0)
        compat = sign * along > 0.5
        if not len(group) or compat.sum() > 0.5 * len(xi):  # no gain: most of the region faces that way
            continue
        if not compat.any():
            keep[group] = False
            continue
        d = _fast_tree(xi[compat]).query(xn[group], distance_upper_bound=bound)[0]  # a distance: the same in any tree
        keep[group[~np.isfinite(d)]] = False
    return near[keep]


def farthest_point(xyz: np.ndarray, idx: np.ndarray, point: int) -> int:
    """The point of `idx` farthest from `point`."""
    return int(idx[np.argmax(np.linalg.norm(xyz[idx].astype(np.float64) - xyz[point], axis=1))])


def _unaries(lv: Level, lab, s, base, other, logodds, removed=None) -> tuple[np.ndarray, np.ndarray]:
    """Per atom: the size price factor (times lam) and a lam-free log-odds term (in > 0)."""
    grow = lv.size.copy()
    if other is not None:
        grow += OTHER * np.bincount(lab, other.astype(np.float64), s)
    if removed is not None:
        grow += REMOVED * np.bincount(lab, removed.astype(np.float64), s)
    if base is not None:
        grow -= BASE * np.bincount(lab, base.astype(np.float64), s)
    if logodds is not None:  # the detector's belief scales the size price: cheap where it sees the part
        grow -= PROB * np.bincount(lab, np.asarray(logodds, np.float64), s)
    return grow, np.zeros(s)


def _fitting_level(levels: list[Level], positive, negative, other, removed) -> Level:
    """The coarsest level whose atoms fit the seeds: no atom holds seeds of both signs, and no
    positive seed sits in an atom mostly held by another instance or removed by a Ctrl-click
    (such an atom straddles the border the click is about)."""
    taken = None if other is None else other.astype(np.float64)
    if removed is not None:
        taken = removed.astype(np.float64) if taken is None else np.maximum(taken, removed)
    for lv in levels:
        if np.intersect1d(lv.labels[positive], lv.labels[negative]).size:
            continue
        if taken is not None and len(positive):
            atoms_ = np.unique(lv.labels[positive])
            share = np.bincount(lv.labels, taken, lv.count)[atoms_] / lv.size[atoms_]
            if (share > 0.5).any():
                continue
        return lv
    return levels[-1]


def _most_stable(lv: Level, pos_sp, neg_sp, grow, keep, solve, prices) -> tuple[np.ndarray, float]:
    """The region optimal over the most grid prices, neither the seeds alone nor everything free,
    and the middle price of its run."""
    found: dict[bytes, list] = {}
    for lam in prices:
        inside = solve(lv, pos_sp, neg_sp, lam * grow - keep)
        found.setdefault(np.packbits(inside).tobytes(), [inside, []])[1].append(lam)
    seeds_only = np.zeros(lv.count, bool)
    seeds_only[pos_sp] = True
    everything = np.ones(lv.count, bool)
    everything[neg_sp] = False
    ranked = sorted(found.values(), key=lambda item: -len(item[1]))
    most = MAX_SHARE * lv.size.sum()  # a region over this share of the scan is the object, not one of its parts
    trivial = lambda r: np.array_equal(r[0], seeds_only) or np.array_equal(r[0], everything) or lv.size[r[0]].sum() > most  # noqa: E731
    pick = next((r for r in ranked if not trivial(r)), None)
    if pick is None:  # nothing between: the smaller of the two
        pick = min(ranked, key=lambda r: r[0].sum())
    return pick[0], float(np.sqrt(min(pick[1]) * max(pick[1])))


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
    """Move the border inside atoms: a point-level random walker over the atoms on both sides of
    the atom-level cut and those holding seeds of both signs. Band points next to the rest keep
    their side (the walk's boundary values), seeds are fixed, and each point takes the side a walk
    from it reaches first, so a border settles on the weakest surface between, with no pull
    towards short borders (a min cut's bias, which cut single points off around a seed)."""
    pairs = lv.pairs
    lab = lv.labels
    border = inside[pairs[:, 0]] != inside[pairs[:, 1]]
    band_sp = np.zeros(lv.count, bool)
    band_sp[pairs[border].ravel()] = True
    if len(negative):
        band_sp[np.intersect1d(lab[positive], lab[negative])] = True
    if not band_sp.any():
        return mask
    band = band_sp[lab]
    idx = _near_border(graph, lv, inside, band)
    conflict = _conflict(lab, positive, negative)
    if conflict.any():
        idx = np.union1d(idx, np.flatnonzero(conflict))
    if not len(idx):
        return mask
    # The domain's edges straight from the CSR arrays: scipy's row and column fancy indexing,
    # its sparse sums and Laplacian build, and cg's operator wrappers were most of a click's CPU.
    m = len(idx)
    row, col, val = _row_entries(graph.weights, idx)  # the domain's edges, to anywhere
    local = np.full(graph.n, -1, np.int64)
    local[idx] = np.arange(m)
    col_local = local[col]
    inner = col_local >= 0
    here = mask[idx].astype(np.float64)
    out_row, out_val, out_in = row[~inner], val[~inner], mask[col[~inner]]
    to_in = np.bincount(out_row[out_in], out_val[out_in], m).astype(np.float64)  # pull of the neighbours outside the domain
    to_out = np.bincount(out_row[~out_in], out_val[~out_in], m).astype(np.float64)
    stay = STAY * graph.degree[idx]
    if SPLIT_FREE and conflict.any():  # an atom holding seeds of both signs has no side of its own:
        split = conflict[idx]  # its points go where the seeds pull them (a flush door on its frame)
        stay[split], here[split] = 0.0, 0.5
    to_in += stay * here  # a weak tie to the atom-level side: a domain that
    to_out += stay * (1 - here)  # covers everything still has both sides
    value = np.full(m, np.nan)
    value[local[positive][local[positive] >= 0]] = 1.0
    value[local[negative][local[negative] >= 0]] = 0.0
    free = np.isnan(value)
    solved = np.where(free, here, value)
    if free.any():
        r, c, v = row[inner], col_local[inner], val[inner]
        deg = np.bincount(r, v, m).astype(np.float64) + to_in + to_out + 1e-9
        f = int(free.sum())
        at = np.full(m, -1, np.int64)
        at[free] = np.arange(f)
        free_row = free[r]
        both = free_row & free[c]
        # the entries come row by row, columns ascending: the free block's CSR without a sort
        counts = np.bincount(at[r[both]], minlength=f)
        off = sparse.csr_matrix((v[both], at[c[both]], np.r_[0, np.cumsum(counts)]), shape=(f, f))
        to_fixed = free_row & ~free[c]
        rhs = to_in[free] + np.bincount(at[r[to_fixed]], v[to_fixed] * value[c[to_fixed]], f).astype(np.float64)
        solved[free] = _jacobi_cg(deg[free], off, rhs, here[free], rtol=1e-4, maxiter=CG_STEPS)
    out = mask.copy()
    out[idx] = solved > 0.5
    return out


def _row_entries(w: sparse.csr_matrix, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position in `rows`, column, value) of every stored entry of CSR `w`'s `rows`, row by row."""
    start = w.indptr[rows].astype(np.int64)
    counts = w.indptr[rows + 1] - start
    first = np.cumsum(counts) - counts  # where each row's run starts in the output
    at = np.arange(int(counts.sum())) + np.repeat(start - first, counts)
    return np.repeat(np.arange(len(rows)), counts), w.indices[at], w.data[at]


def _neighbours(w: sparse.csr_matrix, rows: np.ndarray) -> np.ndarray:
    """The columns of CSR `w`'s `rows`, with repeats (`_row_entries` without rows and values)."""
    start = w.indptr[rows]
    counts = w.indptr[rows + 1] - start
    return w.indices[np.arange(int(counts.sum())) + np.repeat(start - (np.cumsum(counts) - counts), counts)]


def _jacobi_cg(diag: np.ndarray, off: sparse.csr_matrix, b: np.ndarray, x: np.ndarray, rtol: float, maxiter: int) -> np.ndarray:
    """Solve (diag(diag) - off) x = b: scipy.sparse.linalg.cg(..., x0=x, rtol=rtol, maxiter=maxiter,
    M=diags(1 / diag))'s algorithm step for step, without its operator wrappers or building the matrix."""
    x = np.array(x, np.float64)
    inv_diag = 1.0 / diag
    apply = lambda y: diag * y - off @ y  # noqa: E731
    bnrm2 = np.linalg.norm(b)
    if bnrm2 == 0:
        return b
    atol = rtol * bnrm2
    r = b - apply(x) if x.any() else b.copy()
    rho_prev, p = None, None
    for iteration in range(maxiter):
        if np.linalg.norm(r) < atol:
            break
        z = inv_diag * r
        rho = np.dot(r, z)
        if iteration > 0:
            p *= rho / rho_prev
            p += z
        else:
            p = z.copy()
        q = apply(p)
        alpha = rho / np.dot(p, q)
        x += alpha * p
        r -= alpha * q
        rho_prev = rho
    return x


def _near_border(graph: PointGraph, lv: Level, inside: np.ndarray, band: np.ndarray, rings: int = RINGS) -> np.ndarray:
    """Indices of the band's points within `rings` kNN hops of the atom-level border: the walker's
    domain (a whole band of atoms is tens of thousands of points on a large scan)."""
    e = lv.cut_edges
    lab = lv.labels
    cross = e[inside[lab[e[:, 0]]] != inside[lab[e[:, 1]]]]
    near = np.zeros(graph.n, bool)
    near[cross.ravel()] = True
    frontier = np.flatnonzero(near)
    seen = near | ~band  # reached, or outside the band (never entered)
    stamp = np.empty(graph.n, np.int64)
    for _ in range(rings):
        if not len(frontier):
            break
        nb = _neighbours(graph.weights, frontier)
        nb = nb[~seen[nb]]
        stamp[nb] = np.arange(len(nb))  # each new point once, without a sort
        nb = nb[stamp[nb] == np.arange(len(nb))]
        seen[nb] = True
        frontier = nb
    return np.flatnonzero(seen & band)


def _conflict(lab: np.ndarray, positive: np.ndarray, negative: np.ndarray) -> np.ndarray:
    """(N,) bool: points of atoms holding seeds of both signs (always cut, whole)."""
    both = np.intersect1d(lab[positive], lab[negative]) if len(negative) and len(positive) else np.zeros(0, np.int64)
    return np.isin(lab, both) if len(both) else np.zeros(len(lab), bool)


def part_logodds(probabilities: np.ndarray, part: int, eps: float = 1e-3) -> np.ndarray:
    """(N,) log(p / (1 - p)) of `part` from (N, parts) per-point probabilities, clipped."""
    p = np.clip(probabilities[:, part].astype(np.float64), eps, 1 - eps)
    return np.log(p / (1 - p))



def prototype_probabilities(prompt, scan: Scan, superpoints: Superpoints, parts) -> np.ndarray:
    """(N, parts) per-point part probabilities of the prototype detector's superpoint classifier
    (its MLP's softmax; parts it never saw get 0). None when the prompt is not a prototype's."""
    from pipeline.detectors.prototype import _forward, superpoint_features

    if prompt is None or "w0" not in prompt.tensors:
        return None
    known = list(prompt.meta.get("parts", []))
    probs = _forward(prompt.tensors, superpoint_features(scan, superpoints))
    cols = [probs[:, known.index(p) + 1] if p in known else np.zeros(superpoints.count) for p in parts]
    return np.stack(cols, axis=1)[superpoints.labels].astype(np.float32)
