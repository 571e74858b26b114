"""2D boxes to 3D parts: superpoint voting (PartSLIP eq. 1), instance grouping (eq. 2-3), naive baseline.

The published code loops over views x superpoints x boxes in Python; here every stage is a few
array operations over all views at once (one loop over the K views builds the sparse point-in-box
incidence, everything after works on superpoint x box matrices).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.detections import Detections
from pipeline.segmentation import Segmentation

if TYPE_CHECKING:
    from pipeline.scene import Scene
    from pipeline.superpoints import Superpoints

# Parts that win over large ones when both pass the vote threshold (official PartSLIP release).
SMALL_PARTS: tuple[str, ...] = ("handle", "button", "wheel", "knob", "switch", "bulb", "shaft", "touchpad", "camera", "screw")


@dataclass(frozen=True)
class LiftOptions:
    """Lifting settings: the official release's rules, two thresholds tuned on ../shared/data/fused.

    method: "voting" (superpoints, eq. 1) or "naive" (every visible point inside a box of part j
    gets j, the paper's ablation baseline). grouping: "boxes" (eq. 2-3 + the box-IoU check) or
    "components" (one instance per connected component of a part's label). The naive method
    always groups by components (it has no superpoints to compare).

    vote_threshold 0.4 (official 0.5) and tau 0.3 (the paper's; official code 0.2): measured over
    the 139 fused shapes with the simulated detector (final superpoints: position term, one
    cut-pursuit thread), the official pair leaves superpoints of parts that a weak detector boxes
    in fewer than half of the views unlabeled (harsh: 31.6 mIoU / 30.2 mAP50, naive 29.8 / 9.9),
    while 0.4/0.3 gives 38.9 / 40.8 harsh; mild it trades 1.2 mIoU for 5 mAP50 points (71.0 / 82.5,
    official 72.2 / 77.5). Components grouping: mild 65.4 / 69.4, harsh 36.1 / 36.7.

    `LiftOptions.official()` sets every rule the way the official src/bbox2seg.py has it, so the
    semantic labels and instances equal its output (100% of points on 13 of 13 fused shapes with
    simulated boxes; the defaults' rules with vote 0.5 / tau 0.2 / "drop" agree on 96.1%, median).
    """

    method: str = "voting"
    grouping: str = "boxes"
    vote_threshold: float = 0.4  # label a superpoint with its best part when s reaches this
    whole_object_filter: float = 0.98  # drop boxes holding this share of the view's points (see whole_object_points)
    small_part_priority: bool = True
    small_parts: tuple[str, ...] = SMALL_PARTS
    tau: float = 0.3  # coverage distance below which adjacent superpoints merge
    size_ratio: float = 100.0  # superpoints whose sizes differ more than this never merge
    box_iou_check: float = 0.5  # an instance is kept if some view's 2D box has IoU > this with a detection
    unverified: str = "absorb"  # failing the check: "absorb" into a verified neighbour, "drop", or "keep_label" (official)
    naive_neighbors: int = 8  # kNN graph of points for the naive baseline's components
    # Rules where the official src/bbox2seg.py differs; the defaults keep this module's own.
    vote_eps: float = 0.0  # eq. 1 divides by visible + this (official 1e-6: exactly half never passes)
    small_part_rule: str = "best"  # among passing small parts: "best" s, or "last" listed (official)
    strict_edges: bool = False  # a point on a box edge is outside (official)
    whole_object_points: str = "visible"  # the filter's share of the view's "visible" or "all" projected points
    overlap_gate: float = 0.0  # a box counts for a superpoint in a view only when its IoU with the
    # 2D box of the superpoint's visible points there is >= this (official 1e-6; 0 = always)
    adjacency: str = "edges"  # merge candidates: superpoint graph "edges", or 3D "bbox" gap < adjacency_gap
    adjacency_gap: float = 0.02
    evidence_floor: float = 1e-12  # max(|I_u|_1, |I_v|_1) below this = no evidence (official 1e-3)
    merge_without_evidence: bool = True  # official: such pairs never merge
    check_box: str = "pixels"  # instance 2D box: index-map "pixels" extent, or min/max of point "centres"
    check_against: str = "kept"  # the box check uses "kept" boxes or "all" (official: whole-object ones too)

    def __post_init__(self) -> None:
        if self.method not in ("voting", "naive"):
            raise ValueError(f"lifting method {self.method!r}: use 'voting' or 'naive'")
        if self.grouping not in ("boxes", "components"):
            raise ValueError(f"grouping {self.grouping!r}: use 'boxes' or 'components'")
        if self.unverified not in ("absorb", "drop", "keep_label"):
            raise ValueError(f"unverified {self.unverified!r}: use 'absorb', 'drop' or 'keep_label'")
        choices = {
            "small_part_rule": ("best", "last"),
            "whole_object_points": ("visible", "all"),
            "adjacency": ("edges", "bbox"),
            "check_box": ("pixels", "centres"),
            "check_against": ("kept", "all"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} {getattr(self, name)!r}: use one of {', '.join(allowed)}")

    @classmethod
    def official(cls) -> LiftOptions:
        """The official release's rules (src/bbox2seg.py), so the semantic output equals its output.

        Vote 0.5 with s = in-box / (visible + 1e-6); the last-listed passing small part wins; strict
        box edges; the whole-object filter over all projected points; a box counts for a superpoint
        only where it overlaps the superpoint's 2D box (IoU >= 1e-6); merge candidates are 3D
        bounding boxes closer than 0.02, tau 0.2, no merge without evidence; the instance check box is
        the min/max of the visible point centres, checked against every box of the part; an instance
        failing it keeps its semantic label and loses only its instance id.
        """
        return cls(
            vote_threshold=0.5,
            tau=0.2,
            size_ratio=100.0,
            whole_object_filter=0.98,
            box_iou_check=0.5,
            unverified="keep_label",
            vote_eps=1e-6,
            small_part_rule="last",
            strict_edges=True,
            whole_object_points="all",
            overlap_gate=1e-6,
            adjacency="bbox",
            adjacency_gap=0.02,
            evidence_floor=1e-3,
            merge_without_evidence=False,
            check_box="centres",
            check_against="all",
        )


@dataclass(frozen=True, eq=False)
class Incidence:
    """Which visible points fall in which kept box, and the per-view visibility counts behind eq. 1-3."""

    kept: np.ndarray  # (M,) bool, box survived the whole-object filter
    sp_box: sparse.csr_matrix  # (S, M) visible points of superpoint s inside box m (in m's view)
    sp_part: np.ndarray  # (S, J) sum over views of visible points of s inside any kept box of part j
    sp_visible: np.ndarray  # (S, K) visible points of s per view
    point_best: np.ndarray  # (N,) int32 best-scoring kept box holding the point in a view where it is seen, -1 none


def lift(scene: Scene, detections: Detections, options: LiftOptions = LiftOptions()) -> Segmentation:
    """Per-point parts and instances from boxes on the scene's views."""
    parts = tuple(detections.parts)
    inc = incidence(scene, detections, options)
    if options.method == "naive":
        return _naive(scene, detections, inc, parts, options)
    sp_labels = scene.superpoints.labels
    sp_sem, sp_s = vote(inc, parts, options)
    if options.grouping == "boxes":
        sp_group = group_boxes(scene, detections, inc, sp_sem, options)
    else:
        sp_group = _components(scene.superpoints.edges, sp_sem)
    sem = np.where(sp_group[sp_labels] >= 0, sp_sem[sp_labels], -1).astype(np.int32)
    ins = sp_group[sp_labels].astype(np.int32)
    ins, inst_part = _compact(ins, sem)
    best_iou, score = match_instances(scene, detections, inc, ins, inst_part, sp_s[sp_labels], options)
    if options.grouping == "boxes" and inst_part.size:
        verified = best_iou > options.box_iou_check
        if options.unverified == "absorb":
            target = absorb(scene.superpoints, ins, inst_part, verified)
        else:
            target = np.where(verified, np.arange(inst_part.size), -1)
        ins = np.where(ins >= 0, target[np.maximum(ins, 0)], -1)
        if options.unverified != "keep_label":  # official: a failed check costs the instance id only
            sem = np.where(ins >= 0, sem, -1).astype(np.int32)
        ins, inst_part = _compact(ins, sem)
        score = score[np.unique(target[target >= 0])]
    return Segmentation(sem=sem, ins=ins, instance_part=inst_part, instance_score=score.astype(np.float32), parts=parts)


def absorb(superpoints: Superpoints, ins: np.ndarray, inst_part: np.ndarray, verified: np.ndarray) -> np.ndarray:
    """Where each instance goes: itself if verified, else the verified same-part instance it touches most.

    An unverified instance is usually a fragment of a part whose coverage differs from the rest
    (occlusion, a jittered box edge); its points keep their voted part. Unverified instances with
    no verified neighbour are dropped (-1).
    """
    count = inst_part.size
    target = np.where(verified, np.arange(count), -1)
    sp_ins = np.full(superpoints.count, -1, np.int64)
    sp_ins[superpoints.labels[ins >= 0]] = ins[ins >= 0]
    if superpoints.edges.size:
        a, b = sp_ins[superpoints.edges[:, 0]], sp_ins[superpoints.edges[:, 1]]
        ok = (a >= 0) & (b >= 0) & (a != b)
        a, b = np.r_[a[ok], b[ok]], np.r_[b[ok], a[ok]]
        ok = ~verified[a] & verified[b] & (inst_part[a] == inst_part[b])
        pairs, touches = np.unique(np.stack([a[ok], b[ok]], axis=1), axis=0, return_counts=True)
        if pairs.size:
            order = np.lexsort((-touches, pairs[:, 0]))  # per unverified instance, most touching first
            first = np.unique(pairs[order, 0], return_index=True)[1]
            target[pairs[order[first], 0]] = pairs[order[first], 1]
    return target


def _in_boxes(uv: np.ndarray, b: np.ndarray, strict: bool) -> np.ndarray:
    """(n, m) point-in-box test of uv (n, 2) against xyxy boxes b (m, 4); strict: edges are outside."""
    x, y = uv[:, :1], uv[:, 1:]
    if strict:
        return (x > b[None, :, 0]) & (x < b[None, :, 2]) & (y > b[None, :, 1]) & (y < b[None, :, 3])
    return (x >= b[None, :, 0]) & (x <= b[None, :, 2]) & (y >= b[None, :, 1]) & (y <= b[None, :, 3])


def group_bounds(keys: np.ndarray, values: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(count, 2D) xyxy-style [min..., max...] of `values` rows per key 0..count-1, and which keys occur."""
    d = values.shape[1]
    bounds = np.zeros((count, 2 * d))
    present = np.zeros(count, bool)
    if keys.size:
        order = np.argsort(keys, kind="stable")
        k, vals = keys[order], values[order].astype(np.float64)
        starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        bounds[k[starts], :d] = np.minimum.reduceat(vals, starts, axis=0)
        bounds[k[starts], d:] = np.maximum.reduceat(vals, starts, axis=0)
        present[k[starts]] = True
    return bounds, present


def incidence(scene: Scene, detections: Detections, options: LiftOptions) -> Incidence:
    """One pass over the views: point-in-box tests for visible points only, aggregated per superpoint.

    With `overlap_gate` > 0 a box counts for a superpoint in a view only when it overlaps the 2D
    box of the superpoint's visible points there (official: IoU >= 1e-6, so a superpoint seen as
    one point or a line, or a tiny box inside a huge superpoint, never counts)."""
    views, labels = scene.views, scene.superpoints.labels
    n, s_count, k, m = scene.scan.n, scene.superpoints.count, views.k, detections.m
    j_count = len(detections.parts)
    kept = np.zeros(m, bool)
    sp_part = np.zeros((s_count, j_count), np.float64)
    sp_visible = np.zeros((s_count, k), np.float64)
    best_score = np.full(n, -np.inf)
    point_best = np.full(n, -1, np.int32)
    rows, cols = [], []
    for v in range(k):
        vis = np.flatnonzero(views.visible[v])
        sp_visible[:, v] = np.bincount(labels[vis], minlength=s_count)
        box_idx = np.flatnonzero(detections.view == v)
        if vis.size == 0 or box_idx.size == 0:
            continue
        box_idx = box_idx[np.argsort(-detections.score[box_idx], kind="stable")]  # best score first
        uv = views.uv[v, vis]
        b = detections.boxes[box_idx].astype(np.float64)
        inside = _in_boxes(uv, b, options.strict_edges)  # (n_v, m_v)
        if options.whole_object_points == "all":  # official: share of every projected point
            share = np.count_nonzero(_in_boxes(views.uv[v], b, options.strict_edges), axis=0) / n
        else:
            share = np.count_nonzero(inside, axis=0) / vis.size
        ok = share < options.whole_object_filter
        kept[box_idx[ok]] = True
        inside, box_idx, b = inside[:, ok], box_idx[ok], b[ok]
        if box_idx.size == 0:
            continue
        if options.overlap_gate > 0:
            sp_2d, _ = group_bounds(labels[vis], uv, s_count)
            inside &= (_box_iou(sp_2d[:, None, :], b[None, :, :]) >= options.overlap_gate)[labels[vis]]
        box_part = detections.part[box_idx]
        for j in np.unique(box_part):  # eq. 1 counts a point once per view, however many boxes of j hold it
            sp_part[:, j] += np.bincount(labels[vis[inside[:, box_part == j].any(axis=1)]], minlength=s_count)
        pt, bx = np.nonzero(inside)
        rows.append(labels[vis[pt]])
        cols.append(box_idx[bx])
        top = inside.argmax(axis=1)  # the first box holding the point is its best-scoring one
        top_score = np.where(inside[np.arange(vis.size), top], detections.score[box_idx[top]], -np.inf)
        better = top_score > best_score[vis]
        best_score[vis[better]] = top_score[better]
        point_best[vis[better]] = box_idx[top[better]]
    if rows:
        r, c = np.concatenate(rows), np.concatenate(cols)
    else:
        r, c = np.zeros(0, np.int64), np.zeros(0, np.int64)
    sp_box = sparse.csr_matrix((np.ones(r.size), (r, c)), shape=(s_count, m))
    return Incidence(kept=kept, sp_box=sp_box, sp_part=sp_part, sp_visible=sp_visible, point_best=point_best)


def vote(inc: Incidence, parts: tuple[str, ...], options: LiftOptions) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1: s[i, j] = visible points of superpoint i inside boxes of j / visible points of i (all views).

    Returns each superpoint's part (-1 when no part reaches the threshold) and its s for that part.
    """
    seen = inc.sp_visible.sum(axis=1)[:, None]
    s = np.where(seen > 0, inc.sp_part / np.where(seen > 0, seen + options.vote_eps, 1), 0.0)
    if s.shape[1] == 0:
        return np.full(s.shape[0], -1, np.int32), np.zeros(s.shape[0])
    passing = s >= options.vote_threshold
    ranked = np.where(passing, s, -1.0)
    small = np.array([p in options.small_parts for p in parts]) & options.small_part_priority
    if options.small_part_rule == "best":
        ranked = ranked + np.where(passing & small[None, :], 2.0, 0.0)
    best = ranked.argmax(axis=1)
    if options.small_part_rule == "last":  # official: the last-listed passing small part, whatever its s
        small_pass = (passing & small[None, :])[:, ::-1]
        best = np.where(small_pass.any(axis=1), s.shape[1] - 1 - small_pass.argmax(axis=1), best)
    label = np.where(passing.any(axis=1), best, -1).astype(np.int32)
    return label, np.where(label >= 0, s[np.arange(s.shape[0]), best], 0.0)


def group_boxes(scene: Scene, detections: Detections, inc: Incidence, sp_sem: np.ndarray, options: LiftOptions) -> np.ndarray:
    """Eq. 2-3: merge adjacent same-part superpoints whose box-coverage vectors agree; -1 for unlabeled.

    I_u[m] = share of u's visible points in view(m) inside box m, over the boxes of their part in the
    views where both are seen; merge when |I_u - I_v|_1 / max(|I_u|_1, |I_v|_1) < tau and the sizes
    differ less than `size_ratio`. Pairs without evidence (that max below `evidence_floor`) merge
    unless `merge_without_evidence` is off (official). Adjacent: an edge of the superpoint graph,
    or (`adjacency="bbox"`, official) 3D bounding boxes less than `adjacency_gap` apart.
    """
    pairs = _adjacent_pairs(scene, sp_sem, options)
    if pairs.size == 0:
        return _components(pairs, sp_sem)
    u, v = pairs[:, 0], pairs[:, 1]
    same = (sp_sem[u] >= 0) & (sp_sem[u] == sp_sem[v])
    sizes = np.bincount(scene.superpoints.labels, minlength=scene.superpoints.count).astype(np.float64)
    ratio = np.maximum(sizes[u], sizes[v]) / np.maximum(np.minimum(sizes[u], sizes[v]), 1)
    cand = np.flatnonzero(same & (ratio < options.size_ratio))
    u, v = u[cand], v[cand]
    merge = np.full(cand.size, options.merge_without_evidence)
    boxes = np.flatnonzero(inc.kept)
    if cand.size and boxes.size:
        vis = inc.sp_visible
        cover = inc.sp_box[:, boxes].toarray() / np.maximum(vis[:, detections.view[boxes]], 1)  # (S, B)
        for lo in range(0, cand.size, 20000):  # chunks keep the (pairs, boxes) arrays small
            cu, cv = u[lo : lo + 20000], v[lo : lo + 20000]
            both = (vis[cu] > 0) & (vis[cv] > 0)  # (E, K)
            mask = both[:, detections.view[boxes]] & (detections.part[boxes][None, :] == sp_sem[cu][:, None])
            iu, iv = np.where(mask, cover[cu], 0.0), np.where(mask, cover[cv], 0.0)
            norm = np.maximum(iu.sum(axis=1), iv.sum(axis=1))
            dist = np.abs(iu - iv).sum(axis=1) / np.maximum(norm, 1e-12)
            merge[lo : lo + 20000] = np.where(norm < options.evidence_floor, options.merge_without_evidence, dist < options.tau)
    s = scene.superpoints.count
    graph = sparse.coo_matrix((np.ones(int(merge.sum())), (u[merge], v[merge])), shape=(s, s))
    _, comp = connected_components(graph, directed=False)
    return np.where(sp_sem >= 0, comp, -1).astype(np.int64)


def _adjacent_pairs(scene: Scene, sp_sem: np.ndarray, options: LiftOptions) -> np.ndarray:
    """(E, 2) superpoint pairs that may merge: graph edges, or same-part pairs whose 3D boxes are near."""
    if options.adjacency == "edges":
        return scene.superpoints.edges.reshape(-1, 2)
    box3d, _ = group_bounds(scene.superpoints.labels, scene.scan.xyz, scene.superpoints.count)
    out = []
    for j in np.unique(sp_sem[sp_sem >= 0]):
        idx = np.flatnonzero(sp_sem == j)
        lo, hi = box3d[idx, :3], box3d[idx, 3:]
        gap = np.maximum((lo[:, None, :] - hi[None, :, :]).max(axis=2), (lo[None, :, :] - hi[:, None, :]).max(axis=2))
        a, b = np.nonzero(np.triu(gap < options.adjacency_gap, k=1))
        out.append(np.stack([idx[a], idx[b]], axis=1))
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0, 2), np.int64)


def _components(edges: np.ndarray, sp_sem: np.ndarray) -> np.ndarray:
    """One group per connected component of same-part superpoints; -1 for unlabeled ones."""
    s = sp_sem.shape[0]
    if edges.size:
        u, v = edges[:, 0], edges[:, 1]
        keep = (sp_sem[u] >= 0) & (sp_sem[u] == sp_sem[v])
        graph = sparse.coo_matrix((np.ones(int(keep.sum())), (u[keep], v[keep])), shape=(s, s))
    else:
        graph = sparse.coo_matrix((s, s))
    _, comp = connected_components(graph, directed=False)
    return np.where(sp_sem >= 0, comp, -1).astype(np.int64)


def _compact(ins: np.ndarray, sem: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Renumber instance ids 0..I-1 (keeping their order) and give each its part."""
    labeled = ins >= 0
    ids, inverse = np.unique(ins[labeled], return_inverse=True)
    out = np.full(ins.shape, -1, np.int32)
    out[labeled] = inverse
    part = np.zeros(ids.size, np.int32)
    part[inverse] = sem[labeled]
    return out, part


def instance_boxes(scene: Scene, ins: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, I, 4) xyxy box of each instance's pixels per view (from the index maps, so it is drawn the
    way a detector's box is: splat extent, exclusive right/bottom edge), and (K, I) visible points."""
    from scipy import ndimage

    views = scene.views
    boxes = np.zeros((views.k, count, 4))
    seen = np.zeros((views.k, count))
    lookup = np.append(ins, -1) + 1  # background (-1) and unlabeled points map to 0
    for v in range(views.k):
        seen[v] = np.bincount(ins[views.visible[v] & (ins >= 0)], minlength=count)
        for i, region in enumerate(ndimage.find_objects(lookup[views.index[v]], max_label=count)):
            if region is not None:
                boxes[v, i] = (region[1].start, region[0].start, region[1].stop, region[0].stop)
    return boxes, seen


def _box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes a (..., 4) and b (..., 4), broadcast."""
    w = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    h = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = w * h
    area = lambda x: np.clip(x[..., 2] - x[..., 0], 0, None) * np.clip(x[..., 3] - x[..., 1], 0, None)  # noqa: E731
    union = area(a) + area(b) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def centre_boxes(scene: Scene, ins: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Like `instance_boxes`, but each box is the min/max of the visible points' projected centres (official)."""
    views = scene.views
    boxes = np.zeros((views.k, count, 4))
    seen = np.zeros((views.k, count))
    for v in range(views.k):
        pts = np.flatnonzero(views.visible[v] & (ins >= 0))
        seen[v] = np.bincount(ins[pts], minlength=count)
        boxes[v], _ = group_bounds(ins[pts], views.uv[v, pts], count)
    return boxes, seen


def _instance_iou(scene: Scene, detections: Detections, inc: Incidence, ins: np.ndarray, inst_part: np.ndarray, options: LiftOptions):
    """(I, B) IoU of each instance's 2D box with each checked same-part box in that box's view (0 elsewhere)."""
    count = inst_part.size
    boxes_2d, seen = (centre_boxes if options.check_box == "centres" else instance_boxes)(scene, ins, count)
    kept = np.flatnonzero(inc.kept) if options.check_against == "kept" else np.arange(detections.m)
    views = detections.view[kept]
    iou = _box_iou(boxes_2d[views].transpose(1, 0, 2), detections.boxes[kept][None, :, :].astype(np.float64))  # (I, B)
    valid = (inst_part[:, None] == detections.part[kept][None, :]) & (seen[views].T > 0)
    return np.where(valid, iou, 0.0), kept, seen


def match_instances(
    scene: Scene,
    detections: Detections,
    inc: Incidence,
    ins: np.ndarray,
    inst_part: np.ndarray,
    point_s: np.ndarray,
    options: LiftOptions = LiftOptions(),
) -> tuple[np.ndarray, np.ndarray]:
    """Per instance: best IoU over views with a same-part box (the keep test) and a confidence.

    Confidence = multi-view agreement x vote strength. Agreement = mean over the views that see
    the instance of (best IoU x score) among same-part boxes of that view; vote strength = mean over
    its points of their superpoint's s. An instance every view boxes tightly with confident boxes
    scores near 1; a fragment or a weakly voted region scores low, so mAP can rank predictions.
    """
    count = inst_part.size
    if count == 0:
        return np.zeros(0), np.zeros(0)
    iou, kept, seen = _instance_iou(scene, detections, inc, ins, inst_part, options)
    match = iou * detections.score[kept][None, :]
    per_view = np.zeros((count, scene.views.k))
    for v in np.unique(detections.view[kept]):
        per_view[:, v] = match[:, detections.view[kept] == v].max(axis=1)
    agreement = per_view.sum(axis=1) / np.maximum((seen > 0).sum(axis=0), 1)
    labeled = ins >= 0
    strength = np.bincount(ins[labeled], weights=point_s[labeled], minlength=count) / np.maximum(
        np.bincount(ins[labeled], minlength=count), 1
    )
    best_iou = iou.max(axis=1) if iou.shape[1] else np.zeros(count)
    return best_iou, agreement * strength


def _naive(scene: Scene, detections: Detections, inc: Incidence, parts: tuple[str, ...], options: LiftOptions) -> Segmentation:
    """Paper ablation baseline: each visible point takes the part of the best-scoring box holding it.

    Instances are connected components of same-part points in a kNN graph of the points; each is
    scored by the mean score of the boxes that labeled its points.
    """
    best = inc.point_best
    sem = np.full(best.shape, -1, np.int32)
    sem[best >= 0] = detections.part[best[best >= 0]]
    labeled = np.flatnonzero(sem >= 0)
    n = sem.shape[0]
    ins = np.full(n, -1, np.int64)
    if labeled.size:
        xyz = scene.scan.xyz[labeled]
        k = min(options.naive_neighbors + 1, labeled.size)
        _, nbr = cKDTree(xyz).query(xyz, k=k, workers=-1)
        nbr = nbr.reshape(labeled.size, k)
        rows = np.repeat(np.arange(labeled.size), k)
        cols = nbr.ravel()
        same = sem[labeled][rows] == sem[labeled][cols]
        graph = sparse.coo_matrix((np.ones(int(same.sum())), (rows[same], cols[same])), shape=(labeled.size,) * 2)
        _, comp = connected_components(graph, directed=False)
        ins[labeled] = comp
    ins, inst_part = _compact(ins, sem)
    lab = ins >= 0
    score = np.bincount(ins[lab], weights=detections.score[best[lab]], minlength=inst_part.size) / np.maximum(
        np.bincount(ins[lab], minlength=inst_part.size), 1
    )
    return Segmentation(sem=sem, ins=ins, instance_part=inst_part, instance_score=score.astype(np.float32), parts=parts)
