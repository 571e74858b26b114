"""Region clicks on a large scan: the graph and levels live on the superpoints' voxel sample, and
every point follows its sample (issue 14: 2M points in 3 GB). Hand-made two boxes, the sampling
threshold lowered so the small scene counts as large."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import region as rg
from pipeline import region_graph
from pipeline.superpoints import compute_superpoints, voxel_sample
from tests.test_region import iou, seed_of, superpoints_of, two_boxes


@pytest.fixture(scope="module")
def big():
    scan, box, patch = two_boxes()
    limit = scan.n // 3
    return scan, box, patch, limit


def test_a_small_scan_keeps_the_whole_point_graph():
    scan, _, _ = two_boxes()
    graph = rg.point_graph(scan)
    assert scan.n <= region_graph.SAMPLE_ABOVE and graph.sample is None and graph.n == scan.n


def test_the_graph_of_a_large_scan_is_its_voxel_sample_and_every_point_has_a_node(big):
    scan, _, _, limit = big
    graph = rg.point_graph(scan, max_points=limit)
    grid = voxel_sample(scan.xyz, limit)
    assert np.array_equal(graph.sample, grid.idx) and graph.n == grid.idx.size <= limit
    assert graph.node_of.shape == (scan.n,) and graph.node_of.min() == 0 and graph.node_of.max() == graph.n - 1
    assert np.array_equal(graph.node_of[graph.sample], np.arange(graph.n))  # a sampled point is its own node


def test_a_click_on_a_large_scan_selects_the_box_on_every_point(big, monkeypatch):
    scan, box, patch, limit = big
    monkeypatch.setattr(region_graph, "SAMPLE_ABOVE", limit)
    graph = rg.point_graph(scan)
    levels = [rg.level(graph, superpoints_of(scan, patch))]
    for b in (0, 1):
        seed = seed_of(scan, (box == b) & (patch % 100 // 4 == 5))
        got, _ = rg.region(graph, levels, seed)
        assert got.shape == (scan.n,)
        assert np.array_equal(got, got[graph.sample][levels[0].node])  # each point takes its node's side
        assert iou(got, box == b) > 0.95, (b, iou(got, box == b))
    # a Ctrl-click removes the other box from a proposal that merged both
    seed = seed_of(scan, (box == 0) & (patch // 4 == 5))
    first, price = rg.region(graph, levels, seed, base=np.ones(scan.n, bool))
    neg = seed_of(scan, (box == 1) & (patch % 100 // 4 == 5))
    removed = rg.negative_region(graph, levels, neg, seed)
    assert removed.shape == (scan.n,)
    second = rg.region(graph, levels, seed, neg, base=np.ones(scan.n, bool), price=price, removed=removed)[0]
    assert iou(second, box == 0) > 0.95


def test_every_point_follows_a_node_of_its_own_superpoint(big, monkeypatch):
    scan, box, patch, limit = big
    monkeypatch.setattr(region_graph, "SAMPLE_ABOVE", limit)
    graph = rg.point_graph(scan)
    sp = compute_superpoints(scan, reg=0.05, max_points=limit)  # points assigned by fit, not by voxel
    lv = rg.level(graph, sp)
    own = sp.labels[graph.sample[lv.node]] == sp.labels
    voxel = sp.labels[graph.sample[graph.node_of]] == sp.labels
    assert own.mean() > 0.999 and own.sum() >= voxel.sum()
    seed = seed_of(scan, (box == 1) & (patch % 100 // 4 == 5))
    got = rg.region(graph, [lv], seed)[0]
    assert np.array_equal(got, got[graph.sample][lv.node])
    assert iou(got, box == 1) > 0.95


def test_bench_region_rows_agree_where_both_graphs_are_one(tmp_path):
    """`partslip bench region` at or under SAMPLE_ABOVE points: the full and the sampled graph are
    the same code path, so every row must agree (clicks and IoUs)."""
    import json

    from app.cli import main

    out = tmp_path / "region.json"
    assert main(["bench", "region", "--points", "2000", "--shapes", "1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    full, sampled = (next(r for r in rows if r["graph"] == g) for g in ("full", "sampled"))
    assert {k: full[k] for k in ("clicks", "iou1", "final_iou")} == {k: sampled[k] for k in ("clicks", "iou1", "final_iou")}
