"""The canonical frame: the prototype detector finds how a scan lies (z-up, any rotation) from its stored shapes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.canonical import CUBE, angle_between, rotations24
from pipeline.demo import generate
from pipeline.detectors.prototype import PrototypeDetector, classify, orient, scan_frames
from pipeline.features import features, moments
from pipeline.orientation import manhattan_frames
from pipeline.superpoints import compute_superpoints
from tests.copies import Z_UP, copy_arrays, random_rotation

POINTS = 5000


def rotated(scan, rot):
    return replace(scan, xyz=(scan.xyz @ rot.T).astype(np.float32), normal=(scan.normal @ rot.T).astype(np.float32))


def tuned_on_three(category: str, test_seed: int):
    """(prompt tuned on demo seeds 0-2 of `category`, the test scan of `test_seed`, its superpoints)."""
    train = [generate(category, seed=s, points=POINTS) for s in (0, 1, 2)]
    prompt = PrototypeDetector(epochs=150, augment=0).tune(train, train[0].parts)
    test = generate(category, seed=test_seed, points=POINTS)
    return prompt, test, compute_superpoints(test)


@pytest.fixture(scope="module")
def kettles():
    return tuned_on_three("Kettle", test_seed=5)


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


@pytest.fixture(scope="module")
def cabinets():
    return tuned_on_three("StorageFurniture", test_seed=6)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_the_manhattan_frame_of_a_rotated_cabinet_is_exact_without_normals(cabinets, seed):
    _, test, sp = cabinets
    rot = random_rotation(seed)
    moved = replace(rotated(test, rot), normal=np.zeros_like(test.normal))  # the frame needs no normals
    frames = scan_frames(moments(moved, sp))
    # one frame F lines the faces up with the axes: F @ rot is one of the 24 axis rotations
    error = min(angle_between(c, f @ rot) for f in frames for c in CUBE)
    assert error < 3, f"the best frame is {error:.1f} degrees off the cabinet's axes"


def test_manhattan_frames_of_axis_aligned_faces():
    rng = np.random.default_rng(0)
    rot = random_rotation(7)
    normals = np.eye(3)[rng.integers(0, 3, 300)] * rng.choice([-1.0, 1.0], (300, 1)) + rng.normal(0, 0.05, (300, 3))
    frame = manhattan_frames(normals @ rot.T, np.ones(300))[0]
    assert min(angle_between(c, frame @ rot) for c in CUBE) < 2


@pytest.mark.parametrize("seed", [3, 4])
def test_a_rotated_cabinet_is_turned_back_upright_and_front_first(cabinets, seed):
    prompt, test, sp = cabinets
    rot = random_rotation(seed)
    found, _ = orient(prompt.tensors, moments(rotated(test, rot), sp))
    assert angle_between(np.eye(3), found @ rot) < 5  # up and front both recovered


def test_facing_shares_turn_with_the_scan(kettles):
    from pipeline.detectors.prototype import facing

    _, test, sp = kettles
    m = moments(test, sp)
    upright, upside_down = facing(m, np.eye(3)), facing(m, np.diag([1.0, -1.0, -1.0]))
    assert 0 < upright.sum() <= 1
    assert upright[2] == pytest.approx(upside_down[3]) and upright[3] == pytest.approx(upside_down[2])  # +y and -y swap
