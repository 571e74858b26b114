"""Superpoint descriptors of the prototype detector, under any rotation of the scan, from moments.

Each superpoint is described by where it sits in the object (position relative to the object's
bounding box, height), its size and PCA shape, its mean normal and what its neighbours look like
(no colors: a part's color belongs to one object, not to the part). Everything but the bounding
box is a function of per-superpoint raw moments (count, mean, covariance, mean normal), so the
descriptors of the scan under R are cheap for many candidate rotations R: that is how the
detector picks the scan's canonical frame (`pipeline.detectors.prototype.orient`).

Normals are used as given: flipping them to point away from the centroid (as the loader orients
estimated ones) cost 3.5 mIoU and 8 mAP50 at K=8 on the dev split (seed 0: 50.0/23.6 against
53.5/32.0), the scans' own normals carry which side of a surface was seen.

Scans without normals (issue 11, h11v): the loss is the cut's granularity, not the estimated
normals as descriptors. On the dev split's Bottle_3615 (K=8, seed 0) lid IoU is 96.2 with file
normals on their cut, 96.8 with estimated normals on that same cut, 58.8 with estimated normals
on their own cut and 54.2 with file normals on the estimated normals' cut: estimated normals vary
more on the small curved lid (neighbour cos 0.68 against 0.85), so it is cut into 118 flat
pieces instead of 34, each looking like the body's wall. The oracle of that cut is as good
(98.4 against 99.7), and neither a coarser cut (reg 0.1), k=32 normals, a sign-free normal
embedding nor smoothed normals gave fewer than 107 lid pieces. Measured and not kept (dev split,
K=8, `python -m tests.robustness`, canonical / no normals / 10k mIoU; main: 58.3 / 54.5 / 54.4
over seeds 0 1 2, 58.5 / 54.5 / 54.2 on seed 0, where drawing the variant rows with another
seed alone gave 57.7 / 54.4 / 52.9):
- log(superpoint count) as a column on every scan: 56.4 / 57.2 / 53.9 (3 seeds; canonical mAP50
  49.7): the scans without normals gain 2.7 but each training shape's count is also its identity;
- flags "normals estimated" (recomputed on 200 points: the loader's PCA normals match exactly)
  and "under 50k points": 58.1 / 54.1 / 53.7 (3 seeds; 1-shot 52.0 / 50.4); with log(count)
  only on scans with estimated normals: 57.7 / 54.3 / 53.7 (3 seeds);
- pooled moments of each superpoint and its neighbours (size, spreads, shape, axis, normal):
  56.9 / 50.5 / 52.0 (seed 0, with the next);
- variant rows drawn per variant (prototype.VARIANT_SHARE split evenly): 56.3 / 53.6 / 52.1
  (seed 0); the two variants' cuts are about as fine already (three Bottle test shapes: 465-746
  superpoints without normals, 557-814 at 10k), so it changed little but which rows were drawn.
Next session (h11n), also not kept, seed 0, the same three mIoU against 58.5 / 54.5 / 54.2. Moments
of the points within a fixed metric radius of each superpoint, as 20 more columns (0.15 / 0.3 of the
scan's RMS radius): 57.1 / 53.5 / 52.8 and 55.8 / 52.9 / 53.3. Size relative to the scan's median
superpoint, in place of size / scan points: 56.5 / 55.9 / 52.7. The size column moved by the store's
mean grain (log median superpoint / points) of the scan's input regime (estimated normals, told by
recomputing 32 points' normals; under 50k points): 58.9 / 53.9 / 53.2; also the spreads: 60.3 / 53.2
/ 54.5 (canonical over seeds 0 1 2: 59.7 against 58.3, StorageFurniture 56.4 against 53.3: a lead
for the 8-shot mIoU, but the no-normals loss grows to 7); by the scan's own grain against the
store's file-normal grain: 57.7 / 52.9 / 53.8. Probabilities smoothed over superpoints within 0.25
of the RMS radius instead of graph neighbours: 57.6 / 54.0 / 53.0. kNN among the training rows of
the scan's own regime: 58.1 / 55.0 / 54.5, with every variant row kept for it: 58.6 / 54.3 / 54.3.
Variant rows weighted x2 / x0.5: 58.4 / 54.0 / 53.6 and 58.6 / 54.9 / 52.7. None is past the
one-seed noise (about 1.5). Granularity is not all of it: Bottle_3517's lid is cut into 52 pieces
with estimated normals against 49 with the file's, and still falls from 82 to 60 IoU.
Next session (h11c), the same three mIoU (main 58.3 / 54.5 / 54.4 over seeds 0 1 2, 58.5 / 54.5 /
54.2 on seed 0), none kept. The cut's normals weighted 0.3 on scans with estimated normals
(told by recomputing 200 points' PCA normals: the loader's all match to |cos| > 0.99999, a file's
at most 93% even to 0.999, Box_100162; h11v's 0.999 / 90% test took 5 of the 129 dev scans' file
normals for estimated ones):
StorageFurniture_35059 540 -> 290 superpoints (file normals 199), Bottle_3615's lid 116 -> 75
(31), oracle unchanged; 57.7 / 55.2 / 52.2 over 3 seeds (mAP50 50.5): no normals -2.5, but 10k
falls 2.2 on every seed (-5.5) and canonical 0.6. Per shape (seed 0) Bottle's lid moves both ways
(3615 59 -> 67, a8848 75 -> 85, 3517 61 -> 43: coarser neck pieces taken for lid). Weighted 0.5:
57.7 / 54.2 / 52.9 (3 seeds), canonical and 10k down as much without the no-normals gain.
The cut always on normals estimated from the points (the file's normals only as descriptors), so
the no-normals copy is cut as the canonical one: canonical falls to 54.0 (55.5 with the 0.3
weight; seed 0, not run further). The 10k cut is finer than the 50k one, not coarser: 1.25-1.6x
the superpoints on the Bottle test shapes, the lids up to 2.6x (Bottle_3615: 77 against 31);
reg 0.1 and 0.2 leave the 10k lid's count (77, 77), a merge size of 4 at 10k (SPARSE_MIN_SIZE 2)
brings it to 48 but loses handles (StorageFurniture_45213's oracle 0.89 -> 0.85): 56.8 / 54.2 /
51.7 (seed 0). Lid IoU per Bottle test shape (seed 0, canonical / no normals / 10k): 3517 82 / 61
/ 86, 3615 96 / 59 / 80, 3763 73 / 74 / 73, 4084 100 / 99 / 82, 4427 99 / 98 / 97, 5861 67 / 75 /
70, 6493 100 / 100 / 86, 8736 92 / 84 / 78, a8848 82 / 75 / 67: no normals loses on 3517 and 3615
(3517 at a file-like count, 57 lid pieces against 49); 10k on five, missed lid (3615, 4084) as
much as lid spread into the neck (6493, a8848).
Next session (s8h11n), with scans with a file's normals held bit for bit (so the training rows,
the no-normals variant's cut included, stay as they were): seed 0, main 58.8 / 54.4 / 54.4. The
0.3 weight on the test scan's cut alone: no normals 53.2 (its rows no longer match the variant's);
also labeled on the cut at full weight, each superpoint taking 0.5 / 0.65 of its points' mean
probabilities there (`prototype.SECOND_CUT_SHARE`): 55.0 / 55.1 (0.65 over seeds 0 1 2: 55.1 /
55.3 / 54.8), 0.8 55.4, 1 (kept) 55.6 / 56.2 / 55.3 over seeds 0 1 2, 55.7 against canonical 58.5
(-2.8; 10k and canonical bit for bit main's); with the scan's own cut at weight 0.2 instead of 0.3
also 55.6; the full-weight cut's superpoints taking 0.35 of the 0.3 cut's labels instead 54.7; with
the mirrored scan's labels averaged in too (0.5) 54.7. On the 10k copies, test-time only (their training rows fixed):
labeled also on a cut merging pieces of 4 points 54.1, on a k=10 cut 53.5, mirror averaged 54.2,
smoothing weight 1 twice 52.1 (Bottle 80.6 -> 84.3, StorageFurniture 47.9 -> 38.3: handles
smoothed into doors). Orientation is right on every Bottle test shape at 10k (seed 0).
Next session (s9h11k): the 10k cut is not what loses. The superpoint oracle (each superpoint its
true majority part, official mIoU, dev split seed 0) is 99.6 / 99.3 on Bottle and 84.3 / 82.2 on
StorageFurniture (canonical / 10k) while the prototype gives 87.8 / 80.9 and 53.5 / 47.7, and
orientation is right on every StorageFurniture test shape at 10k but one (46896, which the prototype
labels at 0 either way). A second model fitted on the stored shapes' 10k-variant rows and averaged
in on sparse scans (`prototype:sparse=1`) gave 10k 54.8 over seeds 0 1 2 against 54.3, for about
4 s more CPU per tune: off (numbers at prototype.SPARSE_SHARE).
Next session (s10h11k), 10k copies, K=8, seed 0 unless said (`python -m tests.robustness --kinds
10k`, mIoU with Bottle / StorageFurniture / Table; main 54.4 = 80.6 / 47.9 / 34.6, reproduced; seeds
1 2 54.2 each), none kept. Which superpoints
flip: against the same test shape's 50k superpoints of the same true part,
the 10k ones sit lower on log1p(degree) (-0.9 training standard deviations: the 4-neighbour graph)
and on the two largest spreads (-0.8, -0.6: the finer cut), and Bottle_3615's lid pieces
(lid recall 1.00 -> 0.83) are thin patches whose main axis lies around the cap instead of up it (smallest
spread -1.7, main axis y -1.3, x +1.1): they look like the body's wall; the stored shapes' 10k
variant rows show the same shifts (degree -1.2, spreads -0.4), so the model has seen them. Point
accuracy falls in superpoints of every size (Bottle 3-20 points 0.93-0.96, 100+ 0.99; StorageFurniture
100+ 0.94 -> 0.91), not in the finest alone; each member alone loses as much (MLP 56.9 -> 50.4, kNN
53.0 -> 47.4, LightGBM 54.9 -> 49.4; the three together 58.8 -> 54.4). Tried: degree counted on a
10-neighbour graph on sparse scans (train and test) 53.7 (canonical 58.1, no normals 56.2), with
that graph also for the neighbour context and smoothing 53.0; the scan upsampled 5x (copies jittered
in the tangent plane within 0.5 / 1.0 of the neighbour spacing) and labeled on its dense cut, the
points' mean over their copies, 54.1 / 54.1 (its cut is no coarser: Bottle_3615 923 / 717
superpoints against 814); the sparse cut (train variants and test) at k 10, reg 0.2 48.0 (77.8 /
37.0 / 29.2: handles), k 6, reg 0.2 54.0 (81.2 / 50.2 / 30.6; canonical 57.0); k 4 with position
weight 0.1 and reg 0.2, which matches the 50k cut's superpoint count with the same oracle
(Bottle_3615 632 against 631, StorageFurniture_45526 206 against 208; the 4-neighbour graph is
connected, and reg alone barely coarsens it) 53.8 (78.4 / 52.5 / 30.5; canonical 58.7 / 51.9);
test-time ensembles of the own cut with other cuts of the 10k scan, per-point probabilities averaged
onto the own superpoints (training unchanged, so canonical and no normals bit for bit): k 6 reg 0.2,
k 5, merge size 3 54.7 (83.5 / 46.6 / 34.0; seeds 1 2 54.9; 3-seed mean 54.8, +0.5, as sparse=1,
for three more cuts per Propose), with sparse=1 too 54.9, k 6 reg 0.2 alone 53.5 (83.5 / 46.0 /
31.1), k 5 + merge size 3 + position 0.3 54.1, position 0.1 reg 0.2 54.1 (82.2 / 49.7 / 30.3), three
80% subsamples (cut, labeled, the rest by nearest point) 53.9. Every lever is a trade between the
categories (a coarser cut or more smoothing: Bottle up, StorageFurniture handles and Table down; a
cut matching the 50k one: StorageFurniture up, Bottle and Table down), and none moved the mean past
the one-seed noise.
Measured and not kept (s11k10; the code is not in the repo): sparse scans also take the label transfer from the stored shapes
(blended at 0.6, at most 8 references), which does not depend on the
cut, but only where the members' class is one the transfer labels well on the stored shapes
themselves (a leave-one-out at tune time: each class's IoU with every stored shape labeled
by the others: lid 0.49, door 0.76, handle 0.0, tabletop 0.86), and the three extra cuts above
(averaged onto the scan's own superpoints). 10k mIoU, seed 0 (this venv's main 54.2 / 44.7, Bottle 80.0,
StorageFurniture 48.1, Table 34.4; not the 54.4 of before, cuts fresh): transfer at 0.3 on every
superpoint 54.5, 0.6 51.5 (StorageFurniture 35.5: handles voted door); trust-gated 0.6 55.1
(82.9 / 47.6 / 34.7), 0.8 54.8; the cuts alone 54.7; cuts + transfer at 0.3 53.7; cuts + gated 0.6
(with the leave-one-out on each reference's own sample) 55.1 / 55.2 / 55.2 over seeds 0 1 2
(mean 55.2, mAP50 44.7; Bottle 85.1, StorageFurniture 46.6, Table 33.7): -3.3 against canonical
58.5, from -4.3 (target -3: not met). Dense scans bit for bit (the references are used on sparse scans
only; canonical, no normals, z-up, rotated unchanged by construction, checked on Bottle's canonical
test shapes). Cost: tune +1.4-1.6 s CPU for the leave-one-out (8 references, loaded machine; `partslip bench
detect`, 16 StorageFurniture shapes, from the store 7.5 -> 10.3 s CPU, warm 6.0 -> 7.4);
Propose on a 10k scan 0.65-1.35 -> 3.8-5.7 s CPU (four cuts, each with 16 alignments: the
transfer's point votes could be computed once for all four cuts). Not kept: Propose on a sparse scan 4-5x dearer for +1.0, and tests/test_canonical.py's z-up kettle (5000 points, so sparse) fails with
both on: labels right upright / z-up 0.805 / 0.805 off, 0.838 / 0.810 cuts alone, 0.854 / 0.810
transfer alone, 0.887 / 0.811 both: the z-up frame is found 6 degrees off and the box-normalized
transfer gains nothing there (orientation must be exact for it).
Next session (s12k10), kept: the gated transfer alone (no extra cuts) with the sparse model on
(`PrototypeDetector.sparse`, now the default, with a cheaper MLP: SPARSE_EPOCHS 100, and the first
model's LightGBM) gives 10k 56.1 / 56.0 / 55.6 over seeds 0 1 2 (mean 55.9, mAP50 44.5; Bottle 83.9,
StorageFurniture 49.3, Table 34.6), **-2.6** against canonical 58.5 (58.9 / 58.4 / 58.2, bit for bit
main's: dense scans never see either). This venv's main: 54.2 / 54.2 / 54.2 (-4.3). Each alone, 3
seeds: the gated transfer 55.2 (s11k10's code less its cuts, with the turn; seed 0 55.1 without);
the sparse model as it was (300 epochs, its own LightGBM) with the transfer 56.1 / 55.9 / 56.1, so
the transfer and the sparse model add up. The sparse model cheaper, with the transfer (these variant
rows with s11k10's first-points leave-one-out below and the 15-degree turn): its MLP at 100 epochs
56.0 / 56.0 / 55.9; also without its own LightGBM (kept) 56.0 / 55.9 / 55.7; 50 epochs 54.9 / 54.8 /
55.3; no own MLP (the first model's, with the sparse kNN and LightGBM) 55.3 / 55.5 / 55.4, kNN alone
55.2 / 55.2 / 55.3; its MLP 60 epochs from the first model's weights 56.0 / 55.8 / 55.8. The
transfer's trust (`transfer.leave_one_out`) now samples each reference's points at random: s11k10's
took each reference's first points, which keep the scan's order (a demo chair's 512 first points are
its seat: every other class got trust 0) and cut to LOO_POINTS = 512 of each reference, 8 x 7
alignments cost 0.5 s (1.2 s at 1,024 query points against full references). An alignment that may
also turn by up to 15 degrees (Kabsch inside the ICP) gave 56.1 / 55.9 / 55.8 and left the z-up
kettle at 0.808 (0.811 without; upright 0.818, no transfer 0.805): not kept; the kettle test passes
without the extra cuts. Cost (`partslip bench detect`, 16 StorageFurniture shapes, quiet machine):
see prototype.SPARSE_SHARE.
Scans whose normals were estimated (`superpoints.normals_estimated`) take the same trusted transfer
(it reads no normals): no normals 55.6 (55.7 / 56.1 / 55.1, -2.9) -> 56.4 (56.4 / 56.7 / 56.2,
-2.1), mAP50 51.3 either way; with each alignment fitted on every voting point rather than on at
most 2,048 of them (ensemble.SPARSE_FIT_POINTS, kept) 56.8 (56.9 / 57.0 / 56.5), but the prototype's
labeling of a 50k scan without normals cost 0.68-1.01 s against 0.52-0.58 s with the fitted
subsample and 0.22-0.35 s on main (three StorageFurniture test shapes, warm, votes not cached); 10k
with the subsample 56.2 / 55.9 / 55.5 (mean 55.9, as without it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import ConvexHull, QhullError

from pipeline.scan import Scan
from pipeline.superpoints import Superpoints


@dataclass(frozen=True, eq=False)
class Moments:
    count: np.ndarray  # (S,) points per superpoint
    mean: np.ndarray  # (S, 3) mean xyz
    cov: np.ndarray  # (S, 3, 3) covariance of xyz
    normal: np.ndarray  # (S, 3) mean outward normal
    hull: np.ndarray  # (H, 3) points whose bounding box is the scan's under any rotation
    adjacency: sparse.csr_matrix  # (S, S) neighbour weights (the neighbour's size)
    n: int  # points in the scan


def _hull_points(xyz: np.ndarray) -> np.ndarray:
    try:
        return xyz[ConvexHull(xyz).vertices]
    except (QhullError, ValueError):
        return xyz


def moments(scan: Scan, sp: Superpoints, hull: np.ndarray | None = None) -> Moments:
    """The rotation-free part of the descriptors (one pass over the points). `hull`: the scan's
    hull points when already known (`hull_points` of these same xyz: an input variant that only
    changes the normals), since Qhull is a third of the moments' cost."""
    labels, s = sp.labels, sp.count
    xyz = scan.xyz.astype(np.float64)
    cnt = np.maximum(np.bincount(labels, minlength=s), 1).astype(np.float64)

    def mean(a: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(labels, weights=a[:, i], minlength=s) for i in range(a.shape[1])], axis=1) / cnt[:, None]

    mu = mean(xyz)
    local = xyz - mu[labels]
    # the 6 distinct products of the symmetric covariance (x*y is y*x exactly, so the same values
    # as summing all 9, in 2/3 of the passes)
    upper = [(i, j) for i in range(3) for j in range(i, 3)]
    cov = np.empty((s, 3, 3))
    for i, j in upper:
        cov[:, i, j] = cov[:, j, i] = np.bincount(labels, weights=local[:, i] * local[:, j], minlength=s) / cnt
    normal = scan.normal.astype(np.float64)
    e = sp.edges.astype(np.int64)
    adj = sparse.coo_matrix((np.r_[cnt[e[:, 1]], cnt[e[:, 0]]], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(s, s)).tocsr()
    return Moments(cnt, mu, cov, mean(normal), _hull_points(xyz) if hull is None else hull, adj, scan.n)


def hull_points(scan: Scan) -> np.ndarray:
    """(H, 3) float64 points whose bounding box is the scan's under any rotation (its convex hull's vertices)."""
    return _hull_points(scan.xyz.astype(np.float64))


def features(m: Moments, rot: np.ndarray | None = None, mirror: bool = False) -> np.ndarray:
    """(S, D) float32 descriptors of the scan rotated by `rot` (then mirrored in x when asked),
    in that frame's axes (the detector's frame is y up, as PartNet)."""
    r = np.eye(3) if rot is None else np.asarray(rot, np.float64)
    if mirror:
        r = np.diag([-1.0, 1.0, 1.0]) @ r
    hull = m.hull @ r.T
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    half = np.maximum((hi - lo) / 2, 1e-6)
    pos = (m.mean @ r.T - (lo + hi) / 2) / half  # in [-1, 1] per axis
    scaled = r / half[:, None]
    cov = np.einsum("ij,sjk,lk->sil", scaled, m.cov, scaled)
    val, vec = np.linalg.eigh(cov)  # ascending
    val = np.sqrt(np.clip(val[:, ::-1], 0, None))  # spreads, largest first
    top = np.maximum(val[:, 0], 1e-9)
    shape = np.stack([(val[:, 0] - val[:, 1]) / top, (val[:, 1] - val[:, 2]) / top, val[:, 2] / top], axis=1)
    axis_main, axis_normal = np.abs(vec[:, :, 2]), np.abs(vec[:, :, 0])
    normal = m.normal @ r.T
    flat = np.linalg.norm(normal, axis=1, keepdims=True)
    # context: neighbours' size-weighted mean position and normal; a handle differs from its door
    adj = m.adjacency
    wsum = np.asarray(adj.sum(axis=1)).ravel()
    local = np.hstack([pos, normal])
    around = np.where(wsum[:, None] > 0, adj @ local / np.maximum(wsum, 1e-12)[:, None], local)
    degree = np.diff(adj.indptr).astype(np.float64)
    border = 1.0 - np.abs(pos).max(axis=1, keepdims=True)  # 0 on the object's bounding box
    height = (pos[:, 1:2] + 1) / 2
    size = np.log(m.count / m.n)[:, None]
    return np.hstack(
        [pos, np.abs(pos), height, border, size, val, shape, axis_main, axis_normal, normal, flat, around, np.log1p(degree)[:, None]]
    ).astype(np.float32)
