"""The drawn subsample of a large scan and the background preparation of a scan."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from pipeline.demo import generate
from pipeline.draw import draw_set, recolor
from pipeline.preparation import Preparation
from pipeline.superpoints import compute_superpoints


def test_small_scans_draw_every_point():
    xyz = np.random.default_rng(0).random((500, 3)).astype(np.float32)
    d = draw_set(xyz, limit=1000)
    assert d.idx.tolist() == list(range(500)) and d.slot.tolist() == list(range(500))
    assert d.thinning == 1.0
    np.testing.assert_array_equal(d.xyz, xyz)


def test_large_scans_draw_a_fixed_subset_of_the_shown_points():
    xyz = np.random.default_rng(1).random((10000, 3)).astype(np.float32)
    shown = np.arange(2000, 10000)
    a, b = draw_set(xyz, limit=3000, shown=shown), draw_set(xyz, limit=3000, shown=shown)
    assert np.array_equal(a.idx, b.idx)  # the same scan draws the same points
    assert a.m == 3000 and a.n == 10000 and np.all(np.diff(a.idx) > 0) and a.idx.min() >= 2000
    assert np.array_equal(a.slot[a.idx], np.arange(3000))
    assert (a.slot >= 0).sum() == 3000
    np.testing.assert_array_equal(a.xyz, xyz[a.idx])
    np.testing.assert_allclose(a.sq_norms, (xyz[a.idx] ** 2).sum(1), rtol=1e-5)
    assert a.thinning == pytest.approx(np.sqrt(10000 / 3000))


def test_recolor_touches_only_the_drawn_changed_points():
    xyz = np.random.default_rng(2).random((1000, 3)).astype(np.float32)
    d = draw_set(xyz, limit=300)
    colors = np.zeros((d.m, 3), np.uint8)
    changed = np.arange(0, 1000, 2)  # every other scan point
    count = recolor(colors, d, changed, lambda pts: np.tile([255, 0, 0], (len(pts), 1)))
    red = (colors == [255, 0, 0]).all(axis=1)
    assert count == red.sum() == (d.idx % 2 == 0).sum()
    assert np.array_equal(red, d.idx % 2 == 0)


def test_preparation_reports_progress_and_matches_the_direct_computation():
    scan = generate("Chair", seed=2, points=3000)
    seen, lock = [], threading.Lock()

    def progress(fraction, text):
        with lock:
            seen.append((fraction, text))

    prep = Preparation(scan, progress=progress, size=64)
    sp = prep.superpoints(timeout=60)
    scene = prep.scene(timeout=60)
    assert prep.done and scene.superpoints is sp
    assert np.array_equal(sp.labels, compute_superpoints(scan).labels)
    assert scene.views.index.shape == (10, 64, 64)
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and seen[-1][1] == "ready"
    assert any("views" in t for _, t in seen)


def test_preparation_failure_is_handed_to_the_waiter(monkeypatch):
    import pipeline.apart as apart

    def broken(*a, **kw):
        raise ValueError("boom")

    monkeypatch.setattr(apart, "prepare_superpoints", broken)  # what Preparation calls for the cut
    prep = Preparation(generate("Chair", seed=0, points=500), size=32)
    with pytest.raises(ValueError, match="boom"):
        prep.superpoints(timeout=30)
    with pytest.raises(ValueError, match="boom"):
        prep.scene(timeout=30)
    assert prep.fraction == 1.0 and prep.text.startswith("failed")
