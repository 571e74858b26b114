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
