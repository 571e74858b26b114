"""The editing model: commands, undo/redo, granularity, autosave and thread safety, on tiny grids."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from app.editing import EditSession, SessionRegistry, majority_labels
from pipeline.scan import make_scan
from pipeline.segmentation import Segmentation
from pipeline.superpoints import Superpoints


def grid_superpoints(xyz: np.ndarray, cell: float) -> Superpoints:
    """Voxel superpoints with face-adjacency edges: a stand-in re-cut whose size follows `cell`."""
    key = np.floor((xyz + 1.0) / cell).astype(np.int64)
    _, labels = np.unique(key, axis=0, return_inverse=True)
    labels = labels.ravel().astype(np.int32)
    cells = np.array([key[labels == i][0] for i in range(labels.max() + 1)])
    diff = np.abs(cells[:, None, :] - cells[None, :, :]).sum(-1)
    u, v = np.nonzero(np.triu(diff == 1))
    return Superpoints(labels, np.stack([u, v], 1).astype(np.int32))


@pytest.fixture
def scan():
    # Two separated rows of points along x: superpoints 0..3 on the left bar, 4..7 on the right.
    x = np.repeat(np.linspace(0, 0.7, 8), 10)
    left = np.stack([x - 0.9, np.zeros_like(x), np.tile(np.linspace(0, 0.05, 10), 8)], 1)
    right = left + [1.1, 0, 0]
    return make_scan(np.concatenate([left, right]), np.full((160, 3), 90, np.uint8), normal=np.tile([0, 0, 1.0], (160, 1)))


def recut(scan, reg):
    return grid_superpoints(scan.xyz, cell=reg)


def session(scan, tmp_path=None, reg=0.25):
    path = None if tmp_path is None else tmp_path / "autosave" / "s.npz"
    return EditSession(scan, recut(scan, reg), parts=("leg", "seat"), reg=reg, autosave_path=path, recut=recut)


def test_assign_new_instance_and_active_instance(scan):
    s = session(scan)
    a = s.assign([0], part=0)
    b = s.assign([1], part=0)
    assert a != b
    s.assign([2], part=0, instance=a)
    pts = s.points_of([0, 2])
    assert (s.ins[pts] == a).all() and (s.sem[pts] == 0).all()
    assert (s.ins[s.points_of([1])] == b).all()
    assert (s.sem[np.setdiff1d(np.arange(scan.n), s.points_of([0, 1, 2]))] == -1).all()


def test_assign_to_an_instance_of_another_part_starts_a_new_one(scan):
    s = session(scan)
    a = s.assign([0], part=0)
    b = s.assign([1], part=1, instance=a)
    assert b != a and (s.sem[s.points_of([1])] == 1).all()


def test_assign_rejects_unknown_part(scan):
    with pytest.raises(ValueError):
        session(scan).assign([0], part=5)


def test_erase_and_undo_redo(scan):
    s = session(scan)
    s.assign([0, 1], part=1)
    before = s.sem.copy(), s.ins.copy()
    s.erase([1])
    assert (s.sem[s.points_of([1])] == -1).all() and (s.ins[s.points_of([1])] == -1).all()
    assert s.undo()
    assert (s.sem == before[0]).all() and (s.ins == before[1]).all()
    assert s.redo()
    assert (s.sem[s.points_of([1])] == -1).all()
    assert s.undo() and s.undo()
    assert (s.sem == -1).all() and not s.can_undo
    assert not s.undo()
    s.assign([3], part=0)
    assert not s.can_redo  # a new edit drops the redo branch


def test_noop_edit_is_not_an_undo_step(scan):
    s = session(scan)
    s.erase([0])
    assert not s.can_undo


def test_merge_and_split(scan):
    s = session(scan)
    sps = np.unique(s.superpoints.labels)
    left = [i for i in sps if scan.xyz[s.points_of([i]), 0].mean() < 0]
    right = [i for i in sps if scan.xyz[s.points_of([i]), 0].mean() > 0]
    a = s.assign(left, part=0)
    b = s.assign(right, part=1)
    s.merge(a, b)
    assert set(np.unique(s.ins)) == {a} and (s.sem == 0).all()
    pieces = s.split(a)  # the two bars are not adjacent: two instances again
    assert len(pieces) == 2
    assert len(np.unique(s.ins[s.points_of(left)])) == 1
    assert s.ins[s.points_of(left)][0] != s.ins[s.points_of(right)][0]
    # A connected instance is cut in two across its long axis.
    halves = s.split(int(s.ins[s.points_of(left)][0]))
    assert len(halves) == 2
    assert len(np.unique(s.ins[s.points_of(left)])) == 2
    for _ in range(3):
        s.undo()
    assert set(np.unique(s.ins[s.points_of(right)])) == {b}


def test_set_parts_follows_names(scan):
    s = session(scan)
    s.assign([0], part=0)  # leg
    s.assign([1], part=1)  # seat
    s.set_parts(["seat", "back"])
    assert s.parts == ("seat", "back")
    assert (s.sem[s.points_of([1])] == 0).all()
    assert (s.sem[s.points_of([0])] == -1).all() and (s.ins[s.points_of([0])] == -1).all()
    s.undo()
    assert s.parts == ("leg", "seat") and (s.sem[s.points_of([0])] == 0).all()


def test_granularity_keeps_labels_and_undoes(scan):
    s = session(scan, reg=0.25)
    coarse = s.superpoints.count
    s.assign(np.unique(s.superpoints.labels), part=1)
    s.set_granularity(0.1)
    assert s.superpoints.count > coarse
    assert (s.sem == 1).all()
    s.undo()
    assert s.superpoints.count == coarse and s.reg == 0.25


def test_granularity_never_changes_a_label_even_of_a_part_a_coarse_cut_swallows(scan):
    s = session(scan, reg=0.1)
    s.assign(np.unique(s.superpoints.labels), part=1)  # everything "seat"
    small = int(s.superpoints.labels[5])
    wheel = s.assign([small], part=0)  # a small "leg" of one fine superpoint
    pts = s.points_of([small])
    sem, ins = s.sem.copy(), s.ins.copy()
    s.set_granularity(0.5)  # coarse: the small part lies inside one big superpoint
    big = s.superpoints.labels[pts[0]]
    assert len(s.points_of([big])) > 2 * len(pts)
    assert (s.sem == sem).all() and (s.ins == ins).all()  # labels are per point: nothing moved
    s.set_granularity(0.1)  # back: the small part is intact
    assert (s.sem[pts] == 0).all() and (s.ins[pts] == wheel).all() and (s.sem == sem).all()
    s.assign([s.superpoint_at(int(pts[0]))], part=0, instance=wheel)  # a plain click selects by the current cut
    assert (s.ins[pts] == wheel).all()


def test_the_next_instance_is_right_after_an_undo(scan):
    s = session(scan)
    a = s.assign([0], part=0)
    b = s.assign([1], part=0)
    assert s.next_instance(b) == b  # the active instance while it has points
    s.undo()
    s.undo()  # both gone: the active id 1 no longer exists
    nxt = s.next_instance(b)
    assert nxt == a == 0 and s.assign([2], part=0, instance=b) == nxt


def test_confirmed_mask_tells_edited_labels_from_proposed(scan, tmp_path):
    s = session(scan, tmp_path)
    sem = np.where(scan.xyz[:, 0] < 0, 0, 1).astype(np.int32)
    s.set_segmentation(Segmentation(sem, sem.copy(), np.array([0, 1], np.int32), np.ones(2, np.float32), ("leg", "seat")))
    assert not s.confirmed_mask().any()  # proposed, not confirmed
    s.assign([0], part=1)
    pts = s.points_of([0])
    mask = s.confirmed_mask()
    assert mask[pts].all() and mask.sum() == len(pts)
    s.flush()
    assert (session(scan, tmp_path).confirmed_mask() == mask).all()  # the autosave keeps it
    s.undo()
    assert not s.confirmed_mask().any()


def test_majority_labels():
    sp = np.array([0, 0, 0, 1, 1])
    sem = np.array([2, 2, -1, -1, 1])
    ins = np.array([5, 5, -1, -1, 7])
    new_sem, new_ins = majority_labels(sp, sem, ins)
    assert new_sem[:3].tolist() == [2, 2, 2] and new_ins[:3].tolist() == [5, 5, 5]
    assert len(set(zip(new_sem[3:].tolist(), new_ins[3:].tolist()))) == 1


def test_proposal_segmentation_and_compaction(scan):
    s = session(scan)
    sem = np.full(scan.n, -1, np.int32)
    ins = np.full(scan.n, -1, np.int32)
    sem[:20], ins[:20] = 1, 9
    sem[40:60], ins[40:60] = 0, 3
    seg = Segmentation(sem, ins, np.array([], np.int32), np.array([], np.float32), ("leg", "seat"))
    s.set_segmentation(seg)
    out = s.segmentation()
    assert out.instances == 2 and sorted(np.unique(out.ins).tolist()) == [-1, 0, 1]
    assert out.instance_part[out.ins[0]] == 1 and out.instance_part[out.ins[45]] == 0
    labeled = s.labeled_scan()
    assert labeled.parts == ("leg", "seat") and (labeled.sem == sem).all()


def test_autosave_restores_after_reload(scan, tmp_path):
    s = session(scan, tmp_path)
    s.assign([0, 1], part=1)
    s.set_granularity(0.1)
    s.flush()
    assert (tmp_path / "autosave" / "s.npz").exists()
    again = session(scan, tmp_path)  # built with reg 0.25; the autosave wins
    assert (again.sem == s.sem).all() and (again.ins == s.ins).all()
    assert again.reg == 0.1 and (again.superpoints.labels == s.superpoints.labels).all()
    assert again.parts == ("leg", "seat")


def test_autosave_of_another_scan_is_ignored(scan, tmp_path):
    s = session(scan, tmp_path)
    s.assign([0], part=0)
    s.flush()
    other = scan.subset(np.arange(100))
    fresh = EditSession(other, recut(other, 0.25), parts=("leg",), autosave_path=tmp_path / "autosave" / "s.npz", recut=recut)
    assert (fresh.sem == -1).all()


def test_concurrent_edits_are_serialized(scan):
    s = session(scan)
    ids = np.unique(s.superpoints.labels)[:8]

    def worker(sp):
        for _ in range(10):  # 8 threads x 20 edits stays under the undo cap
            s.assign([sp], part=0)
            s.erase([sp])

    threads = [threading.Thread(target=worker, args=(int(sp),)) for sp in ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert (s.sem == -1).all()
    while s.undo():
        pass
    assert (s.sem == -1).all() and (s.ins == -1).all()


def test_undo_depth_is_capped(scan):
    from app.editing import MAX_UNDO

    s = session(scan)
    for k in range(MAX_UNDO + 5):
        s.assign([k % 2], part=k % 2)
    steps = 0
    while s.undo():
        steps += 1
    assert steps == MAX_UNDO


def test_registry_shares_one_session_per_scan(scan):
    made = []

    def factory(key):
        made.append(key)
        return session(scan)

    reg = SessionRegistry(factory)
    results = []
    threads = [threading.Thread(target=lambda: results.append(reg.get("a"))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert made == ["a"] and all(r is results[0] for r in results)
    assert reg.get("b") is not results[0]


def test_listeners_see_every_change(scan):
    s = session(scan)
    seen = []
    s.on_change(lambda sess: seen.append(sess.version))
    s.assign([0], part=0)
    s.undo()
    s.redo()
    assert seen == [1, 2, 3]


def test_global_instances_numbers_pairs_in_sem_then_ins_order():
    """One id per labeled (sem, ins) pair, in the order of np.unique over the pairs (the row-wise
    unique it replaced), across the whole int32 range of instance ids; unlabeled points get -1."""
    from app.labels import global_instances

    rng = np.random.default_rng(0)
    sem = rng.integers(-1, 6, 5000).astype(np.int32)
    ins = rng.choice(np.array([-2**31, -5, -1, 0, 1, 2, 7, 2**31 - 1], np.int32), 5000)
    sem[:2] = [2**31 - 1, 0]
    got_sem, got = global_instances(sem, ins)
    labeled = sem >= 0
    _, want = np.unique(np.stack([sem[labeled], ins[labeled]], 1), axis=0, return_inverse=True)
    assert np.array_equal(got[labeled], want.ravel()) and (got[~labeled] == -1).all()
    assert np.array_equal(got_sem, np.where(labeled, sem, -1))
    none_sem, none_ins = global_instances(sem, None)  # no instances: one per part
    assert np.array_equal(none_ins[labeled], np.unique(sem[labeled], return_inverse=True)[1])
