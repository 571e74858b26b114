"""Label transfer on sparse scans past the few-shot stores (pipeline.ensemble.SPARSE_TRANSFER,
pipeline.transfer.leave_one_out): trusted per class by how well it labels the stored shapes."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.ensemble as ensemble
import pipeline.superpoints as superpoints
from pipeline.demo import generate
from pipeline.detectors.prototype import PrototypeDetector
from pipeline.superpoints import Superpoints
from pipeline.transfer import as_tensors, leave_one_out, references


def _box(seed: int, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """A unit box's points: class 1 on the top slab (every shape), class 2 a blob at a random place
    of the lower part (nowhere in particular: the other shapes cannot say where), the rest other."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (n, 3))
    cls = np.where(xyz[:, 1] > 0.6, 1, 0)
    centre = np.r_[rng.uniform(-0.6, 0.6), rng.uniform(-0.8, 0.2), rng.uniform(-0.6, 0.6)]
    cls[(np.linalg.norm(xyz - centre, axis=1) < 0.3) & (cls == 0)] = 2
    return xyz, cls


def test_leave_one_out_trusts_a_class_in_a_fixed_place_and_not_one_anywhere():
    trust = leave_one_out(references([(p, c, np.zeros(len(c), np.int64)) for p, c in (_box(s) for s in range(5))]), 3)
    assert trust[1] > 0.8, trust
    assert trust[2] < 0.3, trust
    assert trust[0] > trust[2]
    assert np.all(leave_one_out(references([(*_box(0), np.zeros(3000, np.int64))]), 3) == 0)  # one shape: nothing to label it from


def _scan_case(n: int):
    """A sparse-size scan of one box, each point its own superpoint, with the members' guess
    (class 2 everywhere on the top slab: wrong) and references from the other boxes."""
    xyz, cls = _box(11, n)
    refs = as_tensors(references([(p, c, np.zeros(len(c), np.int64)) for p, c in (_box(s) for s in range(5))]))
    sp = Superpoints(labels=np.arange(n, dtype=np.int32), edges=np.zeros((0, 2), np.int32))
    probs = np.tile([0.1, 0.35, 0.55], (n, 1))
    probs[cls == 0] = [0.8, 0.1, 0.1]
    return xyz, cls, sp, probs, refs


def test_sparse_scans_take_the_transfer_where_the_members_predict_a_trusted_class(monkeypatch):
    monkeypatch.setattr(ensemble, "SPARSE_TRANSFER", 0.6)
    xyz, cls, sp, probs, refs = _scan_case(4000)
    trusted = {**refs, "transfer_sparse": np.ones(1, np.int8), "transfer_trust": np.array([0.9, 0.9, 0.0], np.float32)}
    out = ensemble.blend(trusted, probs, xyz, xyz, sp)
    top = cls == 1
    # the members' class 2 is not trusted to the transfer: those superpoints keep the members' labels
    assert np.array_equal(out[top], probs[top])
    # trust the class the members predict on the top slab: the transfer turns it into class 1
    flipped = {**trusted, "transfer_trust": np.array([0.9, 0.0, 0.9], np.float32)}
    out = ensemble.blend(flipped, probs, xyz, xyz, sp)
    assert (out[top].argmax(axis=1) == 1).mean() > 0.9
    assert np.array_equal(out[~top & (cls == 0)].argmax(axis=1), probs[~top & (cls == 0)].argmax(axis=1))
    # a dense scan takes them too (DENSE_TRANSFER) ...
    monkeypatch.setattr(superpoints, "is_sparse", lambda n, dense_points=0: False)
    monkeypatch.setattr(ensemble, "DENSE_TRANSFER", True)
    assert (ensemble.blend(flipped, probs, xyz, xyz, sp)[top].argmax(axis=1) == 1).mean() > 0.9
    # ... and without it never sees the references of a store past TRANSFER_SHAPES shapes ...
    monkeypatch.setattr(ensemble, "DENSE_TRANSFER", False)
    assert ensemble.blend(flipped, probs, xyz, xyz, sp) is probs
    # ... unless its normals were estimated (the transfer reads no normals)
    assert (ensemble.blend(flipped, probs, xyz, xyz, sp, estimated=True)[top].argmax(axis=1) == 1).mean() > 0.9


def test_tuning_past_the_few_shot_stores_keeps_references_and_their_trust(monkeypatch):
    shapes = [generate("Chair", seed=s, points=2500) for s in range(3)]
    parts = list(shapes[0].parts)
    prompt = PrototypeDetector(epochs=20).tune(shapes, parts)
    t = prompt.tensors
    assert ensemble.SPARSE_TRANSFER > 0 and ensemble.TRANSFER_SHAPES < 3
    assert "transfer_sparse" in t
    assert t["transfer_start"].size - 1 == min(3, ensemble.SPARSE_TRANSFER_SHAPES)
    assert t["transfer_trust"].shape == (len(parts) + 1,) and t["transfer_trust"].max() > 0.5
    monkeypatch.setattr(ensemble, "SPARSE_TRANSFER", 0.0)
    off = PrototypeDetector(epochs=20).tune(shapes, parts).tensors
    assert "transfer_xyz" not in off and "transfer_trust" not in off


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-q"]))
