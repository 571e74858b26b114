"""The region clicks' graph (pipeline.region solves on it): the scan's kNN point graph with a
boundary affinity per edge (convex bends, concave creases weighted more, colour, gaps, the walls
of flush slits, times a learned border model's P(same instance) where the category has one), its
voxel-sample graph above SAMPLE_ABOVE points, and each superpoint partition aggregated onto it as
a Level of atoms. Built once per scan (RegionCache); the measurements behind the constants are in
docs/region.md."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.scan import Scan
from pipeline.superpoints import CUT_POINTS, KNN_WORKERS, Superpoints, knn_edges, sample_of_points, voxel_sample

CONCAVE = 10.0  # a concave crease (parts meet there) weighs this much more than a convex bend
BEND = 1.0  # affinity falls as exp(-BEND * (1 - cos angle)) across a convex bend
COLOR = 8.0  # ... and as exp(-COLOR * |rgb difference| / 255 / sqrt 3)
GAP = 2.0  # ... and as exp(-GAP * (d / median d - 1)) beyond the typical point spacing
WALL = 0.01  # ... and by this factor where the edge passes through a sampled surface: a slit's wall (walls; 1: off)
WALL_RADIUS = 1.5  # ... a wall point lies within this many point spacings of the edge's middle
WALL_ACROSS = 0.5  # ... and faces across the edge's surface: |cos| to both ends' normals below this
CREASE = 0.05  # point edges below this affinity split a superpoint into atoms
LEARNED_CREASE = 0.15  # ... with a learned border affinity (hand x P(same)): leave-one-out on fused Table, best reachable IoU 0.77 at 0.05, 0.81 at 0.15, 0.80 at 0.3
MIN_ATOM = 5  # smaller pieces of a superpoint are specks, not atoms
# Scans of more points than this get their region graph and levels on the superpoints' own voxel
# sample (pipeline.superpoints.voxel_sample): at 2M points the full point graph held ~1.8 GB and a
# click cost ~200 ms. A click still acts on every point: each point follows the nearest sample of
# its own superpoint, so borders along superpoints stay exact, the rest fall at the sample spacing.
SAMPLE_ABOVE = CUT_POINTS
NEAR_SAMPLES = 8  # a point whose voxel's sample lies in another superpoint looks this far for one of its own


@dataclass(frozen=True, eq=False)
class PointGraph:
    """The scan's kNN graph with a boundary affinity in (0, 1] per edge (1 = same smooth surface)."""

    edges: np.ndarray  # (E, 2) int64, u < v
    affinity: np.ndarray  # (E,) float64
    degree: np.ndarray  # (N,) float64, summed affinity of each point's edges
    weights: sparse.csr_matrix  # (N, N) symmetric affinities: row slices keep a click's work local
    sample: np.ndarray | None = None  # (M,) scan indices of the graph's nodes (None: every point is one)
    node_of: np.ndarray | None = None  # (N,) the node standing for each scan point (its voxel's sample)
    xyz: np.ndarray | None = None  # (N, 3) the scan's points (a sampled graph's), not copied
    tree: cKDTree | None = None  # over the sample's points
    crease: float = CREASE  # edges below this affinity split superpoints into atoms (LEARNED_CREASE: a learned affinity)
    spacing: float = 0.0  # median kNN edge length (the sample's on a sampled graph)

    @property
    def n(self) -> int:
        """Nodes of the graph (the scan's points, or its sample's)."""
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
    cut_edges: np.ndarray  # (B, 2) int64 point edges between two atoms: where a border can start
    node: np.ndarray | None = None  # (N,) on a sampled graph: each point's nearest node of its own superpoint

    @property
    def count(self) -> int:
        return len(self.size)


def point_graph(scan: Scan, k: int = 10, max_points: int | None = None, borders: str | None = None) -> PointGraph:
    """kNN edges and their affinities; computed once per scan. Above `max_points` points
    (default SAMPLE_ABOVE), the graph of the scan's voxel sample, with the node of every point.
    `borders`: a border model learned from the category's stored shapes (pipeline.borders); the
    affinity is then the hand-made one times its P(same instance) (`borders.combine`)."""
    max_points = SAMPLE_ABOVE if max_points is None else max_points
    if scan.n > max_points:
        grid = voxel_sample(scan.xyz, max_points)
        sub = scan.subset(grid.idx)
        g = point_graph(sub, k, max_points=grid.idx.size, borders=borders)
        return PointGraph(
            g.edges, g.affinity, g.degree, g.weights, grid.idx, sample_of_points(grid, scan.xyz), scan.xyz, cKDTree(sub.xyz), g.crease, g.spacing,
        )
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
    spacing = float(np.median(d)) if len(d) else 0.0
    if WALL < 1.0 and len(d):
        affinity = np.where(walls(x, n, edges, spacing), affinity * WALL, affinity)
    crease = CREASE
    if borders:  # a learned affinity sets both the cut's capacities and the atoms
        from pipeline import borders as learned

        affinity = learned.combine(affinity, learned.same_probability(borders, scan, edges))
        crease = LEARNED_CREASE
    degree = np.bincount(u, affinity, scan.n) + np.bincount(v, affinity, scan.n)
    n_ = scan.n
    weights = sparse.coo_matrix((np.r_[affinity, affinity], (np.r_[u, v], np.r_[v, u])), shape=(n_, n_)).tocsr()
    return PointGraph(edges, affinity, degree, weights, crease=crease, spacing=spacing)


def walls(x: np.ndarray, n: np.ndarray, edges: np.ndarray, spacing: float, k: int = 8) -> np.ndarray:
    """(E,) bool: kNN edges that pass through a sampled surface. A flush door and its frame are
    coplanar (the same normal, no step, the same colour), so the edges jumping the slit between them
    keep a high affinity; the slit's walls are sampled, though, facing across. An edge is cut where
    one of the `k` wall points nearest its middle (points with a neighbour facing across theirs),
    within WALL_RADIUS spacings, faces across both its ends' normals (|cos| < WALL_ACROSS) and has
    them on either side of its plane. A convex corner's side face has both ends of a front edge on
    one side, so it cuts nothing; a wall's plane reaches a little past where the wall ends (a
    concave corner), and cuts a few edges round it."""
    u, v = edges[:, 0], edges[:, 1]
    cut = np.zeros(len(u), bool)
    wall = np.unique(edges[np.abs(np.einsum("ij,ij->i", n[u], n[v])) < WALL_ACROSS])
    if not len(wall):
        return cut
    mid = (x[u] + x[v]) / 2
    ask = np.flatnonzero(_maybe_within(x[wall], mid, WALL_RADIUS * spacing))  # the rest have no wall point near
    if not len(ask):
        return cut
    dist, near = cKDTree(x[wall]).query(mid[ask], k=min(k, len(wall)), distance_upper_bound=WALL_RADIUS * spacing, workers=KNN_WORKERS)
    dist, near = dist.reshape(len(ask), -1), near.reshape(len(ask), -1)
    hit = np.zeros(len(ask), bool)
    au, av = u[ask], v[ask]
    xu, xv, nu, nv = x[au], x[av], n[au], n[av]  # gathered once, not per neighbour rank
    for j in range(near.shape[1]):
        a = np.flatnonzero(np.isfinite(dist[:, j]) & ~hit)
        w = wall[near[a, j]]
        keep = (w != au[a]) & (w != av[a])
        a, w = a[keep], w[keep]
        if not len(a):
            continue
        nw, xw = n[w], x[w]
        side_u = np.einsum("ij,ij->i", xu[a] - xw, nw)
        side_v = np.einsum("ij,ij->i", xv[a] - xw, nw)
        across = (np.abs(np.einsum("ij,ij->i", nw, nu[a])) < WALL_ACROSS) & (np.abs(np.einsum("ij,ij->i", nw, nv[a])) < WALL_ACROSS)
        apart = (side_u * side_v < 0) & (np.minimum(np.abs(side_u), np.abs(side_v)) > 0.05 * spacing)
        hit[a[across & apart]] = True
    cut[ask[hit]] = True
    return cut


def _maybe_within(points: np.ndarray, query: np.ndarray, radius: float, fine: int = 1, max_cells: int = 1 << 25) -> np.ndarray:
    """(Q,) bool, True for every `query` point with a `points` point within `radius` (and some
    without): those whose cube of side `radius` / `fine` lies within `fine` cubes of an occupied
    one along each axis (a point within `radius` does). Exact as a filter. All True where the
    grid would be over `max_cells` cubes."""
    side = radius / fine * (1 + 1e-6)
    if not len(points) or not side > 0:
        return np.ones(len(query), bool)
    origin = points.min(axis=0) - fine * side
    cp = np.floor((points - origin) / side).astype(np.int64)  # >= fine: the grid has room for the neighbours
    dims = cp.max(axis=0) + fine + 1
    if float(np.prod(dims.astype(np.float64))) > max_cells:
        return np.ones(len(query), bool)
    flat = lambda c: (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]  # noqa: E731
    occupied = np.unique(flat(cp))
    grid = np.zeros(int(np.prod(dims)), bool)
    reach = range(-fine, fine + 1)
    for dx in reach:
        for dy in reach:
            for dz in reach:
                grid[occupied + (dx * dims[1] + dy) * dims[2] + dz] = True
    at = np.zeros(len(query), np.int64)
    inside = np.ones(len(query), bool)
    for axis in range(3):  # one axis at a time: a large scan's edge midpoints are tens of MB a copy
        c = np.floor((query[:, axis] - origin[axis]) / side)
        inside &= (c >= 0) & (c < dims[axis])
        at = at * dims[axis] + np.clip(c, 0, dims[axis] - 1).astype(np.int64)
    return grid[at] & inside


def atoms(graph: PointGraph, labels: np.ndarray, min_size: int = MIN_ATOM) -> np.ndarray:
    """(N,) pieces of each superpoint between its inner creases: the connected components of its
    points over edges with affinity >= the graph's crease (CREASE, or LEARNED_CREASE); pieces
    under `min_size` points rejoin their superpoint's largest piece. So a cut can run through a
    superpoint that straddles a crease."""
    e = graph.edges
    keep = (labels[e[:, 0]] == labels[e[:, 1]]) & (graph.affinity >= graph.crease)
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
    full = superpoints.labels
    labels = atoms(graph, (full if graph.sample is None else full[graph.sample]).astype(np.int64))
    s = int(labels.max()) + 1 if labels.size else 0
    a, b = labels[graph.edges[:, 0]], labels[graph.edges[:, 1]]
    cross = a != b
    key = np.minimum(a[cross], b[cross]) * s + np.maximum(a[cross], b[cross])
    keys, inverse = np.unique(key, return_inverse=True)
    capacity = np.bincount(inverse.ravel(), graph.affinity[cross], len(keys))
    pairs = np.stack([keys // s, keys % s], axis=1)
    size = np.bincount(labels, minlength=s).astype(np.float64)
    volume = np.bincount(labels, graph.degree, s)
    node = None if graph.sample is None else _own_nodes(graph, full)
    return Level(superpoints, labels, pairs, capacity, size, volume, graph.edges[cross], node)


def _own_nodes(graph: PointGraph, labels: np.ndarray) -> np.ndarray:
    """(N,) each point's node: its voxel's sample, or where that lies in another superpoint the
    nearest of its NEAR_SAMPLES nearest samples that shares its own (its voxel's when none does)."""
    node = graph.node_of.copy()
    at = labels[graph.sample]
    other = np.flatnonzero(at[node] != labels)
    if len(other):
        _, near = graph.tree.query(graph.xyz[other], k=min(NEAR_SAMPLES, graph.n), workers=KNN_WORKERS)
        near = near.reshape(len(other), -1)
        own = at[near] == labels[other][:, None]
        found = own.any(axis=1)
        node[other[found]] = near[found, own[found].argmax(axis=1)]
    return node


LEVEL_REGS = (0.2, 0.05, 0.015)  # granularities computed per scan for region clicks, coarse to fine


def compute_levels(scan: Scan, regs: tuple[float, ...] = LEVEL_REGS, known: dict | None = None, cut=None) -> list[Superpoints]:
    """Superpoints at a few granularities, coarse to fine: once per scan, in the background.
    `known` {reg: Superpoints} are reused (the scene's own cut); `cut(scan, reg)` makes the others
    (default compute_superpoints; the app's sessions cut large scans apart: pipeline.apart)."""
    from pipeline.superpoints import compute_superpoints

    known = known or {}
    cut = cut or (lambda s, r: compute_superpoints(s, reg=r))
    return [known[r] if r in known else cut(scan, r) for r in sorted(regs, reverse=True)]


class RegionCache:
    """A scan's point graph and the Level of each superpoint partition, built on first use."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # the background warm-up and a click may meet
        self._scan: Scan | None = None
        self._graph: PointGraph | None = None
        self._levels: dict[int, tuple[Superpoints, Level]] = {}
        self._borders: str | None = None  # the category's learned border model (pipeline.borders)
        self._built_with: str | None = None

    def set_borders(self, model: str | None, warm: tuple[Scan, list[Superpoints]] | None = None) -> None:
        """Use a learned border model (None: the hand-made affinity); the graph is rebuilt on next
        use, or now in a background thread for `warm` (scan, partitions)."""
        with self._lock:
            self._borders = model or None
        if warm is not None:
            threading.Thread(target=self.get, args=warm, name="region borders", daemon=True).start()

    def get(self, scan: Scan, partitions: list[Superpoints]) -> tuple[PointGraph, list[Level]]:
        with self._lock:
            return self._get(scan, partitions)

    def _get(self, scan: Scan, partitions: list[Superpoints]) -> tuple[PointGraph, list[Level]]:
        if self._scan is not scan or self._built_with != self._borders:
            self._scan, self._graph, self._levels = scan, point_graph(scan, borders=self._borders), {}
            self._built_with = self._borders
        out = []
        for sp in partitions:
            hit = self._levels.get(id(sp))
            if hit is None or hit[0] is not sp:
                hit = (sp, level(self._graph, sp))
                self._levels[id(sp)] = hit
            out.append(hit[1])
        return self._graph, out
