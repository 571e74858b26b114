"""`LiftOptions.official()` against the official release's bbox2seg (Colin97/PartSLIP, src/bbox2seg.py).

Two kinds of proof. Hand-made scenes, one per rule where the official code differs from our defaults
(each asserts the official outcome and that the default differs). And `reference_bbox2seg` below: the
official algorithm restated loop by loop (views x superpoints x boxes, union-find, per-view box
check), written from its description, slow on purpose; `lift(..., LiftOptions.official())` must
give the same semantic labels and the same instances on random synthetic scenes and on real shapes
with simulated detections (those skip without ../shared/data).

Run as a script for the agreement over real fused shapes (before = vote 0.5 / tau 0.2 / drop):
    PYTHONPATH=$PWD python tests/test_lifting_official.py --shapes 13 [--detector simulated:harsh]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # conftest, when run as a script

from conftest import SHARED_DATA, needs_shared_data  # noqa: E402
from test_lifting import dets  # noqa: E402  (the same hand-made detections as the lifting tests)

from pipeline.detections import Detections  # noqa: E402
from pipeline.lifting import LiftOptions, incidence, lift, vote  # noqa: E402
from pipeline.scan import Scan  # noqa: E402
from pipeline.scene import Scene  # noqa: E402
from pipeline.superpoints import Superpoints  # noqa: E402
from pipeline.views import Views  # noqa: E402

OFFICIAL = LiftOptions.official()
SMALL = {"handle", "button", "wheel", "knob", "switch", "bulb", "shaft", "touchpad", "camera", "screw"}


# ---------------------------------------------------------------- the reference (slow, loop by loop)


def _iou(a, b) -> float:
    """IoU of two (x1, y1, x2, y2) boxes as the official get_iou computes it (0 when they do not meet).

    Where both boxes have zero area and touch, the official code divides 0 by 0 and its assert
    fails; that never happens with real boxes, and here it reads as 0."""
    left, top, right, bottom = max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])
    if right < left or bottom < top:
        return 0.0
    inter = (right - left) * (bottom - top)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _inside(box, coords: np.ndarray) -> np.ndarray:
    """Strictly inside: a point on an edge is out."""
    x1, y1, x2, y2 = box
    return (coords[:, 0] > x1) & (coords[:, 0] < x2) & (coords[:, 1] > y1) & (coords[:, 1] < y2)


def reference_bbox2seg(xyz, members, preds, uv, index, parts):
    """sem, ins per point from the official algorithm.

    members: list of point-index arrays, one per superpoint. preds: list of dicts {"view", "part",
    "bbox": [x, y, w, h]} (the official COCO-style boxes). uv (K, N, 2) projected point centres,
    index (K, H, W) point seen at each pixel, -1 background (visibility = appearing there).
    """
    n, n_part, n_sp, views = xyz.shape[0], len(parts), len(members), uv.shape[0]
    per_view = [[p for p in preds if p["view"] == v] for v in range(views)]
    corners = lambda p: (p["bbox"][0], p["bbox"][1], p["bbox"][0] + p["bbox"][2], p["bbox"][1] + p["bbox"][3])  # noqa: E731
    seen_count = np.zeros(n_sp)
    covered_count = np.zeros((n_part, n_sp))
    ratios = [[[] for _ in range(n_sp)] for _ in range(n_part)]  # per part, superpoint: one entry per box of the part
    shown = []
    for v in range(views):
        ids = np.unique(index[v])
        mask = np.zeros(n, bool)
        mask[ids[ids >= 0]] = True
        shown.append(mask)
        coords = uv[v]
        valid = [p for p in per_view[v] if _inside(corners(p), coords).mean() < 0.98]  # not the whole object
        for k, pts in enumerate(members):
            vis = pts[mask[pts]]
            seen_count[k] += vis.size
            hit = np.zeros((n_part, vis.size), bool)
            if vis.size:
                c = coords[vis]
                own = (c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max())
            for p in valid:
                j = p["part"]
                if vis.size == 0:
                    ratios[j][k].append(-1.0)
                elif _iou(own, corners(p)) < 1e-6:
                    ratios[j][k].append(0.0)
                else:
                    m = _inside(corners(p), c)
                    hit[j] |= m
                    ratios[j][k].append(m.mean())
            covered_count[:, k] += hit.sum(axis=1)
    score = covered_count / (seen_count[None, :] + 1e-6)
    score[:, seen_count == 0] = 0
    sem = np.full(n, -1, np.int32)
    sp_label = np.full(n_sp, -1)
    for k in range(n_sp):
        if score[:, k].max() < 0.5:
            continue
        small = [j for j in range(n_part) if score[j, k] >= 0.5 and parts[j] in SMALL]
        sp_label[k] = small[-1] if small else int(np.argmax(score[:, k]))
        sem[members[k]] = sp_label[k]

    lo = np.array([xyz[p].min(axis=0) for p in members])
    hi = np.array([xyz[p].max(axis=0) for p in members])
    ins = np.full(n, -1, np.int32)
    next_id = 0
    for j in range(n_part):
        parent = list(range(n_sp))

        def root(x):
            while parent[x] != x:
                x = parent[x]
            return x

        for i in range(n_sp):
            if sp_label[i] != j:
                continue
            for k in range(i):
                if sp_label[k] != j or max((lo[i] - hi[k]).max(), (lo[k] - hi[i]).max()) >= 0.02:
                    continue
                ri, rk = np.array(ratios[j][i]), np.array(ratios[j][k])
                both = (ri > -1) & (rk > -1)
                top = max(ri[both].sum(), rk[both].sum()) if both.any() else 0.0
                dist = 1.0 if (not both.any() or top < 1e-3) else np.abs(ri[both] - rk[both]).sum() / top
                sizes = (members[i].size, members[k].size)
                if dist < 0.2 and max(sizes) / min(sizes) < 100:
                    parent[root(i)] = root(k)
        groups: dict[int, list] = {}
        for i in range(n_sp):
            groups.setdefault(root(i), []).append(members[i])
        instances = [np.concatenate(groups[r]) for r in range(n_sp) if r in groups and sp_label[r] == j]
        for inst in instances:
            ok = False
            for v in range(views):
                vis = inst[shown[v][inst]]
                if vis.size == 0:
                    continue
                c = uv[v][vis]
                own = (c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max())
                if any(_iou(own, corners(p)) > 0.5 for p in per_view[v] if p["part"] == j):
                    ok = True
                    break
            if ok:
                ins[inst] = next_id
                next_id += 1
    return sem, ins


def reference_of(scene: Scene, d: Detections):
    """Our scene and detections in the official inputs' form, through the reference."""
    labels = scene.superpoints.labels
    members = [np.flatnonzero(labels == s) for s in range(scene.superpoints.count)]
    preds = [
        {"view": int(d.view[i]), "part": int(d.part[i]), "bbox": [float(b[0]), float(b[1]), float(b[2]) - float(b[0]), float(b[3]) - float(b[1])]}
        for i, b in enumerate(d.boxes)
    ]
    return reference_bbox2seg(scene.scan.xyz, members, preds, scene.views.uv, scene.views.index, d.parts)


def same_instances(a: np.ndarray, b: np.ndarray) -> bool:
    """The same points carry instances and they group the same way (ids may be numbered differently)."""
    if not np.array_equal(a >= 0, b >= 0):
        return False
    pairs = np.unique(np.stack([a[a >= 0], b[b >= 0]], axis=1), axis=0)
    return np.unique(pairs[:, 0]).size == pairs.shape[0] == np.unique(pairs[:, 1]).size


# ---------------------------------------------------------------- scenes


def scene_of(uv: np.ndarray, visible: np.ndarray, labels: np.ndarray, xyz: np.ndarray | None = None, size: int = 100) -> Scene:
    """A scene from per-view pixel positions; every visible point owns the pixel under it."""
    k, n = visible.shape
    index = np.full((k, size, size), -1, np.int32)
    for v in range(k):
        pts = np.flatnonzero(visible[v])
        px = np.clip(uv[v, pts].astype(int), 0, size - 1)
        index[v, px[:, 1], px[:, 0]] = pts
        shown = np.zeros(n, bool)
        shown[index[v][index[v] >= 0]] = True
        visible[v] = shown  # collisions: only the point that owns a pixel is visible
    if xyz is None:
        xyz = np.concatenate([uv[0] / 100, np.zeros((n, 1))], axis=1)
    scan = Scan(xyz=xyz.astype(np.float32), rgb=np.zeros((n, 3), np.uint8), normal=np.tile(np.float32([0, 0, 1]), (n, 1)))
    views = Views(
        images=np.full((k, size, size, 3), 255, np.uint8),
        index=index,
        uv=uv.astype(np.float32),
        visible=visible,
        world_to_camera=np.tile(np.eye(4), (k, 1, 1)),
        intrinsics=np.tile(np.eye(3), (k, 1, 1)),
        angles=np.zeros((k, 2)),
    )
    labels = labels.astype(np.int32)
    return Scene(scan, views, Superpoints(labels=labels, edges=np.zeros((0, 2), np.int32)))


def blocks(columns: list[int], views: int = 1, edges=()) -> Scene:
    """Superpoint b is a 10-row block of columns[b] point columns at pixel centres, left to right."""
    xs, ys, labels, x0 = [], [], [], 0
    for b, width in enumerate(columns):
        gx, gy = np.meshgrid(np.arange(width) + 0.5 + x0, np.arange(10) + 0.5)
        xs.append(gx.ravel())
        ys.append(gy.ravel())
        labels.append(np.full(gx.size, b))
        x0 += width
    uv = np.stack([np.concatenate(xs), np.concatenate(ys)], axis=1)
    uv = np.tile(uv[None], (views, 1, 1))
    scene = scene_of(uv, np.ones((views, uv.shape[1]), bool), np.concatenate(labels))
    sp = Superpoints(labels=scene.superpoints.labels, edges=np.array(edges, np.int32).reshape(-1, 2))
    return Scene(scene.scan, scene.views, sp)


def with_views(scene: Scene, **changes) -> Scene:
    views = Views(**{**scene.views.__dict__, **changes})
    return Scene(scene.scan, views, scene.superpoints)


def hide(scene: Scene, view: int, points: np.ndarray) -> Scene:
    """The points are occluded in `view`: not visible and owning no pixel (they still project)."""
    visible, index = scene.views.visible.copy(), scene.views.index.copy()
    visible[view, points] = False
    index[view][np.isin(index[view], points)] = -1
    return with_views(scene, visible=visible, index=index)


def scores(scene: Scene, d: Detections, options: LiftOptions) -> tuple[np.ndarray, np.ndarray]:
    inc = incidence(scene, d, options)
    seen = inc.sp_visible.sum(axis=1)
    return vote(inc, d.parts, options)[0], inc.sp_part[:, 0] / np.maximum(seen, 1)


def agrees(scene: Scene, d: Detections) -> None:
    seg = lift(scene, d, OFFICIAL)
    sem, ins = reference_of(scene, d)
    assert np.array_equal(seg.sem, sem)
    assert same_instances(seg.ins, ins)


# ---------------------------------------------------------------- one hand-made test per difference


def test_a_failed_box_check_keeps_the_label_and_drops_only_the_instance():
    # bbox2seg.py 167-171: only flagged instances get ins_seg; sem_seg (line 100) is never undone.
    scene = blocks([10, 60])
    d = dets([[0, 0, 20, 20]])  # all of block 0, but its 2D box has IoU about 0.2 with the box
    seg = lift(scene, d, OFFICIAL)
    block0 = scene.superpoints.labels == 0
    assert (seg.sem[block0] == 0).all() and (seg.ins[block0] == -1).all() and seg.instances == 0
    ours = lift(scene, d, LiftOptions(vote_threshold=0.5, tau=0.2, unverified="drop"))
    assert (ours.sem[block0] == -1).all()
    agrees(scene, d)


def test_b_exactly_half_does_not_pass():
    # bbox2seg.py 85 and 91: s = hits / (visible + 1e-6), kept when s >= 0.5: exactly 50% fails.
    scene = blocks([10, 60])
    half = dets([[0, 0, 5, 20]])  # columns x = 0.5 .. 4.5 of block 0 strictly inside: 50 of 100
    assert scores(scene, half, OFFICIAL)[0][0] == -1
    assert scores(scene, half, LiftOptions(vote_threshold=0.5))[0][0] == 0
    more = dets([[0, 0, 5, 20], [0, 0, 5.6, 1.0]])  # one more point (5.5, 0.5): 51 of 100
    assert scores(scene, more, OFFICIAL)[0][0] == 0
    agrees(scene, half)
    agrees(scene, more)


def test_c_a_box_counts_only_where_it_overlaps_the_superpoints_2d_box():
    # bbox2seg.py 64-81: bb1 = extent of the superpoint's visible points; IoU < 1e-6 -> ratio 0, no hits.
    # A superpoint seen as one vertical line has a zero-area box: no box ever counts for it.
    uv = np.stack([np.full(10, 2.5), np.arange(10) + 0.5], axis=1)
    body = np.stack(np.meshgrid(np.arange(60) + 10.5, np.arange(10) + 0.5), axis=-1).reshape(-1, 2)
    scene = scene_of(np.concatenate([uv, body])[None], np.ones((1, 610), bool), np.r_[np.zeros(10), np.ones(600)])
    d = dets([[0, 0, 5, 10]])
    assert scores(scene, d, OFFICIAL)[0][0] == -1
    assert scores(scene, d, LiftOptions(vote_threshold=0.5))[0][0] == 0
    # A tiny box around one point of a wide superpoint: IoU 1e-4 / 621 < 1e-6, so it adds nothing.
    wide = blocks([70])
    tiny = dets([[3.495, 3.495, 3.505, 3.505]])
    assert incidence(wide, tiny, OFFICIAL).sp_part[0, 0] == 0
    assert incidence(wide, tiny, LiftOptions()).sp_part[0, 0] == 1
    agrees(scene, d)


def test_d_the_check_box_is_the_extent_of_point_centres():
    # bbox2seg.py 155-157: bb1 = min/max of the instance's projected points, not of its pixels.
    scene = blocks([10, 60], views=3)
    # View 0's box: IoU 49.5/81 = 0.61 with the centres' box (0.5..9.5), 0.495 with the pixels' (0..10).
    # Views 1-2 vote the block fully with loose boxes (IoU 0.2), so s = (40 + 100 + 100) / 300.
    d = dets([[0.5, 0.5, 6, 9.5], [0, 0, 20, 20], [0, 0, 20, 20]], view=[0, 1, 2])
    block0 = scene.superpoints.labels == 0
    assert (lift(scene, d, OFFICIAL).ins[block0] >= 0).all()
    pixels = LiftOptions(**{**OFFICIAL.__dict__, "check_box": "pixels"})
    assert (lift(scene, d, pixels).ins[block0] == -1).all()
    agrees(scene, d)


def test_e_adjacency_is_3d_boxes_closer_than_002_not_graph_edges():
    # bbox2seg.py 22-34, 122: connectivity = bounding boxes less than 0.02 apart (xyz = pixels / 100).
    near = blocks([10, 10, 60])  # blocks 0 and 1 are 0.01 apart, no graph edge between them
    d = dets([[0, 0, 20, 10]])  # one box over both: identical coverage
    labels = near.superpoints.labels
    seg = lift(near, d, OFFICIAL)
    assert seg.ins[labels == 0][0] == seg.ins[labels == 1][0] >= 0
    assert lift(near, d, LiftOptions(vote_threshold=0.5, tau=0.2)).instances == 0  # no edge: two parts, both fail the check
    far = blocks([10, 10, 60], views=3, edges=[(0, 1)])  # a graph edge, but block 1 lies 0.05 higher in 3D
    labels = far.superpoints.labels
    xyz = far.scan.xyz.copy()
    xyz[labels == 1, 2] += 0.05
    far = Scene(Scan(xyz=xyz, rgb=far.scan.rgb, normal=far.scan.normal), far.views, far.superpoints)
    far = hide(hide(far, 1, np.flatnonzero(labels == 0)), 2, np.flatnonzero(labels == 1))
    # View 0 boxes both alike (the only view seeing both: distance 0); views 1 and 2 verify each alone.
    d = dets([[0, 0, 20, 10], [10, 0, 20, 10], [0, 0, 10, 10]], view=[0, 1, 2])
    seg = lift(far, d, OFFICIAL)
    assert seg.instances == 2 and seg.ins[labels == 0][0] != seg.ins[labels == 1][0]
    ours = lift(far, d, LiftOptions(vote_threshold=0.5, tau=0.2))
    assert ours.instances == 1 and (ours.ins[labels < 2] == 0).all()
    agrees(near, dets([[0, 0, 20, 10]]))
    agrees(far, d)


def test_e2_pairs_without_shared_evidence_never_merge():
    # bbox2seg.py 125-127: no view sees both (or coverage sums < 1e-3) -> dis = 1: no merge.
    scene = blocks([10, 10, 60], views=2, edges=[(0, 1)])
    labels = scene.superpoints.labels
    scene = hide(hide(scene, 0, np.flatnonzero(labels == 1)), 1, np.flatnonzero(labels == 0))  # no view sees both
    d = dets([[0, 0, 10, 10], [10, 0, 20, 10]], view=[0, 1])
    seg = lift(scene, d, OFFICIAL)
    assert seg.instances == 2
    assert lift(scene, d, LiftOptions(vote_threshold=0.5, tau=0.2)).instances == 1  # ours: no evidence merges
    agrees(scene, d)


def test_f_small_part_priority_takes_the_last_listed_small_part():
    # bbox2seg.py 94-97: reversed(range(n_category)), first small part with s >= 0.5.
    scene = blocks([10, 60])
    d = dets([[0, 0, 10, 10], [0, 0, 6.2, 10]], parts=("door", "knob", "handle"), part=[1, 2])
    # knob covers all of block 0 (s = 1), handle 60% (s = 0.6): the official code takes handle.
    assert d.parts[scores(scene, d, OFFICIAL)[0][0]] == "handle"
    assert d.parts[scores(scene, d, LiftOptions())[0][0]] == "knob"
    agrees(scene, d)


def test_f_whole_object_filter_counts_every_projected_point():
    # bbox2seg.py 57: check_pc_within_bbox(..., screen_coor).mean() over all N points, hidden ones too.
    scene = blocks([10, 60])
    scene = hide(scene, 0, np.flatnonzero(scene.superpoints.labels == 1))  # block 0 is all the view shows
    d = dets([[0, 0, 10, 10]])
    assert incidence(scene, d, OFFICIAL).kept.tolist() == [True]  # 100 of 700 projected points
    assert incidence(scene, d, LiftOptions()).kept.tolist() == [False]  # 100 of 100 visible ones
    agrees(scene, d)


def test_f_box_edges_are_strict():
    # bbox2seg.py 7-11: x1 < x < x2 and y1 < y < y2.
    scene = blocks([10, 60])
    d = dets([[0.5, 0.5, 9.5, 9.5]])  # the outer ring of block 0's point centres lies on the edges
    assert scores(scene, d, OFFICIAL)[1][0] == pytest.approx(64 / 100, abs=1e-5)
    assert scores(scene, d, LiftOptions())[1][0] == pytest.approx(1.0)
    agrees(scene, d)


def test_g_the_check_uses_every_box_of_the_part_even_whole_object_ones():
    # bbox2seg.py 158: preds_per_view[i], not the filtered valid_preds, in the instance check.
    scene = blocks([10, 60], views=3)
    labels = scene.superpoints.labels
    body = np.flatnonzero(labels == 1)
    uv = scene.views.uv.copy()
    uv[1, body] = np.random.default_rng(0).uniform(1, 9, (body.size, 2))  # view 1: the body hides behind block 0
    scene = hide(with_views(scene, uv=uv), 1, body)
    # View 1's box holds every projected point (dropped from voting) and fits block 0 (IoU 0.81);
    # views 0 and 2 vote block 0 with loose boxes (IoU 0.2): s = 200 / 300.
    d = dets([[0, 0, 20, 20], [0, 0, 10, 10], [0, 0, 20, 20]], view=[0, 1, 2])
    assert incidence(scene, d, OFFICIAL).kept.tolist() == [True, False, True]
    seg = lift(scene, d, OFFICIAL)
    assert (seg.sem[labels == 0] == 0).all() and (seg.ins[labels == 0] >= 0).all()
    kept_only = LiftOptions(**{**OFFICIAL.__dict__, "check_against": "kept"})
    assert (lift(scene, d, kept_only).ins[labels == 0] == -1).all()
    agrees(scene, d)


def test_defaults_are_unchanged_and_official_is_an_option():
    default = LiftOptions()
    assert (default.vote_threshold, default.tau, default.unverified) == (0.4, 0.3, "absorb")
    assert (default.adjacency, default.check_box, default.strict_edges) == ("edges", "pixels", False)
    assert (OFFICIAL.vote_threshold, OFFICIAL.tau, OFFICIAL.unverified) == (0.5, 0.2, "keep_label")
    with pytest.raises(ValueError, match="adjacency"):
        LiftOptions(adjacency="knn")


# ---------------------------------------------------------------- exactness on random and real scenes


def random_scene(seed: int, views: int = 3, size: int = 120):
    """Superpoints as blobs of points in 3D, seen in orthographic views with occlusion by chance;
    boxes around groups of superpoints (jittered), plus whole-object, tiny and stray boxes."""
    rng = np.random.default_rng(seed)
    n_sp = int(rng.integers(8, 20))
    centres = rng.uniform(-0.4, 0.4, (n_sp, 3))
    sizes = rng.integers(1, 60, n_sp)
    sizes[rng.random(n_sp) < 0.15] = 1  # single-point superpoints (zero-area 2D boxes)
    labels = np.repeat(np.arange(n_sp), sizes)
    xyz = centres[labels] + rng.normal(0, rng.uniform(0.01, 0.08, n_sp)[labels, None], (labels.size, 3))
    uv = np.zeros((views, labels.size, 2))
    for v in range(views):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        uv[v] = (xyz @ q[:, :2]) * size * 0.9 + size / 2
    visible = rng.random((views, labels.size)) < 0.8
    scene = scene_of(uv, visible, labels, xyz=xyz, size=size)
    parts = ("door", "handle", "knob", "leg")
    boxes, view, part = [], [], []
    for v in range(views):
        for _ in range(int(rng.integers(2, 8))):
            group = rng.choice(n_sp, size=int(rng.integers(1, 4)), replace=False)
            pts = np.flatnonzero(np.isin(labels, group) & scene.views.visible[v])
            if pts.size == 0:
                continue
            lo, hi = scene.views.uv[v, pts].min(axis=0), scene.views.uv[v, pts].max(axis=0)
            pad = rng.uniform(-0.15, 0.3, 4) * np.r_[hi - lo, hi - lo] + rng.uniform(0, 1.5, 4)
            boxes.append([lo[0] - pad[0], lo[1] - pad[1], hi[0] + pad[2], hi[1] + pad[3]])
            view.append(v)
            part.append(int(rng.integers(0, len(parts))))
        boxes.append([-1, -1, size + 1, size + 1])  # whole object
        view.append(v)
        part.append(int(rng.integers(0, len(parts))))
        x, y = rng.uniform(0, size, 2)
        boxes.append([x, y, x + rng.uniform(0.01, 3), y + rng.uniform(0.01, 3)])  # tiny or stray
        view.append(v)
        part.append(int(rng.integers(0, len(parts))))
    d = Detections(
        boxes=np.array(boxes, np.float32), view=np.array(view, np.int32), part=np.array(part, np.int32),
        score=rng.uniform(0.3, 1, len(boxes)).astype(np.float32), parts=parts,
    )
    return scene, d


@pytest.mark.parametrize("seed", range(12))
def test_official_equals_the_reference_on_random_scenes(seed):
    scene, d = random_scene(seed)
    seg = lift(scene, d, OFFICIAL)
    sem, ins = reference_of(scene, d)
    assert np.array_equal(seg.sem, sem), f"{np.mean(seg.sem != sem):.1%} of points differ"
    assert same_instances(seg.ins, ins)


def test_random_scenes_exercise_the_rules():
    """The random scenes are not trivial: labels, instances, failed checks and unlabeled points occur."""
    labeled = failed = instances = 0
    for seed in range(12):
        scene, d = random_scene(seed)
        sem, ins = reference_of(scene, d)
        labeled += int((sem >= 0).sum())
        failed += int(((sem >= 0) & (ins < 0)).sum())
        instances += int(np.unique(ins[ins >= 0]).size)
    assert labeled > 0 and failed > 0 and instances > 12


def real_case(path: Path, size: int, points: int | None = None, detector: str = "simulated:mild"):
    from pipeline.detectors import load_detector
    from pipeline.formats import load_scan
    from pipeline.scene import prepare

    scan = load_scan(path) if points is None else load_scan(path, point_limit=points)
    scene = prepare(scan, size=size)
    return scene, load_detector(detector).detect(scene, list(scan.parts))


@needs_shared_data
@pytest.mark.parametrize("name", ["Refrigerator", "Table"])
def test_official_equals_the_reference_on_real_shapes(name):
    path = sorted((SHARED_DATA / "scans").glob(f"{name}_*.npz"))[0]  # 10k-point samples, 400 px: quick
    scene, d = real_case(path, size=400)
    seg = lift(scene, d, OFFICIAL)
    sem, ins = reference_of(scene, d)
    assert (sem >= 0).mean() > 0.3  # the simulated boxes label much of the shape
    assert np.array_equal(seg.sem, sem), f"{np.mean(seg.sem != sem):.2%} of points differ"
    assert same_instances(seg.ins, ins)


def test_eval_command_takes_official(monkeypatch, capsys):
    import pipeline.evaluate
    from app.cli import main

    seen = {}

    def fake_evaluate(data, detector, variants, **kwargs):
        seen["options"] = list(variants)
        raise SystemExit(0)

    monkeypatch.setattr(pipeline.evaluate, "evaluate", fake_evaluate)
    with pytest.raises(SystemExit):
        main(["eval", "--data", "nowhere", "--detector", "simulated:mild", "--lifting", "official"])
    assert seen["options"] == [OFFICIAL]


# ---------------------------------------------------------------- agreement over real fused shapes


def agreement_main(argv=None) -> int:
    """Per shape: % of points whose semantic label (and instance grouping) equals the reference's."""
    import time

    parser = argparse.ArgumentParser(description=agreement_main.__doc__)
    parser.add_argument("--shapes", type=int, default=13)
    parser.add_argument("--folder", default=str(SHARED_DATA / "fused"))
    parser.add_argument("--detector", default="simulated:mild", help="simulated detector spec making the boxes")
    args = parser.parse_args(argv)
    paths = sorted(Path(args.folder).glob("*.npz"))
    by_category: dict[str, list[Path]] = {}
    for p in paths:
        by_category.setdefault(p.stem.rsplit("_", 1)[0], []).append(p)
    chosen = [ps[0] for _, ps in sorted(by_category.items())][: args.shapes]  # one shape per category
    variants = {"before (vote 0.5, tau 0.2, drop)": LiftOptions(vote_threshold=0.5, tau=0.2, unverified="drop"), "official()": OFFICIAL}
    rows = {name: [] for name in variants}
    for path in chosen:
        start = time.perf_counter()
        scene, d = real_case(path, size=800, detector=args.detector)
        sem, ins = reference_of(scene, d)
        line = [f"{path.stem:<24} {d.m:>3} boxes {scene.superpoints.count:>4} superpoints"]
        for name, options in variants.items():
            seg = lift(scene, d, options)
            sem_agree = float(np.mean(seg.sem == sem))
            rows[name].append((sem_agree, same_instances(seg.ins, ins)))
            line.append(f"{name.split(' ')[0]} sem {sem_agree:.2%} ins {'same' if same_instances(seg.ins, ins) else 'differ'}")
        print("  ".join(line), f"({time.perf_counter() - start:.0f} s)", flush=True)
    for name, values in rows.items():
        sem_values = [v[0] for v in values]
        print(
            f"{name}: semantic agreement median {np.median(sem_values):.2%} (min {min(sem_values):.2%}) over {len(values)} shapes;"
            f" identical instances on {sum(v[1] for v in values)}/{len(values)}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(agreement_main())
