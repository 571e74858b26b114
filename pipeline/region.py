"""Region clicks: the whole part instance under a click, solved on the superpoint graph.

A click is a seed. The region is a minimum cut of the superpoint adjacency graph whose edge
capacities are summed point-level boundary affinities (normal change, concave creases weighted
more than convex ones, color contrast, gaps), so cutting along a crease or a gap is cheap and
cutting through a flat, uniform surface is dear. Positive clicks are tied to the region, negative
ones (Ctrl-clicks) to the outside; points of other instances cost more to take, points the
instance held before its first click (a proposal) cost less, and where a detector gives per-point
part probabilities their log-odds are added.

Where the category has a store, the affinity is learned from it as well (pipeline.borders): the
hand-made terms see the grooves of flush drawers and door edges, but 18% (StorageFurniture) and
20% (Table) of the edges crossing a ground-truth instance border kept an affinity above 0.5 and
joined the two sides, so at the finest level 34 of 86 StorageFurniture instances could not reach
IoU 0.9 with any choice of atoms. A small classifier fit on the stored shapes' labeled edges gives
P(same instance); the affinity is the hand one times it (multiplying beat replacing it and the
minimum, leave-one-shape-out), and atoms split below LEARNED_CREASE instead of CREASE: crossing
edges over 0.5 fell to 6% / 9%, unreachable instances to 22 of 86 / 70 of 148 (Table from 87).

Which region? Without a detector nothing says how big a part is, so a size price `lam` per point
is swept over a geometric grid: the cut of each `lam` is the best region of that price, and the
regions are nested. The answer is the region that stays optimal over the widest range of prices
(the most stable one, as in MSER), not the seed alone (optimal for every large price) nor the
whole object (every small one). This needs no scale constant: a cabinet door and its handle are
both stable, and the handle's own seed picks it.

Further clicks on an instance: a Ctrl-click's region is what its seed would select on its own
(`negative_region`), kept out, also by the point-level border (FIX_REMOVED); a further click adds
what its seed would select on its own (`positive_region`, ADD) at the instance's price, rather than
re-solving at lower prices (that jumped to the next stable region, often the whole object). A
region over MAX_SHARE of the scan is never taken for a part (a flush drawer's first click took 91%
of a cabinet, the one larger stable region on offer). Points other instances hold only as proposed
cost PROPOSED of what confirmed ones cost, so a click can grow over a wrong proposal.

Why further clicks are bounded (measured on replayed `partslip simulate` labelings, Oven and
StorageFurniture): a Ctrl-click's re-solve at a finer level grew a door from 2,774 to 7,062 points
(ONLY_REMOVES); a Ctrl-click on a never-clicked proposal, having no positive seed, took the whole
instance (ANCHOR); a further click on a knob's missed half added the 4,000-point panel its coarse
atom shares (ADD_LIMIT, tried at finer levels); clicks on either side of a flush border took each
other's regions back and forth (VORONOI: `nearer`); and a superpoint straddling a flush door and
its frame kept its side against 18 Ctrl-clicks, each taking 1-25 points (SPLIT_FREE).
A click never takes points away either (ONLY_ADDS): the first click on a proposal (IoU 0.71)
swept to a 848-point region and dropped its 7,068 right points. And where even the click's finest
atom is over ADD_LIMIT (a thin table leg inside a superpoint of the floor or top), it adds only
what lies within NEAR_CLICK times the click's distance to the instance (`near_click`), since a
click goes to the middle of what it means: such clicks added 3,000-5,000 wrong points at a time.

Below superpoint level: the superpoints on both sides of the chosen cut form a band; a point-level
cut inside it (its outer points tied to their side, seeds tied to theirs) moves the border inside
superpoints, so a superpoint the cut runs through is split along the weakest surface.

Graph cut (PyMaxflow) or a random walker (scipy sparse solve) give the superpoint region. The cut
is the default (METHOD), by measurement: one click at the deepest point of each ground-truth
instance of the first 5 StorageFurniture shapes of ../shared/data/fused (from nothing, one level
at reg 0.05): mean IoU 0.51 with the cut, 0.39 with the walker; median 11 vs 61 ms CPU a click.
At the point level the walker is used (no pull towards short borders there).

Why instances end at the 20-click cap (measured from nothing, /tmp/h12t/traj.py, Table shapes 1-6
and StorageFurniture 1-8 in file order: 7.77 clicks per instance, 21.6% capped): the clicks
oscillate. On capped instances 60% of the points a further click adds lie outside the instance (71%
on the held-out shapes), and 23% of what a Ctrl-click removes is the instance's own; 18% of their
clicks lower the IoU. A tabletop at IoU 0.81 misses only its rim (934 of 982 missed points face
sideways), and a click in the middle of the front rim adds the flush drawer fronts and frame
coplanar with it (2,074 of 2,427 points); a Ctrl-click on a drawer's wrongly held top strip takes
the drawer's front over the convex 90-degree bend (607 of 731 points, IoU 0.79 -> 0.40). Only 13% of
the wrong points a click adds are ones a Ctrl-click had removed. Tried on those shapes and not kept:
bounding a further click to 2x its distance to the instance (8.21) or a Ctrl-click to 2x its
distance to the outside (9.00), both only after an instance's 5th click (8.24: fewer IoU drops, many
more tiny clicks); dropping a piece's parts thicker than 1.5x / 2.5x that distance (8.11 / 7.86: the
frame strips between drawers are as thin as the rim); BEND 2.5 (8.39); GAP 4 (8.36); COLOR 16
(7.85); CONCAVE 20 (7.98); RINGS 12 (7.77, the same: the walker's domain ends at the band atoms); a
piece only where every level agrees (7.68; on the held-out shapes 7.60 -> 7.60, and in
StorageFurniture store replays at 4+ stored 5.80 -> 6.05); stopping a click's piece halfway to what
Ctrl-clicks removed (7.73). The borders are missing from the affinity (flush, coplanar parts), not
from what a click does with it.

The rim (h12x; from nothing on the same tuning set, `traj.py $TUNE NAME=VALUE`, 7.77 on main;
store replays `MIN_STORED=4 ... rp.py /tmp/h12p/cap_C hand`, main: Refrigerator 168 clicks, 21
instances; StorageFurniture 253, 39). Convex bends dearer to cut (a factor on BEND for convex
bends only, concave creases kept at BEND x CONCAVE): 0.5 / 0.3 / 0.1 gave 7.78 / 7.69 / 7.88, and
0.3 on the held-out set 7.60 -> 7.85; CONCAVE 5: 7.91. A rim rule (points facing sideways to a
planar region, |cos| < 0.5, behind its surface, within 3 / 5 point spacings and connected to it):
7.94 / 8.26, Refrigerator replays 168 -> 189; only points at least half a spacing behind: 7.75,
replays 175. Why: on Table_23372 the tabletop's back edge face is unlabeled in the ground truth
(156 of the 332 points the rule added at the first click), and at later clicks it extended the
drawer fronts a region had already overshot into. What a Refrigerator door misses is not a
convex rim either: after one click (replay state 10) 866 of its 3,969 points are missed, 72% of
them facing front, a median 1.56 spacings in front of the panel: a raised frame round the panel,
which meets it at a concave step and so is cut off as a border. LIP takes it (`lip`): the free
points facing the region's way, 0.5 to LIP spacings in front of it and within LIP_REACH of it, in
faces that end there (LIP_ENDS: a proud face going on past LIP_REACH is a frame or a neighbour);
that door's IoU after one click goes 0.78 -> 0.94. Measured at LIP 3, main -> LIP:
- tuning set from nothing 7.77 -> 7.77 (every shape's clicks the same: no raised frames there);
  held-out set 7.60 -> 7.65 (StorageFurniture_46120 +5 clicks on one door, Table_33457 +3,
  Oven_101924 +1; its four Refrigerators unchanged);
- store replays, 4+ stored: Refrigerator 168 -> 138 (Refrigerator_11709's states 34 -> 14 and
  33 -> 23), StorageFurniture 253 -> 252, Oven 154 -> 154;
- with LIP_OUTSIDE (drop proud faces lying mostly within the region's outline, a handle plate):
  held-out 7.62, replays Refrigerator 156, StorageFurniture 253 (per point instead of per face:
  159 / 253); without LIP_ENDS: tuning 7.79, Refrigerator 148, StorageFurniture 253.
- `partslip bench region --points 300000 --graphs sampled --shapes 3` (without LIP_ENDS): median 12.8 -> 13.4 ms CPU
  a click (demo Table 54 -> 55 clicks).
- the real judge, `partslip simulate --category Refrigerator --orders 2` (LIP 3, LIP_OUTSIDE off),
  against main's orders 1-2 of the same shuffles: 4+ stored 6.46 -> 6.00 clicks per instance (168
  -> 156 over 26), from nothing 7.46 -> 7.04 (358 -> 338 over 48); the gain is Refrigerator_11709
  (with a store 34 / 33 -> 23 / 23, from nothing 32 -> 22), the loss Refrigerator_11846 (26 -> 32
  in one order).
Table replays (4+ stored) 672 -> 672. So LIP is on (3): it gains on framed doors (Refrigerator)
and costs 8 clicks of about 1,240 from nothing on the held-out shapes; the acceptance run of the
lead's final main measures it on all five categories (the closing note).

Flush slits and the band (s8h12f; the same commands: from nothing `traj.py $TUNE`, main 7.77 clicks
per instance, 21.6% capped; replays `MIN_STORED=4 ... rp.py /tmp/h12p/cap_C hand`, main
Refrigerator 138, StorageFurniture 252, Oven 154, Table 672). Why capped instances stay capped:
on Table_23372 a door and its frame are one plane (normals equal, no step along the normal, the
same texture) and the slit between them is a third of a point spacing wide: 20% of the edges
across a door's border kept an affinity over 0.5 (capacity 202 round a door, no cheaper than a cut
through the door), so even the finest atoms straddle (best reachable IoU from the finest atoms
0.73, 9 of 13 instances under 0.9; still 0.82 with levels down to reg 0.002), and a further click's
atom flooded the frame and the next drawer (one click: 2,824 points, 342 of them the door's). The
slit's walls are sampled, though: WALL (`walls`) cuts an edge that one of the wall points near its
middle separates (its plane between the two ends, facing across both): crossing edges over 0.5
fall to 4-8% round doors and drawers (capacity 202 -> 42), interior edges under 0.05 go 1.5% ->
1.7%. BAND (`near_instance`): a further click adds only what lies within 2.5 times its distance to
the instance; it is in the middle of what is missed, so a missed strip is about twice as thick as
that, and what lies farther is a flush neighbour its atom runs on into (BAND 2.0 / 3.5: 7.32 /
7.35 with the re-solve free to pass the band; keeping it out of the re-solve too: 7.37).
Measured, main -> WALL -> WALL + BAND: tuning set 7.77 -> 7.57 -> 7.37 (capped 21.6% -> 16.5% ->
13.4%); replays Refrigerator 138 -> 111 -> 112, StorageFurniture 252 -> 178 -> 180, Oven 154 ->
142 -> 142, Table 672 -> 671 -> 641; held-out set (`traj.py $HELD`, judged once at the end) 7.65
-> 6.81 (capped 11.0%). `partslip bench region --points 300000 --shapes 3`, one loaded machine, both
off -> on: sampled graph median 13.6 -> 15.8 ms CPU a click, graph+levels about 0.95 -> 1.7 s;
full point graph 42.6 -> 51.0 ms (Chair 42.6 -> 77.9), graph+levels about 2.8 -> 5.7 s. Where no signal is left (Table_23372's and Table_25308's legs
against the side panels, and the tabletop's flush sides: the border edges over 0.5 are coplanar,
cos > 0.99, no offset along the normal, at the usual spacing, and Table_25308 is one flat colour,
std 0), only the clicks place the border. Tried and not kept: a further click or Ctrl-click
changing only its own piece, no re-solve (4 shapes 10.53 -> 11.61; Ctrl-clicks only: 11.25: the
re-solve's point-level border is worth more than what it undoes); a Ctrl-click's re-solve taking
out only points nearer to it than to the positive clicks (10.42 -> 11.28); an edge's affinity
capped by the path through the point nearest its middle (door capacity 202 -> 141, interior
median 0.59 -> 0.54: weaker than the walls); walls from all points' 8 nearest (about the same
cuts, twice the CPU); edge triangle support (leaking edges cross with as many triangles as
interior ones).

Speed, with every result unchanged (s8h12l; per-click (ins, sem) hashes of `traj.py`-style runs
from nothing, old main vs this code, equal on Table_23372, StorageFurniture_45261,
Refrigerator_10797, Oven_101808, Bottle_3517 and the bench's Chair / Table / StorageFurniture at
300k on both graphs; point_graph and every Level equal). `lip`'s nearest-region-point queries were
most of a large click: a point facing one way keeps its nearest region point only where that one
faces it, so points with no region point facing their way within reach are dropped first
(`_facing_near`; a seat's underside, 16 spacings off, was half of them), and the rest are asked of
a 64-leaf midpoint tree (`_nearest`; the default tree answers ties); its box test runs one axis at
a time in float32 with exactly rounded bounds (`_in_box`). `near_instance` settles most points on a
voxel sample of the instance (`_within`). `walls` queries only the edge midpoints whose grid cube
touches a wall point's (`_maybe_within`). Measured CPU, old and new run side by side on the loaded
machine (load average about 9 on 2 cores, so the absolute numbers are high), bench demo shapes at
300k: summed click CPU over the labeling, full graph Chair 8.1 -> 4.2 s, Table 7.2 -> 4.8 s,
StorageFurniture 0.43 -> 0.38 s; sampled Chair 0.50 -> 0.43 s, Table 1.66 -> 1.34 s; median click
full Chair 76 -> 72 ms, Table 64 -> 47, StorageFurniture 19 -> 20; sampled 16.5 -> 14.5, 30.9 ->
24.6, 12.4 -> 12.9; graph + levels full Chair 7.9 -> 7.1 s, Table 6.5 -> 5.1, StorageFurniture 4.9
-> 3.9. The heavy clicks are what fell (`lip` 2.6x, `near_instance` 5x less CPU over the Chair's
clicks); what is left in a large click is `lip`'s queries of points that do lie near the region
and `refine_points`' walker.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import maxflow
import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve
from scipy.spatial import ConvexHull, QhullError, cKDTree

from pipeline.scan import Scan
from pipeline.superpoints import CUT_POINTS, KNN_WORKERS, Superpoints, knn_edges, sample_of_points, voxel_sample

CONCAVE = 10.0  # a concave crease (parts meet there) weighs this much more than a convex bend
BEND = 1.0  # affinity falls as exp(-BEND * (1 - cos angle)) across a convex bend
COLOR = 8.0  # ... and as exp(-COLOR * |rgb difference| / 255 / sqrt 3)
GAP = 2.0  # ... and as exp(-GAP * (d / median d - 1)) beyond the typical point spacing
WALL = 0.01  # ... and by this factor where the edge passes through a sampled surface: a slit's wall (walls; 1: off)
WALL_RADIUS = 1.5  # ... a wall point lies within this many point spacings of the edge's middle
WALL_ACROSS = 0.5  # ... and faces across the edge's surface: |cos| to both ends' normals below this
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
CREASE = 0.05  # point edges below this affinity split a superpoint into atoms
BORDERS_IN = "both"  # a learned affinity sets the cut's capacities and the atoms ("both") or the atoms only ("atoms")
LEARNED_CREASE = 0.15  # ... with a learned border affinity (hand x P(same)): leave-one-out on fused Table, best reachable IoU 0.77 at 0.05, 0.81 at 0.15, 0.80 at 0.3
LIP = 3.0  # app.editing: a click's planar region takes the faces standing proud round it, facing its way, up to this many spacings in front (lip; 0: off)
LIP_REACH = 6.0  # ... and this many spacings from it
LIP_ENDS = True  # ... only faces that end within LIP_REACH (not a frame or a neighbour going on past it)
LIP_OUTSIDE = False  # ... only outside the region's outline (its convex hull in its plane), not a handle plate on it
LIP_PLANAR = 0.7  # ... where at least this share of the region faces along its main normal (|cos| > 0.9)
BAND = 2.5  # app.editing: a further click adds only what lies within BAND times its distance to the instance (near_instance; 0: off)
UNREMOVE = True  # app.editing: a further click frees what earlier Ctrl-clicks removed that lies nearer to it than to them (the REMOVED price and FIX_REMOVED; False: kept out)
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
    split: np.ndarray | None = None  # (E,) the affinity atoms split by, where it is not `affinity` (BORDERS_IN "atoms")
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
            g.edges, g.affinity, g.degree, g.weights, grid.idx, sample_of_points(grid, scan.xyz), scan.xyz, cKDTree(sub.xyz), g.crease, g.split, g.spacing,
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
    crease, split = CREASE, None
    if borders:
        from pipeline import borders as learned

        combined = learned.combine(affinity, learned.same_probability(borders, scan, edges))
        crease = LEARNED_CREASE
        if BORDERS_IN == "atoms":
            split = combined
        else:
            affinity = combined
    degree = np.bincount(u, affinity, scan.n) + np.bincount(v, affinity, scan.n)
    n_ = scan.n
    weights = sparse.coo_matrix((np.r_[affinity, affinity], (np.r_[u, v], np.r_[v, u])), shape=(n_, n_)).tocsr()
    return PointGraph(edges, affinity, degree, weights, crease=crease, split=split, spacing=spacing)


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
    split = graph.affinity if graph.split is None else graph.split
    keep = (labels[e[:, 0]] == labels[e[:, 1]]) & (split >= graph.crease)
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
