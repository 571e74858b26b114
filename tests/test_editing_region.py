"""Region clicks through the editing model: one undo step, seeds per instance, proposals, confirmation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_region import iou, seed_of, superpoints_of, two_boxes

from app.editing import EditSession
from pipeline.scan import make_scan
from pipeline.segmentation import Segmentation


@pytest.fixture(scope="module")
def boxes():
    scan, box, patch = two_boxes()
    return scan, box, patch, superpoints_of(scan, patch)


def front(box, patch, b):
    return (box == b) & (patch % 100 // 4 == 5)


def test_a_region_click_selects_the_box_in_one_undo_step(boxes):
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    inst = s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=0)
    assert iou(s.ins == inst, box == 1) > 0.97 and (s.sem[s.ins == inst] == 0).all()
    assert s.confirmed_mask()[box == 1].all()
    assert s.undo() and (s.ins == -1).all() and not s.can_undo and not s.confirmed_mask().any()
    assert s.redo() and iou(s.ins == inst, box == 1) > 0.97


def test_a_ctrl_click_removes_a_wrongly_proposed_piece_and_undo_restores_it(boxes):
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    both = np.zeros(scan.n, np.int32)  # a proposal that merged the two boxes into one "base"
    s.set_segmentation(Segmentation(both + 1, both, np.array([1], np.int32), np.ones(1, np.float32), ("top", "base")))
    inst = s.region_click(int(seed_of(scan, front(box, patch, 0))[0]), part=1, instance=0)
    assert inst == 0 and (s.ins == 0).mean() > 0.95  # the proposal is kept where the click says nothing
    s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=1, instance=inst, negative=True)
    assert iou(s.ins == inst, box == 0) > 0.97 and (s.sem[box == 1] == -1).all()
    s.undo()
    assert (s.ins == 0).mean() > 0.95


def test_clicks_on_one_instance_re_solve_only_it(boxes):
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    a = s.region_click(int(seed_of(scan, front(box, patch, 0))[0]), part=1)
    b = s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=0)
    assert a != b and iou(s.ins == a, box == 0) > 0.97 and iou(s.ins == b, box == 1) > 0.97
    before = s.ins == a
    s.region_click(int(seed_of(scan, (box == 1) & (patch % 100 // 4 == 4))[0]), part=0, instance=b)  # B's back face
    assert ((s.ins == a) == before).all() and iou(s.ins == b, box == 1) > 0.97
    assert len(s.seeds[b].positive) == 2 and len(s.seeds[a].positive) == 1


def test_a_negative_click_without_an_instance_does_nothing(boxes):
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    assert s.region_click(0, part=0, negative=True) == -1 and not s.can_undo


def test_a_plain_edit_forgets_the_seeds_of_the_instances_it_touches(boxes):
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    a = s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=0)
    s.erase([int(sp.labels[np.flatnonzero(box == 1)[0]])])  # the plain one-superpoint tool
    assert a not in s.seeds
    s.undo()
    assert a in s.seeds


def test_remove_unlabels_a_whole_proposed_instance_in_one_undo_step(boxes):
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    ins = np.where(box == 1, 1, 0).astype(np.int32)  # two proposed instances, one per box
    s.set_segmentation(Segmentation(ins.copy(), ins, np.array([0, 1], np.int32), np.ones(2, np.float32), ("top", "base")))
    s.remove(1)
    assert (s.ins[box == 1] == -1).all() and (s.sem[box == 1] == -1).all() and (s.ins[box == 0] == 0).all()
    assert s.confirmed_mask()[box == 1].all() and not s.confirmed_mask()[box == 0].any()  # the user said: nothing here
    assert s.undo() and (s.ins[box == 1] == 1).all() and not s.confirmed_mask().any()
    version = s.version
    s.remove(-1)  # no instance under the click: no change, no undo step
    assert s.version == version


def test_points_of_other_instances_cost_less_while_only_proposed(boxes, monkeypatch):
    import app.editing
    from pipeline import region

    scan, box, patch, sp = boxes
    face = (box == 1) & (patch % 100 // 4 == 5)  # box B's front face
    ins = np.where(box == 1, 0, 2).astype(np.int32)
    ins[face] = 1  # the proposal: B, its front face as another instance, A
    sem = np.where(ins == 0, 0, 1).astype(np.int32)
    s = EditSession(scan, sp, parts=("top", "base"))
    s.set_segmentation(Segmentation(sem, ins, np.array([0, 1, 1], np.int32), np.ones(3, np.float32), ("top", "base")))
    s.assign(np.unique(sp.labels[box == 0]), part=1)  # the user painted A as a new instance: confirmed
    seen = {}
    real = app.editing.region_of

    def spy(graph, levels, positive, negative, base, other, *rest, **kw):
        seen["other"] = np.asarray(other, np.float64)
        return real(graph, levels, positive, negative, base, other, *rest, **kw)

    monkeypatch.setattr(app.editing, "region_of", spy)
    s.region_click(int(seed_of(scan, (box == 1) & (patch % 100 // 4 == 4))[0]), part=0, instance=0)  # B's back
    other = seen["other"]
    assert (other[box == 0] == 1.0).all()  # confirmed: the full price
    assert np.allclose(other[face], region.PROPOSED) and region.PROPOSED < 1.0  # only proposed: a share of it
    assert (other[(box == 1) & ~face] == 0).all()  # the instance's own points


def test_a_further_click_adds_the_region_under_it(boxes):
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    inst = s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=0)
    assert iou(s.ins == inst, box == 1) > 0.97
    s.region_click(int(seed_of(scan, front(box, patch, 0))[0]), part=0, instance=inst)
    assert iou(s.ins == inst, np.ones(scan.n, bool)) > 0.97 and len(s.seeds[inst].added) > 0  # both boxes, one undo step
    s.undo()
    assert iou(s.ins == inst, box == 1) > 0.97


def test_a_ctrl_click_on_a_never_clicked_proposal_keeps_the_rest_of_it(boxes, monkeypatch):
    from pipeline import region

    scan, box, patch, sp = boxes
    both = np.zeros(scan.n, np.int32)  # a proposal that merged the two boxes into one "base", never clicked
    seg = Segmentation(both + 1, both, np.array([1], np.int32), np.ones(1, np.float32), ("top", "base"))
    s = EditSession(scan, sp, parts=("top", "base"))
    s.set_segmentation(seg)
    s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=1, instance=0, negative=True)
    assert iou(s.ins == 0, box == 0) > 0.97  # box B went, box A stayed
    assert s.seeds[0].positive == () and len(s.seeds[0].negative) == 1  # the kept far end is no click of the user's
    seen = {}

    def spy(graph, levels, negative, keep):
        seen["keep"] = keep
        return region.negative_region(graph, levels, negative, keep)

    monkeypatch.setattr("app.editing.negative_region", spy)
    s.undo()
    s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=1, instance=0, negative=True)
    far = int(seen["keep"][0])  # the proposal's point farthest from the Ctrl-click: in box A
    assert box[far] == 0 and len(seen["keep"]) == 1


def test_a_ctrl_click_never_grows_the_instance(boxes, monkeypatch):
    import app.editing

    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    inst = s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=0)
    before = s.ins == inst
    real = app.editing.region_of
    # a re-solve that (at a finer level, say) takes more than the instance held
    monkeypatch.setattr(app.editing, "region_of", lambda *a, **k: (np.ones(scan.n, bool), real(*a, **k)[1]))
    s.region_click(int(seed_of(scan, (box == 1) & (patch % 100 // 4 == 4))[0]), part=0, instance=inst, negative=True)
    assert not ((s.ins == inst) & ~before).any()


def test_a_click_never_shrinks_the_instance(boxes, monkeypatch):
    import app.editing

    scan, box, patch, sp = boxes
    both = np.zeros(scan.n, np.int32)  # a proposal of both boxes as one "base"
    s = EditSession(scan, sp, parts=("top", "base"))
    s.set_segmentation(Segmentation(both + 1, both, np.array([1], np.int32), np.ones(1, np.float32), ("top", "base")))
    real = app.editing.region_of
    # a re-solve that keeps only the seed's own box (as a first click's sweep on a proposal did)
    monkeypatch.setattr(app.editing, "region_of", lambda *a, **k: (box == 1, real(*a, **k)[1]))
    s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=1, instance=0)
    assert (s.ins == 0).all()  # a click says nothing against what the instance held


def plane(n: int = 60):
    """A flat n x n grid with no crease anywhere: two superpoints, a corner and the rest."""
    from pipeline.scan import make_scan
    from pipeline.superpoints import Superpoints, adjacency, knn_edges

    g = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2) / n
    xyz = np.c_[g, np.zeros(len(g))].astype(np.float32)
    normal = np.tile(np.array([0, 0, 1], np.float32), (len(g), 1))
    scan = make_scan(xyz, np.full((len(g), 3), 128, np.uint8), normal=normal)
    corner = (xyz[:, 0] < 0.2) & (xyz[:, 1] < 0.2)
    labels = corner.astype(np.int32)
    return scan, Superpoints(labels, adjacency(labels, knn_edges(scan.xyz, 10))), corner, g


def test_a_further_click_on_a_too_big_atom_adds_only_what_lies_near_it():
    from pipeline import click_rules

    scan, sp, corner, grid = plane()
    x = scan.xyz  # the grid, centred and scaled by make_scan
    s = EditSession(scan, sp, parts=("panel",))
    inst = s.region_click(int(seed_of(scan, corner)[0]), part=0)
    held = s.ins == inst
    assert iou(held, corner) > 0.9
    click = int(np.argmin(np.linalg.norm(grid - [0.4, 0.1], axis=1)))  # on the rest: one atom, over 3x the corner
    d = np.linalg.norm(x[held] - x[click], axis=1).min()
    s.region_click(click, part=0, instance=inst)
    new = (s.ins == inst) & ~held
    assert new[click] and new.sum() < 0.5 * scan.n  # not the whole rest of the plane
    assert np.linalg.norm(x[new] - x[click], axis=1).max() <= click_rules.NEAR_CLICK * d + 1e-6


def lipped_door(width: int):
    """A door panel (front +z) with a raised frame round it, 2 grid steps proud and `width` steps
    wide: inner step walls facing the panel, outer walls down to a body plane behind (concave
    crease there), and a handle plate on the panel. Returns the scan, per-point face (0 panel,
    1 step walls, 2 frame, 3 outer walls, 4 body, 5 plate) and superpoints, one per face."""
    from test_region import H, _face

    ex, ey, ez = np.eye(3)
    p, a, w = 28, 0.3, width * H
    b = a + p * H
    inside = lambda q: (q[:, 0] > a) & (q[:, 0] < b) & (q[:, 1] > a) & (q[:, 1] < b)  # noqa: E731
    parts = [_face([a, a, 0], ex, ey, p, p, ez)]
    steps = [_face([a, a, 0], ey, ez, p, 2, ex), _face([b, a, 0], ey, ez, p, 2, -ex), _face([a, a, 0], ex, ez, p, 2, ey), _face([a, b, 0], ex, ez, p, 2, -ey)]
    frame = _face([a - w, a - w, 2 * H], ex, ey, p + 2 * width, p + 2 * width, ez)
    n = p + 2 * width
    outer = [
        _face([a - w, a - w, -2 * H], ey, ez, n, 4, -ex), _face([b + w, a - w, -2 * H], ey, ez, n, 4, ex),
        _face([a - w, a - w, -2 * H], ex, ez, n, 4, -ey), _face([a - w, b + w, -2 * H], ex, ez, n, 4, ey),
    ]
    body = _face([a - w - 10 * H, a - w - 10 * H, -2 * H], ex, ey, n + 20, n + 20, ez)
    lo, hi = a - w, b + w
    body_keep = ~((body[0][:, 0] > lo) & (body[0][:, 0] < hi) & (body[0][:, 1] > lo) & (body[0][:, 1] < hi))
    plate = [_face([a + 4 * H, a + 4 * H, 2 * H], ex, ey, 5, 8, ez)]  # a dark handle plate on the panel, as proud as the frame
    faces = [parts, steps, [(frame[0][~inside(frame[0])], frame[1][~inside(frame[0])])], outer, [(body[0][body_keep], body[1][body_keep])], plate]
    xyz = np.concatenate([q for group in faces for q, _ in group])
    normal = np.concatenate([m for group in faces for _, m in group])
    face = np.concatenate([np.full(len(q), f) for f, group in enumerate(faces) for q, _ in group])
    rgb = np.where((face == 5)[:, None], 0, 255).astype(np.uint8).repeat(3, axis=1)  # a dark plate: its color border cuts it off
    scan = make_scan(xyz, rgb, normal=normal)
    return scan, face, superpoints_of(scan, face)


def test_a_click_on_a_door_panel_takes_its_raised_frame_but_not_a_plate_on_it_or_a_frame_that_goes_on(monkeypatch):
    from pipeline import click_rules

    scan, face, sp = lipped_door(width=3)
    click = int(seed_of(scan, face == 0)[0])
    frame = face == 2
    s = EditSession(scan, sp, parts=("door",))
    monkeypatch.setattr(click_rules, "LIP", 0.0)
    alone = s.ins == s.region_click(click, part=0)
    assert iou(alone, face == 0) > 0.95 and (alone & frame).mean() < 0.05  # the concave step cuts the frame off
    monkeypatch.setattr(click_rules, "LIP", 3.0)
    monkeypatch.setattr(click_rules, "LIP_OUTSIDE", True)
    s = EditSession(scan, sp, parts=("door",))
    got = s.ins == s.region_click(click, part=0)
    assert (got & frame).sum() > 0.95 * frame.sum() and not (got & (face == 4)).any()
    assert not (got & (face == 5)).any()  # the plate lies within the panel's outline: not the panel's frame
    scan, face, sp = lipped_door(width=12)  # a proud frame wider than LIP_REACH: the cabinet's, not the panel's
    s = EditSession(scan, sp, parts=("door",))
    got = s.ins == s.region_click(int(seed_of(scan, face == 0)[0]), part=0)
    assert (got & (face == 2)).sum() < 0.05 * (face == 2).sum()


@pytest.mark.parametrize("band", [2.5, 0.0])
def test_a_further_click_in_a_missed_strip_adds_the_strip_not_the_flush_neighbour_its_atom_runs_on_into(monkeypatch, band):
    from pipeline import click_rules
    from pipeline.superpoints import Superpoints, adjacency, knn_edges

    monkeypatch.setattr(click_rules, "BAND", band)
    scan, _, _, grid = plane()
    x = scan.xyz
    panel = (grid[:, 0] < 0.4) & (grid[:, 1] < 0.4)
    beside = (grid[:, 0] >= 0.4) & (grid[:, 1] < 0.4)  # a strip of the part and a flush neighbour past it, one superpoint
    labels = np.where(panel, 0, np.where(beside, 1, 2)).astype(np.int32)
    s = EditSession(scan, Superpoints(labels, adjacency(labels, knn_edges(x, 10))), parts=("door",))
    inst = s.region_click(int(seed_of(scan, panel)[0]), part=0)
    held = s.ins == inst
    assert iou(held, panel) > 0.9
    click = int(np.argmin(np.linalg.norm(grid - [0.45, 0.2], axis=1)))  # the middle of the missed strip 0.4 <= x < 0.5
    d = np.linalg.norm(x[held] - x[click], axis=1).min()
    s.region_click(click, part=0, instance=inst)
    new = (s.ins == inst) & ~held
    strip_row = beside & (grid[:, 0] < 0.5) & (np.abs(grid[:, 1] - 0.2) < 0.05)
    far = beside & (grid[:, 0] > 0.7)
    assert new[strip_row].all()
    if band:
        assert not new[far].any()
        assert cKDTree(x[held]).query(x[new])[0].max() <= band * d + 1e-6  # within BAND times the click's distance of the instance
    else:  # without the band the click takes the whole superpoint, the neighbour with it
        assert new[far].all()


@pytest.mark.parametrize("cap", [True, False])
def test_a_part_the_detector_is_sure_of_everywhere_still_gives_one_instance_a_click(boxes, monkeypatch, cap):
    """The detector sees a part, not its instances (an oven's knobs): p 0.999 on both boxes made
    every point free at any size price, and a click on one took the other too."""
    import app.editing as editing

    monkeypatch.setattr(editing, "LOGODDS_MAX", editing.LOGODDS_MAX if cap else None)
    scan, box, patch, sp = boxes
    prob = np.zeros((scan.n, 2), np.float32)
    prob[:, 0], prob[:, 1] = 0.999, 0.001
    for b in (0, 1):
        s = EditSession(scan, sp, parts=("knob", "body"))
        s.set_probabilities(prob)
        inst = s.region_click(int(seed_of(scan, front(box, patch, b))[0]), part=0)
        assert (iou(s.ins == inst, box == b) > 0.97) == cap


def test_a_click_where_a_ctrl_click_took_too_much_frees_it(monkeypatch):
    from dataclasses import replace

    from pipeline import click_rules
    from pipeline.superpoints import Superpoints, adjacency, knn_edges

    scan, _, _, grid = plane()
    x = scan.xyz
    panel = (grid[:, 0] < 0.4) & (grid[:, 1] < 0.4)
    beside = (grid[:, 0] >= 0.4) & (grid[:, 1] < 0.4)  # the part's strip 0.4 <= x < 0.5, then a flush neighbour
    labels = np.where(panel, 0, np.where(beside, 2 + (grid[:, 0] // 0.05).astype(np.int32), 1)).astype(np.int32)  # stripes
    sp = Superpoints(labels, adjacency(labels, knn_edges(x, 10)))
    at = lambda p: int(np.argmin(np.linalg.norm(grid - p, axis=1)))  # noqa: E731
    strip = beside & (grid[:, 0] < 0.5)
    got = {}
    for unremove in (False, True):
        monkeypatch.setattr(click_rules, "UNREMOVE", unremove)
        s = EditSession(scan, sp, parts=("door",))
        inst = s.region_click(at([0.2, 0.2]), part=0)
        assert iou(s.ins == inst, panel) > 0.9
        # a Ctrl-click at 0.55 whose region took the strip too (as a re-solve running past a flush border does)
        s.seeds[inst] = replace(s.seeds[inst], negative=(at([0.55, 0.2]),), removed=np.flatnonzero(beside))
        s.region_click(at([0.45, 0.2]), part=0, instance=inst)  # the middle of the missed strip
        got[unremove] = ((s.ins == inst)[strip].mean(), grid[s.seeds[inst].removed, 0].min())
    # off: the strip stays priced out (REMOVED) and the walker's border keeps to it (FIX_REMOVED)
    assert got[False][0] < 0.25 and got[False][1] < 0.5 - 1e-6
    # on: what lies nearer to the click than to the Ctrl-click (x < 0.5) is no longer kept out, and the strip comes back
    assert got[True][1] >= 0.5 - 1e-6 and got[True][0] > 0.35


def test_the_stored_instance_sizes_of_the_clicked_part_reach_a_click_and_not_a_ctrl_click(boxes, monkeypatch):
    import app.editing
    scan, box, patch, sp = boxes
    s = EditSession(scan, sp, parts=("top", "base"))
    s.set_sizes({0: np.array([0.3, 0.4]), 1: np.array([0.6])})
    seen = []
    real = app.editing.region_of

    def spy(*a, **kw):
        seen.append(kw.get("sizes"))
        return real(*a, **kw)

    monkeypatch.setattr(app.editing, "region_of", spy)
    inst = s.region_click(int(seed_of(scan, front(box, patch, 1))[0]), part=0)
    s.region_click(int(seed_of(scan, front(box, patch, 0))[0]), part=0, instance=inst, negative=True)
    s.region_click(int(seed_of(scan, front(box, patch, 0))[0]), part=1)
    assert [None if v is None else v.tolist() for v in seen] == [[0.3, 0.4], None, [0.6]]
    s.set_sizes(None)
    s.region_click(int(seed_of(scan, (box == 1) & (patch % 100 // 4 == 4))[0]), part=0)
    assert seen[-1] is None


@pytest.mark.parametrize("reach", [2.5, 0.0])
def test_a_further_click_whose_re_solve_floods_adds_only_what_lies_near_the_click(monkeypatch, reach):
    """click_rules.ADD_REACH: a click on a missed strip of a nearly whole door had its re-solve run
    on over the cabinet (StorageFurniture_41004, 7,446 -> 21,290 points, IoU 0.90 -> 0.34)."""
    import app.editing
    from pipeline import click_rules
    from pipeline.superpoints import Superpoints, adjacency, knn_edges

    monkeypatch.setattr(click_rules, "ADD_REACH", reach)
    scan, _, _, grid = plane()
    x = scan.xyz
    panel = (grid[:, 0] < 0.4) & (grid[:, 1] < 0.4)
    beside = (grid[:, 0] >= 0.4) & (grid[:, 1] < 0.4)
    labels = np.where(panel, 0, np.where(beside, 1, 2)).astype(np.int32)
    s = EditSession(scan, Superpoints(labels, adjacency(labels, knn_edges(x, 10))), parts=("door",))
    inst = s.region_click(int(seed_of(scan, panel)[0]), part=0)
    held = s.ins == inst
    real = app.editing.region_of

    def flood(*a, **kw):  # the re-solve of a further click taking the whole scan
        mask, price = real(*a, **kw)
        return np.ones_like(mask), price

    monkeypatch.setattr(app.editing, "region_of", flood)
    click = int(np.argmin(np.linalg.norm(grid - [0.45, 0.2], axis=1)))  # the middle of the missed strip 0.4 <= x < 0.5
    d = np.linalg.norm(x[held] - x[click], axis=1).min()
    s.region_click(click, part=0, instance=inst)
    new = (s.ins == inst) & ~held
    assert new[click]
    if reach:
        near_click = np.linalg.norm(x[new] - x[click], axis=1) <= reach * d + 1e-6
        in_piece = cKDTree(x[held]).query(x[new])[0] <= click_rules.BAND * d + 1e-6  # the click's own piece (BAND)
        assert (near_click | in_piece).all()
        assert not new[grid[:, 1] > 0.8].any()  # the far side of the plane stays out
    else:
        assert new[grid[:, 1] > 0.8].all()
