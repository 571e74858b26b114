"""Click rules: what app.editing does around a region solve (pipeline.region) on a further click.

A solve answers "which region does this seed select"; these rules decide what of it a click may
take or give back: a further click's claim stops halfway to the clicks of the other sign
(`nearer`, VORONOI), reaches only as far as a missed strip is thick (`near_instance`, BAND;
`near_click`, NEAR_CLICK, where the finest atom is too big), lets the instance's re-solve add
beyond the click's own piece only what lies near the click (ADD_REACH), frees what an earlier Ctrl-click took
nearer to it (UNREMOVE); a Ctrl-click on a proposal never clicked keeps its far end
(`farthest_point`, ANCHOR); a planar region takes its raised frame (`lip`, LIP...). They are
geometry on the points only (no graph solve), each the answer to a measured failure: the
measurements, and what was tried and not kept, are in docs/region.md.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from pipeline.region_graph import PointGraph

ANCHOR = True  # a Ctrl-click on a never-clicked proposal keeps its point farthest from the click
VORONOI = True  # a further click's own region reaches no point nearer to a seed of the other sign (nearer)
ADD_LIMIT = 3.0  # a further click adds at most this many times the points the instance holds (0: no limit)
ONLY_REMOVES = True  # a Ctrl-click's re-solve never adds points to the instance
NEAR_CLICK = 1.5  # where a further click's piece is over ADD_LIMIT even at the finest level, it adds what lies this near (near_click)
ONLY_ADDS = True  # a positive click's re-solve never takes points away from the instance
LIP = 3.0  # a click's planar region takes the faces standing proud round it, facing its way, up to this many spacings in front (lip; 0: off)
LIP_REACH = 6.0  # ... and this many spacings from it
LIP_ENDS = True  # ... only faces that end within LIP_REACH (not a frame or a neighbour going on past it)
LIP_OUTSIDE = False  # ... only outside the region's outline (its convex hull in its plane), not a handle plate on it
LIP_PLANAR = 0.7  # ... where at least this share of the region faces along its main normal (|cos| > 0.9)
BAND = 2.5  # a further click adds only what lies within BAND times its distance to the instance (near_instance; 0: off)
UNREMOVE = True  # a further click frees what earlier Ctrl-clicks removed that lies nearer to it than to them (the REMOVED price and FIX_REMOVED; False: kept out)
ADD_REACH = 8.0  # a further click's re-solve adds, beyond the click's own piece, only what lies within this many times the click's distance to the instance (near_click; 0: off)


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


def near_click(xyz: np.ndarray, point: int, held: np.ndarray, scale: float | None = None, among: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: the points (of `among` (N,) bool, default all) within `scale` (NEAR_CLICK) times
    the click's distance to the instance `held` (N,) bool. A click goes to the middle of what it
    means, so a missed piece adjoining the instance reaches about that far; used where the click's
    finest atom is too big to add whole, and to bound a further click's re-solve (ADD_REACH)."""
    scale = NEAR_CLICK if scale is None else scale
    at = xyz[point].astype(np.float64)
    d = float(np.sqrt(((xyz[held].astype(np.float64) - at) ** 2).sum(axis=1).min())) if held.any() else np.inf
    inside = (((xyz if among is None else xyz[among]).astype(np.float64) - at) ** 2).sum(axis=1) <= (scale * d) ** 2
    if among is None:
        return inside
    out = np.zeros(len(xyz), bool)
    out[among] = inside
    return out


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
