"""Label copies (pipeline.repeats, EditSession.repeat) on hand-made CAD-like scenes: a top on four
identical legs, a mirrored pair of doors with handles, a plain panel that must not "repeat" a
door-sized rectangle."""

from __future__ import annotations

import numpy as np
import pytest

from app.editing import EditSession
from pipeline.repeats import TURNS, find_copies
from pipeline.scan import make_scan
from pipeline.superpoints import Superpoints

STEP = 0.01  # about one point per STEP² of surface


def box(lo, hi, rng, skip=()) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals sampled on the faces of an axis-aligned box (faces in `skip`,
    as (axis, side), left out: a face glued to another part)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts, nrm = [], []
    for axis in range(3):
        for side in (0, 1):
            if (axis, side) in skip:
                continue
            other = [a for a in range(3) if a != axis]
            area = np.prod(hi[other] - lo[other])
            n = max(int(area / STEP**2), 4)
            p = lo + rng.random((n, 3)) * (hi - lo)
            p[:, axis] = hi[axis] if side else lo[axis]
            normal = np.zeros((n, 3))
            normal[:, axis] = 1.0 if side else -1.0
            pts.append(p)
            nrm.append(normal)
    return np.concatenate(pts), np.concatenate(nrm)


def scene(parts: list[tuple[np.ndarray, np.ndarray]]):
    xyz = np.concatenate([p for p, _ in parts])
    normal = np.concatenate([n for _, n in parts])
    label = np.concatenate([np.full(len(p), k) for k, (p, _) in enumerate(parts)])
    return xyz, normal, label


def iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def table():
    """Label 0: the top; 1-4: legs (their top faces glued under it)."""
    rng = np.random.default_rng(1)
    parts = [box((-0.5, 0.5, -0.3), (0.5, 0.56, 0.3), rng)]
    for x, z in ((-0.45, -0.25), (0.4, -0.25), (-0.45, 0.2), (0.4, 0.2)):
        parts.append(box((x, 0.0, z), (x + 0.05, 0.5, z + 0.05), rng, skip={(1, 1)}))
    return scene(parts)


@pytest.fixture(scope="module")
def doors():
    """Label 0, 1: two doors; 2: the left door's handle near its inner edge, high up; 3: the right
    door's, mirrored (so only the x mirror maps one door with its handle onto the other)."""
    rng = np.random.default_rng(2)
    left = box((-0.32, 0.0, 0.0), (-0.02, 0.6, 0.03), rng)
    right = box((0.02, 0.0, 0.0), (0.32, 0.6, 0.03), rng)
    h_left = box((-0.08, 0.4, 0.03), (-0.06, 0.52, 0.06), rng, skip={(2, 0)})
    h_right = box((0.06, 0.4, 0.03), (0.08, 0.52, 0.06), rng, skip={(2, 0)})
    return scene([left, right, h_left, h_right])


def test_the_turns_are_the_48_signed_axis_permutations():
    assert len(TURNS) == 48 and len({t.tobytes() for t in TURNS}) == 48
    assert np.allclose(TURNS[0], np.eye(3))
    assert all(np.allclose(t @ t.T, np.eye(3)) for t in TURNS)
    assert sorted(np.round(np.linalg.det(TURNS)).tolist()) == [-1.0] * 24 + [1.0] * 24


def test_one_leg_finds_the_other_three(table):
    xyz, normal, label = table
    copies = find_copies(xyz, normal, label == 1, label != 1)
    assert len(copies) == 3
    found = sorted(max(range(2, 5), key=lambda k: iou(c, label == k)) for c in copies)
    assert found == [2, 3, 4]
    assert all(max(iou(c, label == k) for k in range(2, 5)) >= 0.9 for c in copies)
    assert not any(c[label == 1].any() for c in copies)  # never the template's own points
    assert not np.any(np.sum(copies, axis=0) > 1)  # nor each other's


def test_a_door_with_its_handle_finds_its_mirror_image(doors):
    xyz, normal, label = doors
    template = (label == 0) | (label == 2)
    copies = find_copies(xyz, normal, template, ~template)
    assert len(copies) == 1
    assert iou(copies[0], (label == 1) | (label == 3)) >= 0.9


def test_a_door_sized_rectangle_on_a_plain_panel_is_not_repeated():
    rng = np.random.default_rng(3)
    xyz, normal = box((-0.6, 0.0, 0.0), (0.6, 0.8, 0.03), rng)
    front = (normal[:, 2] > 0.5) & (xyz[:, 0] > -0.55) & (xyz[:, 0] < -0.25) & (xyz[:, 1] > 0.1) & (xyz[:, 1] < 0.6)
    assert front.sum() > 1000
    assert find_copies(xyz, normal, front, ~front) == []


def test_nothing_to_copy_gives_no_copies(table):
    xyz, normal, label = table
    none = np.zeros(len(xyz), bool)
    assert find_copies(xyz, normal, none, ~none) == []
    few = none.copy()
    few[np.flatnonzero(label == 1)[:5]] = True
    assert find_copies(xyz, normal, few, ~few) == []  # too few points to have a shape
    assert find_copies(xyz, normal, label == 1, none) == []  # no free points


def session_of(xyz, normal, parts=("top", "leg")) -> EditSession:
    scan = make_scan(xyz.astype(np.float32), normal=normal.astype(np.float32), source="table", normalize=False)
    labels = np.arange(scan.n, dtype=np.int32) // 50  # any superpoints: repeat does not use them
    return EditSession(scan, Superpoints(labels, np.zeros((0, 2), np.int64)), parts=parts)


def test_repeat_labels_the_copies_as_new_instances_in_one_undo_step(table):
    xyz, normal, label = table
    s = session_of(xyz, normal)
    s._apply("assign", np.flatnonzero(label == 1), np.full(int((label == 1).sum()), 1, np.int32),
             np.zeros(int((label == 1).sum()), np.int32))
    s._apply("assign", np.flatnonzero(label == 0), np.zeros(int((label == 0).sum()), np.int32),
             np.ones(int((label == 0).sum()), np.int32))
    before = s.ins.copy()
    ids = s.repeat(0)
    assert len(ids) == 3 and len(set(ids)) == 3 and not set(ids) & {0, 1}
    for k in range(2, 5):
        got = max(ids, key=lambda i: iou(s.ins == i, label == k))
        assert iou(s.ins == got, label == k) >= 0.9 and (s.sem[s.ins == got] == 1).all()
    assert all(len(s.seeds[i].base) == (s.ins == i).sum() for i in ids)  # region clicks continue them
    assert (s.ins[label <= 1] == before[label <= 1]).all()  # the leg and the (confirmed) top are kept
    assert s.undo() and (s.ins == before).all()  # all copies gone in one step
    assert s.redo() and len(np.unique(s.ins[label >= 2])) >= 3


def test_repeat_of_a_missing_instance_does_nothing(table):
    xyz, normal, label = table
    s = session_of(xyz, normal)
    assert s.repeat(-1) == [] and s.repeat(7) == [] and not s.can_undo


def test_a_copy_of_another_colour_is_not_one(table):
    xyz, normal, label = table
    rgb = np.full((len(xyz), 3), 120, np.uint8)
    rgb[label == 4] = (200, 40, 40)  # the same shape, painted another colour: another part
    copies = find_copies(xyz, normal, label == 1, label != 1, rgb=rgb)
    found = sorted(max(range(2, 5), key=lambda k: iou(c, label == k)) for c in copies)
    assert found == [2, 3]


def test_the_annotator_presses_label_copies_only_when_it_can_help(monkeypatch):
    import app.annotator as annotator
    from types import SimpleNamespace

    gt_sem = np.array([0] * 4 + [0] * 4 + [1] * 4, np.int32)  # two instances of part 0, one of part 1
    gt_ins = np.array([0] * 4 + [1] * 4 + [2] * 4, np.int32)
    session = SimpleNamespace(sem=np.where(gt_ins == 0, 0, -1), ins=np.where(gt_ins == 0, 5, -1))
    wants = lambda ious, done={0}: annotator._wants_copies(session, gt_sem, gt_ins, 0, set(done), {5}, ious, 0.9)
    monkeypatch.setattr(annotator, "COPIES_DONE", False)
    monkeypatch.setattr(annotator, "COPIES_MIN_CLICKS", 0)
    monkeypatch.setattr(annotator, "COPIES", False)
    monkeypatch.setattr(annotator, "COPIES_COVERED", 0.9)
    assert not wants([0.0, 1.0])
    monkeypatch.setattr(annotator, "COPIES", True)
    assert wants([0.0, 1.0])  # instance 1 of the part is still unlabeled
    assert not wants([0.0, 1.0], done={0, 1})  # no instance of the part left
    session.sem, session.ins = np.where(gt_ins <= 1, 0, -1), np.where(gt_ins == 0, 5, np.where(gt_ins == 1, 6, -1))
    assert not wants([0.0, 1.0])  # the other one is labeled already
    session.sem, session.ins = np.where(gt_ins == 0, 0, -1), np.where(gt_ins == 0, 5, -1)
    monkeypatch.setattr(annotator, "COPIES_DONE", True)
    assert not wants([0.0, 0.5]) and wants([0.0, 0.5, 0.95])  # capped under the target: no press
    monkeypatch.setattr(annotator, "COPIES_MIN_CLICKS", 3)
    assert not wants([0.0, 0.95]) and wants([0.0, 0.3, 0.6, 0.95])  # a cheap part: no press


def test_a_sloppy_copy_is_finished_on_the_region_graph():
    """A copy that missed a corner of box B and took a strip of box A's top becomes box B: the
    region a click at its core selects, the copy as its base (finish_copies)."""
    from pipeline import region as rg
    from pipeline.repeats import finish_copies
    from tests.test_region import superpoints_of, two_boxes

    scan, which, patch = two_boxes()
    graph = rg.point_graph(scan)
    levels = [rg.level(graph, superpoints_of(scan, patch))]
    b = which == 1
    x = scan.xyz
    lo, hi = x[b].min(axis=0), x[b].max(axis=0)
    at = (x - lo) / (hi - lo)  # box B's own frame: 0..1 on each axis
    copy = (b & ~((at[:, 0] > 0.7) & (at[:, 1] > 0.7))) | ((which == 0) & (at[:, 1] > -0.05) & (at[:, 0] < -0.1))
    assert 0.6 < iou(copy, b) < 0.85
    held = np.zeros(scan.n, bool)
    free = ~held
    other = np.zeros(scan.n)
    got = finish_copies(graph, levels, x, [copy], held, free, other)
    assert len(got) == 1 and iou(got[0], b) > 0.95
    strict = finish_copies(graph, levels, x, [copy], held, free, other, agree=0.99)  # it disagrees: the copy as found
    assert len(strict) == 1 and (strict[0] == copy).all()
    assert finish_copies(graph, levels, x, [copy], held, free, other, agree=0.99, drop=True) == []
    taken = b & (at[:, 0] < 0.3)  # points not free are never taken
    got = finish_copies(graph, levels, x, [copy], held, ~taken, other, agree=0.0)
    assert not (got[0] & taken).any()


def test_the_annotator_skips_presses_a_user_would_not_make(monkeypatch):
    import app.annotator as annotator
    from types import SimpleNamespace

    gt_sem = np.array([0] * 10 + [0] * 10 + [0] * 30, np.int32)  # a part of three instances: 10, 10 and 30 points
    gt_ins = np.array([0] * 10 + [1] * 10 + [2] * 30, np.int32)
    session = SimpleNamespace(sem=np.where(gt_ins == 0, 0, -1), ins=np.where(gt_ins == 0, 5, -1), confirmed=gt_ins == 0)
    wants = lambda size, done={0}: annotator._wants_copies(session, gt_sem, gt_ins, 0, set(done), {5}, [0.0, 0.3, 0.6, 0.95], 0.9, size)
    neutral = (("COPIES_LIKE", (0.0, float("inf"))), ("COPIES_POINTS", (0, 1.0)), ("COPIES_COVERED", 0.9), ("COPIES_FREE", 0.0))
    for name, value in (("COPIES", True), ("COPIES_DONE", True), ("COPIES_MIN_CLICKS", 3)) + neutral:
        monkeypatch.setattr(annotator, name, value)
    assert wants(10)
    monkeypatch.setattr(annotator, "COPIES_LIKE", (0.7, 1.4))
    assert wants(10) and not wants(10, done={0, 1})  # the one left (30 points) does not look alike
    monkeypatch.setattr(annotator, "COPIES_LIKE", (0.0, float("inf")))
    monkeypatch.setattr(annotator, "COPIES_POINTS", (20, 1.0))
    assert not wants(10)  # too small a part to have a findable shape
    monkeypatch.setattr(annotator, "COPIES_POINTS", (0, 0.1))
    assert not wants(10) and wants(5)  # a part this big (a tabletop) does not repeat
    monkeypatch.setattr(annotator, "COPIES_POINTS", (0, 1.0))
    session.ins = np.where(gt_ins == 0, 5, np.where(gt_ins == 1, 6, 7))  # proposals over instances 1 and 2 at IoU 0.6
    session.ins[np.flatnonzero(gt_ins == 1)[:4]] = -1
    session.ins[np.flatnonzero(gt_ins == 2)[:12]] = -1
    session.sem = np.where(session.ins >= 0, 0, -1)
    monkeypatch.setattr(annotator, "COPIES_COVERED", 0.9)
    assert wants(10)  # under the target: worth a press
    monkeypatch.setattr(annotator, "COPIES_COVERED", 0.5)
    assert not wants(10)  # the proposal will be continued anyway
    monkeypatch.setattr(annotator, "COPIES_COVERED", 0.9)
    session.confirmed = session.ins >= 0
    monkeypatch.setattr(annotator, "COPIES_FREE", 0.5)
    assert not wants(10)  # most of it is taken by a confirmed instance: a copy has no room


def test_a_flat_part_repeats_facing_its_way_only(monkeypatch):
    """Drawer fronts repeat facing the front: the same plate on a panel facing up is junk (FACING)."""
    import pipeline.repeats as repeats

    rng = np.random.default_rng(3)
    front = box((0, 0, 0), (0.4, 0.15, 0.006), rng, skip={(2, 0)})  # a thin plate, its glued back unseen
    beside = box((0.6, 0, 0), (1.0, 0.15, 0.006), rng, skip={(2, 0)})  # its copy beside it
    turn = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # about the x axis: facing +z -> +y
    up = box((0, 0, 0), (0.4, 0.15, 0.006), rng, skip={(2, 0)})
    up = (up[0] @ turn.T + (0, -0.5, 0.3), up[1] @ turn.T)  # the same plate lying on a panel, facing up
    xyz, normal, label = scene([front, beside, up])
    found = lambda: sorted(max((1, 2), key=lambda k: iou(c, label == k)) for c in find_copies(xyz, normal, label == 0, label != 0))  # noqa: E731
    monkeypatch.setattr(repeats, "FACING", -2.0)
    assert found() == [1, 2]
    monkeypatch.setattr(repeats, "FACING", 0.7)
    assert found() == [1]
