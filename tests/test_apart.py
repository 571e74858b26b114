"""Large scans' re-cuts run in a worker process (pipeline.apart): the same partition as in-thread."""

from __future__ import annotations

import numpy as np

from pipeline import apart
from pipeline.demo import generate
from pipeline.superpoints import compute_superpoints


def test_a_cut_in_the_worker_process_is_the_cut_in_this_one(monkeypatch):
    scan = generate("Chair", seed=0, points=3000)
    monkeypatch.setattr(apart, "APART_ABOVE", 1000)  # this small scan counts as large
    try:
        got = apart.superpoints_apart(scan, 0.1)
        assert apart.worker_peak_mb() is not None  # it ran in the worker
    finally:
        apart.shutdown()
    want = compute_superpoints(scan, reg=0.1)
    assert np.array_equal(got.labels, want.labels) and np.array_equal(got.edges, want.edges)
    assert apart.worker_peak_mb() is None  # shut down


def test_small_scans_cut_in_the_calling_thread():
    scan = generate("Kettle", seed=0, points=2000)
    got = apart.superpoints_apart(scan, 0.05)
    assert apart.worker_peak_mb() is None
    assert np.array_equal(got.labels, compute_superpoints(scan, reg=0.05).labels)


def test_a_first_cut_with_cut_pursuit_in_the_worker_is_the_in_process_one(monkeypatch):
    """The preparation's cut (pipeline.apart.prepare_superpoints): the whole-scan path and the
    voxel-sample path of a large scan give the in-process partition, and cut pursuit never ran here."""
    from pipeline import superpoints

    scan = generate("Table", seed=1, points=4000)
    whole, sampled = compute_superpoints(scan, reg=0.05), compute_superpoints(scan, reg=0.05, max_points=1500)
    here, real = [], superpoints.cut
    monkeypatch.setattr(superpoints, "cut", lambda xyz, *a: here.append(len(xyz)) or real(xyz, *a))
    monkeypatch.setattr(apart, "APART_ABOVE", 1000)  # this small scan counts as large
    try:
        got = apart.prepare_superpoints(scan, 0.05)
        got_sampled = compute_superpoints(scan, reg=0.05, max_points=1500, cut_with=apart.cut_apart)
    finally:
        apart.shutdown()
    assert here == []  # both cuts ran in the worker process (its module is not patched)
    for a, b in ((got, whole), (got_sampled, sampled)):
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.edges, b.edges)
    assert sampled.count != whole.count or not np.array_equal(sampled.labels, whole.labels)  # two paths


def test_a_preparation_of_a_large_scan_cuts_in_the_worker_and_reports_its_stages(monkeypatch):
    from pipeline import superpoints
    from pipeline.preparation import Preparation

    scan = generate("Chair", seed=2, points=3000)
    want = compute_superpoints(scan, reg=0.05)
    here, real = [], superpoints.cut
    monkeypatch.setattr(superpoints, "cut", lambda xyz, *a: here.append(len(xyz)) or real(xyz, *a))
    monkeypatch.setattr(apart, "APART_ABOVE", 1000)
    heard = []
    try:
        prep = Preparation(scan, progress=lambda f, t: heard.append((f, t)), views=False)
        assert prep.wait(120)
        got = prep.superpoints()
    finally:
        apart.shutdown()
    assert here == [] and np.array_equal(got.labels, want.labels) and np.array_equal(got.edges, want.edges)
    fractions = [f for f, _ in heard]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and heard[-1][1] == "ready"
    assert any(t.startswith("superpoints of") for _, t in heard)
