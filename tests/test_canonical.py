"""The canonical frame: the prototype detector finds how a scan lies (z-up, any rotation) from its stored shapes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.canonical import CUBE, rotations24
from pipeline.demo import generate
from pipeline.detectors.prototype import PrototypeDetector, classify, orient
from pipeline.features import features, moments
from pipeline.superpoints import compute_superpoints
from tests.copies import Z_UP, copy_arrays, random_rotation

POINTS = 5000


def rotated(scan, rot):
    return replace(scan, xyz=(scan.xyz @ rot.T).astype(np.float32), normal=(scan.normal @ rot.T).astype(np.float32))


@pytest.fixture(scope="module")
def kettles():
    train = [generate("Kettle", seed=s, points=POINTS) for s in (0, 1, 2)]
    prompt = PrototypeDetector(epochs=150).tune(train, train[0].parts)
    test = generate("Kettle", seed=5, points=POINTS)
    return prompt, test, compute_superpoints(test)


def test_the_24_axis_rotations_are_distinct_and_proper():
    r = rotations24()
    assert r.shape == (24, 3, 3) and np.allclose(np.linalg.det(r), 1)
    assert np.allclose(np.einsum("cij,ckj->cik", r, r), np.eye(3))
    assert len({tuple(m.round().astype(int).ravel()) for m in r}) == 24
    assert any(np.allclose(m, Z_UP.T) for m in CUBE)  # the z-up export is undone by one of them


def test_features_under_a_rotation_equal_features_of_the_rotated_scan(kettles):
    _, test, sp = kettles
    rot = random_rotation(3)
    moved = rotated(test, rot)
    np.testing.assert_allclose(features(moments(moved, sp), rot.T), features(moments(test, sp)), atol=2e-3)


@pytest.mark.parametrize("name", ["upright", "z-up", "upside down", "random 1", "random 2"])
def test_known_rotations_are_recovered(kettles, name):
    prompt, test, sp = kettles
    rot = {
        "upright": np.eye(3), "z-up": Z_UP, "upside down": np.diag([1.0, -1.0, -1.0]),
        "random 1": random_rotation(11), "random 2": random_rotation(12),
    }[name]
    found, _ = orient(prompt.tensors, moments(rotated(test, rot), sp))
    back = found @ rot  # identity when the scan was brought back upright
    up_error = np.degrees(np.arccos(np.clip(back[1, 1], -1, 1)))
    assert up_error < 20, f"{name}: the up axis is off by {up_error:.0f} degrees"
    if name == "upright":
        np.testing.assert_allclose(found, np.eye(3))  # a canonical scan keeps its frame


def test_labels_hold_up_on_a_z_up_copy(kettles):
    prompt, test, sp = kettles
    arrays = copy_arrays({"xyz": test.xyz, "rgb": test.rgb, "normal": test.normal, "sem": test.sem, "ins": test.ins}, "zup")
    copy = replace(test, xyz=arrays["xyz"], normal=arrays["normal"])
    labeled = test.sem >= 0
    upright = classify(prompt, test, sp, test.parts)[0][sp.labels]
    lying = classify(prompt, copy, sp, test.parts)[0][sp.labels]
    a, b = (upright[labeled] == test.sem[labeled]).mean(), (lying[labeled] == test.sem[labeled]).mean()
    assert b > a - 0.05, f"z-up: {b:.2f} of labeled points right against {a:.2f} upright"
