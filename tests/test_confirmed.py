"""Learning from what the user confirmed: the store keeps a per-point mask, tuning weighs it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.demo import generate
from pipeline.detectors import prototype
from pipeline.errors import ScanError
from pipeline.store import Store, StoredScan
from pipeline.superpoints import compute_superpoints


@pytest.fixture
def store(tmp_path):
    with Store(tmp_path) as s:
        yield s


def test_push_keeps_the_confirmed_mask_and_none_means_all(store):
    scan = generate("Kettle", seed=0, points=2000)
    mask = np.zeros(scan.n, bool)
    mask[: scan.n // 3] = True
    first = store.push(scan, "Kettle", source="a", confirmed=mask)
    second = store.push(scan, "Kettle", source="b")
    loaded = store.load_shape(first)
    assert isinstance(loaded, StoredScan)
    np.testing.assert_array_equal(loaded.confirmed, mask)
    assert store.load_shape(second).confirmed is None
    with pytest.raises(ScanError, match="confirmed mask"):
        store.push(scan, "Kettle", source="c", confirmed=np.ones(5, bool))
    with pytest.raises(ScanError, match="confirmed mask"):
        store.push(scan, "Kettle", source="c", confirmed=np.ones(scan.n, np.int8))


def test_unconfirmed_other_is_not_taught_and_unconfirmed_parts_weigh_less():
    shape = generate("Chair", seed=1, points=4000)
    sp = compute_superpoints(shape)
    parts = list(shape.parts)
    _, y_all, w_all, *_ = prototype.shape_samples(shape, sp, parts)
    mask = np.zeros(shape.n, bool)
    mask[shape.sem == parts.index("seat")] = True  # the user confirmed only the seat
    _, y, w, *_ = prototype.shape_samples(StoredScan(**{**shape.__dict__}, confirmed=mask), sp, parts)
    np.testing.assert_array_equal(y, y_all)
    sure = np.tile(prototype.confirmed_superpoints(replace(shape), sp), 2)
    assert sure.all()  # a scan without a mask: everything confirmed
    seat = y == parts.index("seat") + 1
    np.testing.assert_allclose(w[seat], w_all[seat])
    other = y == 0
    assert (w[other] == 0).all() and (w_all[other] > 0).all()
    rest = ~seat & ~other
    np.testing.assert_allclose(w[rest], prototype.UNCONFIRMED * w_all[rest], rtol=1e-5)
    # tuning still works on such a shape and its cache key sees the mask
    detector = prototype.PrototypeDetector(epochs=30)
    prompt = detector.tune([StoredScan(**{**shape.__dict__}, confirmed=mask)], parts)
    assert "w0" in prompt.tensors
