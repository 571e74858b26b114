"""The prototype's sparse model (issue 11, `PrototypeDetector.sparse`): fitted beside the first on
the stored shapes as 10k-point scans are cut, it labels scans under DENSE_POINTS points only;
the first model, and so every dense scan's labels, stay bit for bit as without it."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.detectors.prototype as P
from pipeline.detectors import load_detector
from pipeline.superpoints import DENSE_POINTS, compute_superpoints


@pytest.fixture(scope="module")
def tuned():
    from pipeline.demo import generate

    train = [generate("Kettle", seed=0, points=DENSE_POINTS)]
    parts = list(train[0].parts)
    plain = P.PrototypeDetector(epochs=30, sparse=0).tune(train, parts)
    both = P.PrototypeDetector(epochs=30, sparse=1).tune(train, parts)
    return plain, both, generate("Kettle", seed=5, points=DENSE_POINTS), parts


def test_the_first_model_is_the_same_with_a_sparse_model_beside_it(tuned):
    plain, both, _, _ = tuned
    extra = sorted(set(both.tensors) - set(plain.tensors))
    assert extra and all(k.startswith(P.SPARSE_PREFIX) for k in extra)
    assert {"sparse_w0", "sparse_mean", "sparse_knn_x"} <= set(extra)
    for k, v in plain.tensors.items():
        assert v.dtype == both.tensors[k].dtype and v.tobytes() == both.tensors[k].tobytes(), k
    assert both.meta["gbm"] == plain.meta["gbm"] and not any(k.startswith(P.SPARSE_PREFIX) for k in both.meta)  # one LightGBM
    assert not np.array_equal(both.tensors["sparse_w0"], both.tensors["w0"])


def test_a_dense_scan_never_sees_the_sparse_model(tuned):
    plain, both, scan, parts = tuned
    assert P.for_scan(both, scan) is both
    sp = compute_superpoints(scan)
    for a, b in zip(P.predict(plain, scan, sp, parts), P.predict(both, scan, sp, parts)):
        assert a.tobytes() == b.tobytes()


def test_a_sparse_scan_is_labeled_with_the_sparse_model_too(tuned):
    plain, both, scan, parts = tuned
    sparse = scan.subset(np.sort(np.random.default_rng(0).choice(scan.n, 10_000, replace=False)))
    assert P.for_scan(plain, sparse) is plain  # no sparse model: the first alone
    view = P.for_scan(both, sparse)
    assert view is not both and view.tensors["w0"] is both.tensors["sparse_w0"] and view.tensors["knn_x"] is both.tensors["sparse_knn_x"]
    assert view.meta["gbm"] == both.meta["gbm"]  # the first model's LightGBM labels sparse scans too
    assert view.tensors["orient_x"] is both.tensors["orient_x"]  # orientation stays the first model's
    sp = compute_superpoints(sparse)
    alone = P.predict(plain, sparse, sp, parts)
    mixed = P.predict(both, sparse, sp, parts)
    assert not np.array_equal(alone[1], mixed[1])  # its probabilities move the confidences
    assert np.array_equal(alone[2], mixed[2])  # on the same descriptors


def test_the_option_is_read_from_the_spec():
    assert load_detector("prototype:sparse=0").sparse == 0 and load_detector("prototype").sparse == 1  # on by default


def test_the_sparse_model_fits_on_a_bounded_sample_of_its_rows(monkeypatch):
    from pipeline.demo import generate

    train = [generate("Kettle", seed=0, points=DENSE_POINTS)]
    monkeypatch.setattr(P, "SPARSE_ROWS", 40)
    both = P.PrototypeDetector(epochs=5, sparse=1).tune(train, list(train[0].parts))
    assert 0 < len(both.tensors["sparse_knn_x"]) <= 40 < len(both.tensors["knn_x"])
