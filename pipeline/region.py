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
both stable, and the handle's own seed picks it. Where the category has a store, its instances say
how big a part is (`sizes`, from the prompt: pipeline.instances.shares_of): a first click takes the
most stable region within SIZE_TOL of the stored instances' shares of the scan, tries finer levels
when the coarsest offers none (a 17-point oven knob inside an 800-point atom), and takes the
click's own atom when nothing else is of such a size; docs/region.md has the measurements.

Further clicks on an instance: a Ctrl-click's region is what its seed would select on its own
(`negative_region`), kept out, also by the point-level border (FIX_REMOVED), until a further click
lies nearer to it than to the Ctrl-click (click_rules.UNREMOVE: a re-solve had taken the instance's own); a further click adds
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
refine_points); the click rules app.editing applies around a solve (nearer, near_click,
near_instance, lip, farthest_point and their switches) are in pipeline.click_rules. Each
further-click rule answers a measured failure; those measurements, what was tried and not kept,
and the speed work are in docs/region.md.
"""

from __future__ import annotations

import maxflow
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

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
ADD_AT_PRICE = True  # positive_region solves at the instance's own size price (None: its own sweep)
SPLIT_FREE = True  # points of an atom holding seeds of both signs are not tied to the atom-level side
CG_STEPS = 60  # conjugate-gradient steps of the point-level walker (warm-started at the atom cut)
RINGS = 6  # point-level refinement reaches this many kNN hops from the atom-level border
SIZE_TOL = 2.0  # a first click's region within this factor of a stored instance of its part is the right size
SIZE_OUT = 0.2  # ... and a region of another size counts this share of its stable prices
SIZE_LEVELS = True  # ... and where the coarsest fitting level offers none of the right size, the next finer ones are tried
SIZE_AGREE = 2  # ... and of at least this many of them where more are stored (a lone stray door of 0.28% beside two of 20-26%)
SIZE_COMMON = 0.1  # ... the right size: that of at least this share of the part's stored instances (not a stray fragment's)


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
    sizes: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """(mask (N,) bool over the scan's points, size price): `_region` on the graph's nodes. On a
    sampled graph (a large scan) each seed goes to the node that shares its superpoints in the
    most levels, the per-point inputs are read at the nodes, and every point takes the side of its
    nearest node of its own superpoint in the level the click used (Level.node)."""
    if graph.sample is None:
        return _region(graph, levels, positive, negative, base, other, logodds, price, removed, grow_only, method, refine, sizes)[:2]
    at = graph.sample
    pick = lambda a: None if a is None else np.asarray(a)[at]  # noqa: E731
    inside, price, chosen = _region(
        graph, levels, _seed_nodes(graph, levels, positive), _seed_nodes(graph, levels, negative),
        pick(base), pick(other), pick(logodds), price, pick(removed), grow_only, method, refine, sizes,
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
    sizes: np.ndarray | None = None,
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
    solve = _cut_solve if method == "cut" else _walk_solve
    sized = sizes is not None and len(sizes) > 0 and (price is None or grow_only)
    tries = levels[[id(lv) for lv in levels].index(id(chosen)):] if sized and SIZE_LEVELS else [chosen]
    for lv in tries:  # coarse to fine: the first level offering a region of a stored instance's size
        lab = lv.labels
        grow, keep = _unaries(lv, lab, lv.count, base, other, logodds, removed)
        pos_sp, neg_sp = np.unique(lab[positive]), np.unique(lab[negative])
        neg_sp = np.setdiff1d(neg_sp, pos_sp)
        if price is None:
            got = _most_stable(lv, pos_sp, neg_sp, grow, keep, solve, LAMBDAS, sizes if sized else None)
        elif grow_only:
            got = _most_stable(lv, pos_sp, neg_sp, grow, keep, solve, np.r_[LAMBDAS[LAMBDAS < price], price], sizes if sized else None)
        else:
            got = solve(lv, pos_sp, neg_sp, price * grow - keep), price
        if lv is tries[0]:
            first = (lv, got)
        if not sized or _fits(lv.size[got[0]].sum() / max(float(lv.size.sum()), 1e-12), sizes):
            break
    else:
        lv, got = first
    chosen, (inside, price) = lv, got
    lab = chosen.labels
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


def _most_stable(lv: Level, pos_sp, neg_sp, grow, keep, solve, prices, sizes=None) -> tuple[np.ndarray, float]:
    """The region optimal over the most grid prices, neither the seeds alone nor everything free,
    and the middle price of its run. `sizes`: the shares of the scan that the stored instances of
    the clicked part hold; a region of none of their sizes (`_fits`) counts SIZE_OUT of its prices,
    and the seeds alone are the region when they are of such a size and nothing else is."""
    found: dict[bytes, list] = {}
    for lam in prices:
        inside = solve(lv, pos_sp, neg_sp, lam * grow - keep)
        found.setdefault(np.packbits(inside).tobytes(), [inside, []])[1].append(lam)
    seeds_only = np.zeros(lv.count, bool)
    seeds_only[pos_sp] = True
    everything = np.ones(lv.count, bool)
    everything[neg_sp] = False
    total = max(float(lv.size.sum()), 1e-12)
    fits = lambda r: 1.0 if sizes is None else (1.0 if _fits(lv.size[r[0]].sum() / total, sizes) else SIZE_OUT)  # noqa: E731
    ranked = sorted(found.values(), key=lambda item: -len(item[1]) * fits(item))
    most = MAX_SHARE * lv.size.sum()  # a region over this share of the scan is the object, not one of its parts
    trivial = lambda r: np.array_equal(r[0], seeds_only) or np.array_equal(r[0], everything) or lv.size[r[0]].sum() > most  # noqa: E731
    pick = next((r for r in ranked if not trivial(r)), None)
    if sizes is not None and (pick is None or fits(pick) < 1):  # no other region of the right size: the seeds alone may be one
        pick = next((r for r in ranked if np.array_equal(r[0], seeds_only) and fits(r) == 1), pick)
    if pick is None:  # nothing between: the smaller of the two
        pick = min(ranked, key=lambda r: r[0].sum())
    return pick[0], float(np.sqrt(min(pick[1]) * max(pick[1])))


def _fits(share: float, sizes: np.ndarray) -> bool:
    """Whether `share` lies within SIZE_TOL of at least SIZE_COMMON of the stored instance shares
    `sizes` (one per stored instance), and of at least SIZE_AGREE of them where more are stored: a
    user's store holds stray fragments, and the ground truth odd ones (a 0.25% door beside 26%
    doors), whose size alone says little. Where few are stored, SIZE_COMMON alone let a lone
    stray pass (one door of three is a third of them): Refrigerator_10905's first click took a
    185-point region for its 16,304-point door, which then took 19 clicks (5 with SIZE_AGREE).
    On a sampled graph (a large scan) shares are of the graph's nodes, a voxel sample: about
    shares of the surface."""
    sizes = np.asarray(sizes, np.float64)
    if not len(sizes):
        return False
    near = (share <= sizes * SIZE_TOL) & (share * SIZE_TOL >= sizes)
    return bool(near.mean() >= SIZE_COMMON and near.sum() >= max(1, min(SIZE_AGREE, len(sizes) - 1)))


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
