"""The AGILE3D-style annotator: where it clicks, what it counts, and the simulate JSON it feeds."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_simulate import _demo_args

from app import annotator
from app.commands import simulate
from app.editing import EditSession, global_instances
from pipeline.demo import generate
from pipeline.superpoints import compute_superpoints, knn_edges


@pytest.fixture(scope="module")
def chair():
    scan = generate("Chair", seed=0, points=3000)
    return scan, compute_superpoints(scan), knn_edges(scan.xyz, 10)


def test_the_click_goes_to_the_middle_of_the_largest_error_region():
    x = np.linspace(0, 1, 101)
    xyz = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1).astype(np.float32)
    edges = np.stack([np.arange(100), np.arange(1, 101)], 1)
    error = np.zeros(101, bool)
    error[10:20] = True  # small region
    error[40:81] = True  # the largest: its middle is point 60
    assert annotator.click_point(xyz, edges, error) == 60


def test_a_perfect_proposal_needs_no_clicks(chair):
    scan, sp, edges = chair
    sem, ins = global_instances(scan.sem, scan.ins)
    out = annotator.annotate_regions(EditSession(scan, sp, parts=scan.parts, labels=(sem, ins)), sem, ins, edges)
    assert out.clicks == 0 and all(v == 0 for v in out.noc[0.9]) and min(out.iou1) == 1.0


def test_from_nothing_region_clicks_label_every_instance(chair):
    scan, sp, edges = chair
    sem, ins = global_instances(scan.sem, scan.ins)
    session = EditSession(scan, sp, parts=scan.parts)
    out = annotator.annotate_regions(session, sem, ins, edges)
    count = int(ins.max()) + 1
    assert len(out.instance_clicks) == count and out.clicks == sum(out.instance_clicks)
    assert all(1 <= c <= annotator.MAX_CLICKS for c in out.instance_clicks)
    assert all(a <= b <= c for a, b, c in zip(out.noc[0.8], out.noc[0.85], out.noc[0.9]))
    assert min(out.final_iou) >= annotator.TARGET_IOU  # every instance reached 0.9
    labeled_sps = len(np.unique(sp.labels[ins >= 0]))
    assert out.clicks < labeled_sps  # fewer clicks than superpoints: a click selects a region
    assert session.confirmed_mask()[ins >= 0].mean() > 0.9


def test_simulate_reports_per_instance_numbers_with_and_without_the_store(tmp_path):
    out = tmp_path / "sim.json"
    args = _demo_args(tmp_path, "--category", "Kettle", "--detector", "simulated", "--json", str(out))
    assert args.annotator == "region" and simulate.run(args) == 0
    result = json.loads(out.read_text())
    rows = result["shapes"]
    for r in rows:  # today's fields, plus the per-instance ones
        assert {"id", "stored", "clicks", "instances", "start_miou", "scratch_clicks", "order"} <= set(r)
        assert len(r["instance_noc90"]) == len(r["scratch_instance_iou1"]) == r["instances"]
    first = result["per_instance"][0]
    assert first["stored"] == "0" and first["instances"] == rows[0]["instances"]
    assert first["clicks_per_instance"] == pytest.approx(rows[0]["clicks"] / rows[0]["instances"], abs=1e-3)
    assert 0 <= first["iou1"] <= 1 and first["noc80"] <= first["noc90"] <= annotator.MAX_CLICKS


def test_a_proposed_instance_that_matches_nothing_goes_in_one_remove_click(chair):
    scan, sp, edges = chair
    sem, ins = global_instances(scan.sem, scan.ins)
    session = EditSession(scan, sp, parts=scan.parts, labels=(sem, ins))  # the proposal: every part right ...
    back = sem == scan.parts.index("back")
    gt_sem, gt_ins = global_instances(np.where(back, -1, scan.sem), np.where(back, -1, scan.ins))  # ... but no back
    out = annotator.annotate_regions(session, gt_sem, gt_ins, edges)
    assert out.clicks == 1 and sum(out.instance_clicks) == 0  # one Remove click, no instance touched
    assert (session.ins[back] == -1).all() and (session.ins[~back] >= 0).all()


def test_a_mostly_wrong_proposed_instance_is_not_continued(chair):
    scan, sp, edges = chair
    sem, ins = global_instances(scan.sem, scan.ins)
    back = np.flatnonzero(sem == scan.parts.index("back"))
    proposed = ins.copy()
    wrong = back[scan.xyz[back, 1] > np.quantile(scan.xyz[back, 1], 0.3)]  # 70% of the back left unlabeled
    proposed[wrong] = -1
    session = EditSession(scan, sp, parts=scan.parts, labels=(np.where(proposed >= 0, sem, -1), proposed))
    old = int(proposed[back[0]] if proposed[back[0]] >= 0 else proposed[back][proposed[back] >= 0][0])
    assert annotator.FRESH_BELOW > 0.3
    out = annotator.annotate_regions(session, sem, ins, edges)
    now = np.bincount(session.ins[back][session.ins[back] >= 0]).argmax()
    assert now != old  # a new instance, not the proposal's
    assert min(out.final_iou) >= annotator.TARGET_IOU
