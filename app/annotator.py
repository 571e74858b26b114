"""A simulated annotator that clicks as AGILE3D's evaluation does, through region clicks.

For each ground-truth part instance (largest first): while its IoU is under the target and it has
had fewer than MAX_CLICKS clicks, click the point of the largest error region (missed or wrongly
included points, connected over the kNN graph) that lies farthest from that region's border;
positive when the point belongs to the instance, negative (a Ctrl-click) otherwise. Only where to
click reads the ground truth; what a click does is `EditSession.region_click`, the code the UI
runs. A proposed instance is continued when it matches the ground-truth instance with IoU >=
FRESH_BELOW; a worse one is left beside it ("New instance", then the click starts one even over
it: the UI's ClientView.fresh). Proposed instances that match no ground-truth instance are then
unlabeled with the Remove tool, one click each (they would teach the store a wrong part). As in
AGILE3D, clicks on the scene count; panel presses (a part, New instance, a tool) do not.

One panel press does count: "Label copies" (`EditSession.repeat`, pipeline.repeats). With COPIES
on (off by default: it costs clicks in the store replays, see pipeline.repeats), when the first
ground-truth instance of a part is done (it reached the target in COPIES_MIN_CLICKS or more
clicks; COPIES_DONE False: or spent MAX_CLICKS) and the ground truth holds an instance of that
part not yet labeled at the target, the annotator presses it once, and that press is counted
as one click (conservative: it is one more action than a part choice). The copies it makes are
then continued like proposals by the part's later instances; a copy that matches nothing is
removed as junk (one click each), and one that took another part's points costs clicks there.
Only the choice to press reads the ground truth; what the press does does not. It presses only
where a user would see a copy to gain (measured, s8h12c): the labeled instance is a small part
(COPIES_POINTS: 200 points to 5% of the scan; no tabletops, doors or drawers, whose copies at IoU
0.84-0.87 cost more to finish than a fresh one, nor handles too small to match), and a remaining
instance of the part looks alike (COPIES_LIKE: its size 0.7-1.4 times), is free for a copy
(COPIES_FREE) and has no proposal the annotator would continue (COPIES_COVERED = FRESH_BELOW).
From nothing (`traj.py`, clicks with presses and junk removals): tuning set off 715
-> on 714 (10 presses), held-out 1110 -> 1083 (6.81 -> 6.64 a instance; 5 presses, the legs of
Table_28164 / _32932 / _33457); with a store (4+ stored replays) 1075 -> 1081, every loss a
press that found nothing. So COPIES stays off (an Undo press after a junk-heavy one lost the real copies
with the junk: tuning 731 vs 734 pressing alone, not kept).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

TARGET_IOU = 0.9
MAX_CLICKS = 20  # per instance, as AGILE3D's evaluation
THRESHOLDS = (0.8, 0.85, 0.9)
JUNK_CLICKS = 3  # negative clicks spent at most on a proposed instance that matches nothing
JUNK_MIN = 0.002  # a proposed instance under this share of the points is not worth a click
FRESH_BELOW = 0.5  # a proposed instance this far off (IoU) is not continued: the instance starts fresh
COPIES = False  # press "Label copies" after the first instance of a part that has more (off: see pipeline.repeats)
COPIES_DONE = True  # press only when that first instance reached the target IoU (not when capped)
COPIES_MIN_CLICKS = 3  # press only when that first instance took at least this many clicks (an expensive part)
COPIES_COVERED = 0.5  # press only for a remaining instance no unclaimed instance covers at this IoU (FRESH_BELOW: a proposal it would continue)
COPIES_LIKE = (0.7, 1.4)  # ... whose size over the labeled instance's lies in this range (a user sees it looks alike)
COPIES_FREE = 0.5  # ... and of which at least this share is free for a copy (unlabeled or only proposed)
COPIES_POINTS = (200, 0.05)  # press only for a labeled instance of at least this many points and at most this share of the scan
JUNK_MODE = "remove"  # "negative": Ctrl-clicks on a junk instance; "remove": the Remove tool (one click)


@dataclass
class Outcome:
    """Clicks of one labeling: per ground-truth instance and in all."""

    clicks: int = 0
    instance_clicks: list[int] = field(default_factory=list)
    noc: dict[float, list[int]] = field(default_factory=lambda: {t: [] for t in THRESHOLDS})
    iou1: list[float] = field(default_factory=list)  # IoU after the instance's first click (or none needed)
    final_iou: list[float] = field(default_factory=list)
    presses: int = 0  # "Label copies" presses (each counted in clicks and in its instance's clicks)


def annotate_regions(session, gt_sem: np.ndarray, gt_ins: np.ndarray, edges: np.ndarray, target: float = TARGET_IOU) -> Outcome:
    """Label `session` towards the ground truth with region clicks; `edges` (E, 2) the scan's kNN graph."""
    out = Outcome()
    xyz = session.scan.xyz
    count = int(gt_ins.max()) + 1 if gt_ins.size else 0
    sizes = np.bincount(gt_ins[gt_ins >= 0], minlength=count)
    claimed: set[int] = set()
    pressed: set[int] = set()
    done: set[int] = set()  # ground-truth instances already labeled
    for g in np.argsort(-sizes, kind="stable"):
        truth = gt_ins == g
        part = int(gt_sem[truth][0])
        done.add(int(g))
        instance = _best_instance(session, truth, part, claimed)
        ious = [_iou(session.ins == instance, truth) if instance is not None else 0.0]
        if instance is not None and ious[0] < FRESH_BELOW:
            instance = None  # "New instance": the click starts one beside it (what it keeps is junk below)
        while ious[-1] < target and len(ious) <= MAX_CLICKS:
            held = session.ins == instance if instance is not None else np.zeros(len(truth), bool)
            point = click_point(xyz, edges, truth ^ held)
            got = session.region_click(point, part, instance, negative=not truth[point])
            instance = got if got >= 0 else instance
            ious.append(_iou(session.ins == instance, truth) if instance is not None else 0.0)
        if instance is not None:
            claimed.add(int(instance))
        clicks = len(ious) - 1
        if instance is not None and part not in pressed and _wants_copies(
            session, gt_sem, gt_ins, part, done, claimed, ious, target, int((session.ins == instance).sum()),
        ):
            pressed.add(part)
            session.repeat(int(instance))  # "Label copies": one press, counted as one click
            clicks += 1
            out.presses += 1
        out.clicks += clicks
        out.instance_clicks.append(clicks)
        for t in THRESHOLDS:
            reached = [k for k, v in enumerate(ious) if v >= t]
            out.noc[t].append(reached[0] if reached else MAX_CLICKS)
        out.iou1.append(round(float(ious[min(1, len(ious) - 1)]), 4))
        out.final_iou.append(round(float(ious[-1]), 4))
    # the instances no ground truth claimed: remove them (negative clicks on each)
    for junk in sorted(set(np.unique(session.ins[session.ins >= 0]).tolist()) - claimed):
        if JUNK_MODE == "remove":
            if (session.ins == junk).mean() >= JUNK_MIN:
                session.remove(junk)
                out.clicks += 1
            continue
        for _ in range(JUNK_CLICKS):
            held = session.ins == junk
            if held.mean() < JUNK_MIN:
                break
            session.region_click(click_point(xyz, edges, held), int(session.sem[held][0]), junk, negative=True)
            out.clicks += 1
    # re-solving one instance may have taken points of a finished one: final IoUs as pushed
    return out


def click_point(xyz: np.ndarray, edges: np.ndarray, error: np.ndarray) -> int:
    """The point of the largest connected error region farthest from the region's border."""
    idx = np.flatnonzero(error)
    if not len(idx):
        return 0
    keep = error[edges[:, 0]] & error[edges[:, 1]]
    n = len(error)
    graph = sparse.coo_matrix((np.ones(int(keep.sum())), (edges[keep, 0], edges[keep, 1])), shape=(n, n))
    comp = connected_components(graph, directed=False)[1][idx]
    biggest = np.bincount(comp).argmax()
    inside = idx[comp == biggest]
    outside = np.ones(n, bool)
    outside[inside] = False
    if not outside.any():
        return int(inside[0])
    return int(inside[_farthest(xyz, edges, inside, outside)])


def _farthest(xyz: np.ndarray, edges: np.ndarray, inside: np.ndarray, outside: np.ndarray, batch: int = 512) -> int:
    """argmax over `inside` of the distance to the nearest `outside` point (the first on ties),
    exactly, without querying every inside point against every outside one (a region of 40k
    points took 50 ms a click): the distance to the region's border (outside points joined to it
    by a kNN edge) bounds it from above, so only points whose bound still beats the best are asked."""
    cross = outside[edges[:, 0]] != outside[edges[:, 1]]
    border = np.unique(edges[cross][outside[edges[cross]]])
    tree = cKDTree(xyz[outside])
    if not len(border):
        return int(np.argmax(tree.query(xyz[inside])[0]))
    bound = cKDTree(xyz[border]).query(xyz[inside])[0]
    order = np.argsort(-bound, kind="stable")
    best, best_k = -1.0, -1
    for start in range(0, len(order), batch):
        ks = order[start:start + batch]
        if bound[ks[0]] < best:
            break
        dist = tree.query(xyz[inside[ks]])[0]
        top = float(dist.max())
        if top >= best:
            first = int(ks[dist == top].min())
            best_k = first if top > best else min(best_k, first)
            best = top
    return best_k


def _wants_copies(
    session, gt_sem, gt_ins, part: int, done: set[int], claimed: set[int], ious: list[float], target: float, size: int = 0,
) -> bool:
    """Whether the annotator presses "Label copies" after the first instance of `part` (COPIES and
    its conditions; a choice, so it may read the ground truth); `size`: the labeled instance's points."""
    if not COPIES or (COPIES_DONE and ious[-1] < target) or len(ious) - 1 < COPIES_MIN_CLICKS:
        return False
    if size and not COPIES_POINTS[0] <= size <= COPIES_POINTS[1] * len(gt_ins):
        return False
    return _unfinished(session, gt_sem, gt_ins, part, done, claimed, COPIES_COVERED, size)


def _unfinished(session, gt_sem, gt_ins, part: int, done: set[int], claimed: set[int], target: float, size: int = 0) -> bool:
    """Whether a ground-truth instance of `part` not yet labeled is under `target` IoU with every
    unclaimed instance (the annotator's choice to press "Label copies": it may read the truth),
    its size over `size` lies in COPIES_LIKE and COPIES_FREE of it is free for a copy."""
    free = (session.ins < 0) | ~getattr(session, "confirmed", np.zeros(len(session.ins), bool))  # a test's plain session has none
    for g in set(np.unique(gt_ins[(gt_sem == part) & (gt_ins >= 0)]).tolist()) - done:
        truth = gt_ins == g
        if size and not COPIES_LIKE[0] <= truth.sum() / size <= COPIES_LIKE[1]:
            continue
        if free[truth].mean() < COPIES_FREE:
            continue
        best = _best_instance(session, truth, part, claimed)
        if best is None or _iou(session.ins == best, truth) < target:
            return True
    return False


def _best_instance(session, truth: np.ndarray, part: int, claimed: set[int]) -> int | None:
    """The unclaimed instance of `part` overlapping the ground-truth instance most (None: none)."""
    ins = session.ins[truth & (session.sem == part)]
    ins = ins[ins >= 0]
    if not len(ins):
        return None
    ids, counts = np.unique(ins, return_counts=True)
    for k in np.argsort(-counts, kind="stable"):
        if int(ids[k]) not in claimed:
            return int(ids[k])
    return None


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int((a | b).sum())
    return float((a & b).sum() / union) if union else 1.0


def summary(outcomes: list[Outcome]) -> dict:
    """Clicks per part instance, NoC@80/85/90 per instance and IoU after one click, over labelings."""
    inst = sum(len(o.instance_clicks) for o in outcomes)
    if not inst:
        return {}
    row = {"clicks_per_instance": round(sum(o.clicks for o in outcomes) / inst, 3)}
    for t in THRESHOLDS:
        row[f"noc{round(t * 100)}"] = round(float(np.mean([v for o in outcomes for v in o.noc[t]])), 3)
    row["iou1"] = round(float(np.mean([v for o in outcomes for v in o.iou1])), 4)
    return row
