"""The simulated annotator: matching, the click loop, and the command on a tiny demo set."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from app.commands import simulate
from app.commands.simulate_report import trend
from app.editing import EditSession, global_instances
from pipeline.demo import generate, write_demo_project
from pipeline.errors import ScanError
from pipeline.superpoints import compute_superpoints


def test_match_instances_is_one_to_one_by_overlap():
    gt = np.array([0, 0, 0, 1, 1, 1, -1])
    sem = np.array([2, 2, 2, 2, 2, 2, -1])
    pred = np.array([5, 5, 5, 5, 5, 7, -1])  # instance 5 covers GT 0 and most of GT 1
    match, ious = simulate.match_instances(gt, pred, sem, sem)
    assert match.tolist() == [5, 7]
    assert ious[0] == pytest.approx(3 / 5) and ious[1] == pytest.approx(1 / 3)


@pytest.fixture(scope="module")
def kettle():
    scan = generate("Kettle", seed=1, points=3000)
    return scan, compute_superpoints(scan, dense_points=0)  # cut as a dense scan: coarse enough that the slider is needed


def test_a_perfect_proposal_needs_no_clicks(kettle):
    scan, sp = kettle
    sem, ins = global_instances(scan.sem, scan.ins)
    session = EditSession(scan, sp, parts=scan.parts, labels=(sem, ins))
    assert simulate.annotate(session, sem, ins) == 0


def test_from_nothing_the_clicks_reach_the_target_where_superpoints_allow(kettle):
    scan, sp = kettle
    sem, ins = global_instances(scan.sem, scan.ins)
    session = EditSession(scan, sp, parts=scan.parts)
    clicks = simulate.annotate(session, sem, ins)
    _, ious = simulate.match_instances(ins, session.ins, session.sem, sem)
    assert 0 < clicks < simulate.MAX_CLICKS
    # At 3000 points some part borders fall inside superpoints even at the finest granularity:
    # the annotator stops there instead of clicking on to the cap.
    assert (ious >= simulate.TARGET_IOU).mean() >= 0.6 and ious.mean() > 0.8
    assert session.reg < 0.05  # it moved the granularity slider when superpoints were too coarse


def _demo_args(tmp_path, *extra: str) -> argparse.Namespace:
    """`partslip simulate` arguments over a fresh tiny demo project, plus `extra`."""
    write_demo_project(tmp_path / "demo", points=3000)
    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    return parser.parse_args(["--data", str(tmp_path / "demo" / "scans"), *extra])


def test_the_command_writes_its_json(tmp_path):
    out = tmp_path / "sim.json"
    args = _demo_args(tmp_path, "--category", "Kettle", "--detector", "simulated", "--json", str(out))
    assert simulate.run(args) == 0
    result = json.loads(out.read_text())
    assert result["category"] == "Kettle" and result["detector"] == "simulated"
    assert [s["id"] for s in result["shapes"]] == ["Kettle_0", "Kettle_1"]
    assert all(0 <= s["clicks"] <= simulate.MAX_CLICKS and s["instances"] >= 3 for s in result["shapes"])
    assert result["mean_clicks"] == pytest.approx(np.mean([s["clicks"] for s in result["shapes"]]), abs=0.01)
    assert all(0 <= s["scratch_clicks"] <= simulate.MAX_CLICKS for s in result["shapes"])
    assert result["mean_scratch_clicks"] == pytest.approx(np.mean([s["scratch_clicks"] for s in result["shapes"]]), abs=0.01)


def test_a_proposal_worse_than_nothing_is_undone_first(kettle):
    scan, sp = kettle
    sem, ins = global_instances(scan.sem, scan.ins)
    scratch = EditSession(scan, sp, parts=scan.parts)
    from_scratch = simulate.annotate(scratch, sem, ins)
    session = EditSession(scan, sp, parts=scan.parts)
    session.assign(np.arange(sp.count), part=0)  # the whole kettle as one lid: worse than nothing
    assert simulate.annotate(session, sem, ins) == from_scratch + 1


def test_two_gt_instances_in_one_proposed_instance_are_split():
    scan = generate("Table", seed=1, points=3000)
    sp = compute_superpoints(scan, dense_points=0)  # as a dense scan, like the kettle above: the split below needs its coarser pieces
    sem, ins = global_instances(scan.sem, scan.ins)
    session = EditSession(scan, sp, parts=scan.parts, labels=(sem, ins))
    legs = np.unique(ins[sem == scan.parts.index("leg")])
    session.merge(int(legs[0]), int(legs[1]))  # two legs (apart from each other) proposed as one
    _, before = simulate.match_instances(ins, session.ins, session.sem, sem)
    assert before.min() < simulate.TARGET_IOU
    assert simulate.annotate(session, sem, ins) == 1  # one split, not a click per superpoint
    _, after = simulate.match_instances(ins, session.ins, session.sem, sem)
    assert after.min() >= simulate.TARGET_IOU


def test_orders_average_the_clicks_by_store_size(tmp_path):
    out = tmp_path / "sim.json"
    args = _demo_args(tmp_path, "--category", "Chair", "--detector", "simulated", "--orders", "3", "--json", str(out))
    assert simulate.run(args) == 0
    result = json.loads(out.read_text())
    rows = result["shapes"]
    shapes = {r["id"] for r in rows}
    assert result["orders"] == 3 and len(rows) == 3 * len(shapes) and len(shapes) >= 2
    for k in range(3):  # every order labels every shape once, into an empty store
        mine = [r for r in rows if r["order"] == k]
        assert sorted(r["id"] for r in mine) == sorted(shapes) and [r["stored"] for r in mine] == list(range(len(shapes)))
    for shape in shapes:  # from-nothing clicks do not depend on the order
        assert len({r["scratch_clicks"] for r in rows if r["id"] == shape}) == 1
    buckets = result["by_store_size"]
    assert sum(b["labelings"] for b in buckets) == len(rows)
    first = [r for r in rows if r["stored"] == 0]
    assert buckets[0]["stored"] == "0" and buckets[0]["clicks"] == pytest.approx(np.mean([r["clicks"] for r in first]), abs=0.01)
    assert result["trend"] is None or result["trend"]["shapes"] == len(shapes)


def test_zero_orders_is_a_clear_error(tmp_path):
    args = _demo_args(tmp_path, "--category", "Chair", "--orders", "0")
    with pytest.raises(ScanError, match="--orders 0"):
        simulate.run(args)


def test_a_proposed_piece_of_an_instance_is_merged_in_one_click():
    scan = generate("Table", seed=1, points=3000)
    sp = compute_superpoints(scan)
    sem, ins = global_instances(scan.sem, scan.ins)
    whole = simulate.annotate(EditSession(scan, sp, parts=scan.parts, labels=(sem, ins)), sem, ins)
    session = EditSession(scan, sp, parts=scan.parts, labels=(sem, ins))
    top = int(np.bincount(ins[sem == scan.parts.index("tabletop")]).argmax())
    sps = [s for s in np.unique(sp.labels[ins == top]) if (ins[sp.labels == s] == top).all()]  # wholly top
    assert len(sps) >= 6
    session.assign(sps[: len(sps) // 2], part=int(scan.parts.index("tabletop")))  # half the top as a new instance
    assert simulate.match_instances(ins, session.ins, session.sem, sem)[1].min() < simulate.TARGET_IOU
    assert simulate.annotate(session, sem, ins) == whole + 1  # one merge, not a click per superpoint
    _, after = simulate.match_instances(ins, session.ins, session.sem, sem)
    assert after.min() >= simulate.TARGET_IOU


def test_trend_is_the_within_shape_slope_per_doubling_of_the_store():
    rows = []
    for shape, base in (("easy", 20), ("hard", 120)):  # shapes differ far more than store sizes do
        for stored in (1, 3, 7):
            clicks = base - 5 * np.log2(1 + stored)  # 5 clicks fewer each time the store doubles
            rows.append({"id": shape, "stored": stored, "clicks": clicks + (1 if shape == "easy" and stored == 3 else 0), "scratch_clicks": base})
    rows.append({"id": "easy", "stored": 0, "clicks": 500, "scratch_clicks": 20})  # no prompt yet: left out
    t = trend(rows)
    assert t["clicks_per_doubling"] == pytest.approx(-5, abs=0.3) and 0 < t["se"] < 1
    assert t["labelings"] == 6 and t["shapes"] == 2
    # each shape seen at one store size only (one order): no within-shape slope
    assert trend([{"id": "a", "stored": 1, "clicks": 3, "scratch_clicks": 5}, {"id": "b", "stored": 2, "clicks": 1, "scratch_clicks": 5}]) is None


def test_store_size_buckets_double_and_name_their_range():
    from app.commands.simulate_report import bucket_start, by_store_size

    assert [bucket_start(k) for k in (0, 1, 2, 3, 4, 7, 8, 15, 16, 31, 32)] == [0, 1, 2, 2, 4, 4, 8, 8, 16, 16, 32]
    rows = [{"stored": k, "clicks": 10 - k, "scratch_clicks": 10, "start_miou": 0.0} for k in range(13)]
    buckets = by_store_size(rows)
    assert [b["stored"] for b in buckets] == ["0", "1", "2-3", "4-7", "8-12"]  # the last one ends at the largest store
    assert [b["labelings"] for b in buckets] == [1, 1, 2, 4, 5]
    assert buckets[3]["clicks"] == pytest.approx(10 - 5.5)
