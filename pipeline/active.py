"""What to label next: rank unlabeled scans by how much labeling them should teach the detector,
per click it should cost.

A scan teaches most when many other unlabeled scans look like it (what the detector learns from
it carries over), when those scans are far, in shape-descriptor space, from everything already
stored, and when the detector is unsure on them (low confidence). `pick_order` scores candidate k
by the uncertainty-weighted coverage it adds, sum_i (1 - confidence_i) * max(0, d_i - |x_i - x_k|)
with d_i scan i's distance to the nearest stored (or already picked) shape (facility location,
as in core-set active learning), divided by what labeling k should cost in clicks (cost-sensitive
active learning): its superpoints weighted by the proposal's doubt (`expected_clicks`), or all
its superpoints before any prompt exists. Without the cost term the first pick was the most
central shape, and on Refrigerator and Oven that was the one costing the most clicks from
nothing (90 and 118), paid in full because nothing proposes the first shape.

Measured (`partslip simulate --pick active --orders 3`, prototype detector, total clicks to label
the whole category; random orders are simulate's seeded shuffles, seed 0, and for Table's
second one `--pick random --seed 1`): Refrigerator 377 vs
file order 352 and random 326/354; Oven 402 vs 375 and 454/425; Table 1144 vs 1082 and 1334/1240;
Bottle 501 vs 409 and 516/467/444. Against the random orders' mean that is +11%, -9%, -11%, +5%:
it does not reach the 15% target, and the file order beat it everywhere. What a shape costs
from nothing (19 to 200 clicks in one category) decides a total more than what it teaches, and
nothing known before labeling predicts that cost well (superpoint counts do not).

The descriptor is a small global one (extents, pairwise-distance, height and radial histograms,
normal directions, superpoint statistics) computed from the scan and its superpoints and
standardized over the pool; it is independent of the detector, so it ranks scans for any backend.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import numpy as np

if TYPE_CHECKING:
    from pipeline.scan import Scan
    from pipeline.segmentation import Segmentation
    from pipeline.superpoints import Superpoints

DESCRIPTOR_PAIRS = 20_000  # random point pairs of the distance histogram (seeded)
UNKNOWN_CONFIDENCE = 0.5  # a scan nobody proposed yet is treated as half-known


def shape_descriptor(scan: Scan, superpoints: Superpoints | None = None, seed: int = 0) -> np.ndarray:
    """(D,) float32 global descriptor of a scan in its unit sphere (y up)."""
    xyz = np.asarray(scan.xyz, np.float64)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    extent = (hi - lo) / max(float((hi - lo).max()), 1e-9)
    rng = np.random.default_rng(seed)
    n = len(xyz)
    i, j = rng.integers(0, n, DESCRIPTOR_PAIRS), rng.integers(0, n, DESCRIPTOR_PAIRS)
    d2 = np.histogram(np.linalg.norm(xyz[i] - xyz[j], axis=1), bins=16, range=(0.0, 2.0))[0] / DESCRIPTOR_PAIRS
    height = (xyz[:, 1] - lo[1]) / max(float(hi[1] - lo[1]), 1e-9)
    heights = np.histogram(height, bins=8, range=(0.0, 1.0))[0] / n
    radial = np.linalg.norm(xyz[:, [0, 2]] - (lo + hi)[[0, 2]] / 2, axis=1)
    radials = np.histogram(radial / max(float(radial.max()), 1e-9), bins=8, range=(0.0, 1.0))[0] / n
    normal_y = np.histogram(np.abs(np.asarray(scan.normal, np.float64)[:, 1]), bins=6, range=(0.0, 1.0))[0] / n
    parts = [extent, d2, heights, radials, normal_y]
    if superpoints is not None and superpoints.count:
        size = np.sort(np.bincount(superpoints.labels)).astype(np.float64)[::-1] / n
        share = np.cumsum(size)
        parts.append(np.array([
            np.log(superpoints.count),
            float(np.searchsorted(share, 0.5)) / superpoints.count,
            float(np.searchsorted(share, 0.9)) / superpoints.count,
            np.log(max(len(superpoints.edges), 1) / superpoints.count),
        ]))
    return np.concatenate(parts).astype(np.float32)


def confidence(seg: Segmentation) -> float:
    """A proposal's confidence in [0, 1]: its instances' scores weighted by their points.

    0 when it proposes nothing (nothing the detector is sure of)."""
    ins = np.asarray(seg.ins)
    scores = np.asarray(seg.instance_score, np.float64)
    labeled = ins >= 0
    if not labeled.any() or scores.size == 0:
        return 0.0
    size = np.bincount(ins[labeled], minlength=scores.size)[: scores.size].astype(np.float64)
    return float(np.clip((size * scores).sum() / max(size.sum(), 1.0), 0.0, 1.0))


def expected_clicks(seg: Segmentation, superpoints: Superpoints) -> float:
    """What fixing a proposal should cost, without ground truth: its superpoints weighted by how
    unsure the proposal is where they lie (an instance's score; 'other' counts as half sure)."""
    score = np.asarray(seg.instance_score, np.float64)
    ins = np.asarray(seg.ins)
    point_doubt = np.where(ins >= 0, 1.0 - score[np.maximum(ins, 0)] if score.size else 0.5, 0.5)
    doubt = np.bincount(superpoints.labels, weights=point_doubt, minlength=superpoints.count)
    size = np.maximum(np.bincount(superpoints.labels, minlength=superpoints.count), 1)
    return float((doubt / size).sum()) + 1.0


def _standardize(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return (x - x.mean(axis=0)) / np.maximum(x.std(axis=0), 1e-6)


def pick_order(
    candidates: np.ndarray,
    stored: np.ndarray | None = None,
    confidences: Sequence[float | None] | None = None,
    count: int | None = None,
    costs: Sequence[float] | None = None,
) -> list[int]:
    """Indices of `candidates` (C, D) in the order to label them (the first `count`, default all).

    `stored` (S, D) are descriptors of shapes already in the store; `confidences` (C,) the
    detector's confidence on each candidate (None: not proposed yet). Greedy: each pick is
    treated as stored for the next, so a batch is spread over the pool, not C copies of one scan.
    """
    c = len(candidates)
    if c == 0:
        return []
    stored = np.zeros((0, candidates.shape[1]), np.float64) if stored is None else np.asarray(stored, np.float64)
    z = _standardize(np.vstack([candidates, stored]))
    x, y = z[:c], z[c:]
    pair = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)  # (C, C)
    if len(y):
        nearest = np.linalg.norm(x[:, None, :] - y[None, :, :], axis=2).min(axis=1)
    else:
        nearest = np.full(c, float(pair.max()) + 1e-6)
    conf = np.array([UNKNOWN_CONFIDENCE if v is None else float(v) for v in confidences] if confidences is not None
                    else [UNKNOWN_CONFIDENCE] * c, np.float64)
    weight = np.clip(1.0 - conf, 0.05, 1.0)  # a sure scan still counts a little
    order: list[int] = []
    left = np.ones(c, bool)
    for _ in range(c if count is None else min(count, c)):
        gain = (weight[:, None] * np.maximum(0.0, nearest[:, None] - pair)).sum(axis=0)  # (C,) per candidate k
        if costs is not None:
            gain = gain / np.maximum(np.asarray(costs, np.float64), 1e-6)
        gain[~left] = -np.inf
        k = int(np.argmax(gain))
        order.append(k)
        left[k] = False
        nearest = np.minimum(nearest, pair[:, k])
    return order


def active_sequence(
    scans: Sequence[Scan],
    ids: Sequence[str],
    store,
    category: str,
    spec: str,
    detector,
    scenes: dict,
    prepare: Callable,
    propose: Callable,
) -> Iterator[int]:
    """For `partslip simulate --pick active`: yield the index of the next shape to label, one at a
    time, each chosen with the store as it is after the previous shape was pushed and tuned.

    `scenes` (by id) is filled with each shape's prepared scene; `prepare(scan)` and
    `propose(scene, parts, detector, prompt)` are pipeline.scene's (passed in so the caller's
    cache and options are the ones used)."""
    from pipeline.errors import DetectorError

    for scan, shape_id in zip(scans, ids):
        if shape_id not in scenes:
            scenes[shape_id] = prepare(scan)
    desc = np.stack([shape_descriptor(scenes[i].scan, scenes[i].superpoints) for i in ids])
    left = list(range(len(scans)))
    done: list[int] = []
    while left:
        newest = store.newest_prompt(category, spec)
        confs: list[float | None] = [None] * len(left)
        costs = [float(scenes[ids[i]].superpoints.count) for i in left]
        if newest is not None:
            for k, i in enumerate(left):
                try:
                    seg = propose(scenes[ids[i]], scans[i].parts, detector, newest[1])[1]
                except DetectorError:
                    continue
                confs[k] = confidence(seg)
                costs[k] = expected_clicks(seg, scenes[ids[i]].superpoints)
        k = pick_order(desc[left], desc[done] if done else None, confs, count=1, costs=costs)[0]
        i = left.pop(k)
        done.append(i)
        yield i
