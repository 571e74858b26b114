"""What Propose hands the user: only the instances the detector is sure of (pipeline.confidence)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import confidence, scene as scene_mod
from pipeline.detectors.base import Prompt
from pipeline.detectors.prototype import PrototypeDetector
from pipeline.detectors.simulated import SimulatedDetector, SimulatedSettings
from pipeline.errors import DetectorError
from pipeline.segmentation import Segmentation


def _seg(scores) -> Segmentation:
    ins = np.array([0, 0, 1, 1, 1, -1, 2, 2], np.int32)
    sem = np.array([0, 0, 1, 1, 1, -1, 0, 0], np.int32)
    return Segmentation(sem, ins, np.array([0, 1, 0], np.int32), np.array(scores, np.float32), ("door", "handle"))


def test_unsure_instances_are_left_unlabeled_and_the_rest_renumbered():
    got = confidence.sure_instances(_seg([0.9, 0.5, 0.75]), least=0.7)
    assert got.ins.tolist() == [0, 0, -1, -1, -1, -1, 1, 1]
    assert got.sem.tolist() == [0, 0, -1, -1, -1, -1, 0, 0]
    assert got.instance_part.tolist() == [0, 0] and got.instance_score.tolist() == pytest.approx([0.9, 0.75])
    assert confidence.sure_instances(_seg([0.1, 0.2, 0.3]), least=0.7).ins.max() == -1


def _prompt(shapes: int) -> Prompt:
    return Prompt(tensors={}, meta={"shapes": [f"shape{k}" for k in range(shapes)]})


def test_a_prototype_prompt_under_first_stored_shapes_proposes_nothing_in_one_line(monkeypatch):
    monkeypatch.setattr(confidence, "FIRST_STORED", 2)
    with pytest.raises(DetectorError, match="holds 1 labeled shape.*label this one too"):
        confidence.presented(None, ["door"], PrototypeDetector(), _prompt(1))


def test_the_prototype_proposal_keeps_its_sure_instances_and_gives_no_probabilities(monkeypatch):
    monkeypatch.setattr(scene_mod, "propose", lambda scene, parts, detector, prompt: ("boxes", _seg([0.9, 0.5, 0.75])))
    boxes, seg, probabilities = confidence.presented(None, ["door", "handle"], PrototypeDetector(), _prompt(2))
    assert boxes == "boxes" and seg.instances == 2 and (seg.ins[2:5] == -1).all()
    assert probabilities is None  # under PROBABILITIES_FROM stored shapes: geometry and the proposal alone


class _Scene:
    scan, superpoints = "scan", "superpoints"


def test_region_clicks_get_the_detectors_probabilities_once_the_store_holds_enough_shapes(monkeypatch):
    """From PROBABILITIES_FROM (8) stored shapes on, the prototype's per-point part
    probabilities go to the region clicks (they saved clicks there on held-out StorageFurniture
    shapes, and cost them with 1-7 stored); below, none."""
    import pipeline.region as region

    seen = []
    monkeypatch.setattr(scene_mod, "propose", lambda scene, parts, detector, prompt: ("boxes", _seg([0.9, 0.5, 0.75])))
    probs = np.full((8, 2), 0.5, np.float32)
    monkeypatch.setattr(region, "prototype_probabilities", lambda prompt, scan, sp, parts: seen.append((prompt, scan, sp)) or probs)
    for shapes in range(1, 12):
        _, seg, got = confidence.presented(_Scene(), ["door", "handle"], PrototypeDetector(), _prompt(shapes))
        assert seg.instances == 2  # the sure instances either way
        assert (got is probs) == (shapes >= 8), shapes
    assert len(seen) == 4 and seen[0][1:] == ("scan", "superpoints")
    _, _, got = confidence.presented(_Scene(), ["door", "handle"], SimulatedDetector(SimulatedSettings()), _prompt(6))
    assert got is None  # only the prototype's probabilities are measured


def test_other_detectors_scores_are_not_judged_on_the_prototypes_scale(monkeypatch):
    monkeypatch.setattr(scene_mod, "propose", lambda scene, parts, detector, prompt: ("boxes", _seg([0.9, 0.5, 0.75])))
    _, seg, _ = confidence.presented(None, ["door", "handle"], SimulatedDetector(SimulatedSettings()), _prompt(1))
    assert seg.instances == 3


def test_simulate_starts_from_what_propose_presents(tmp_path, monkeypatch):
    """The simulator's labelings start from `presented`: the sure instances (scored at least
    SURE) of every proposal, from the first stored shape on."""
    import json

    from test_simulate import _demo_args

    from app.commands import simulate

    seen = []
    real = confidence.sure_instances
    out = tmp_path / "sim.json"
    args = _demo_args(tmp_path, "--category", "Chair", "--detector", "prototype:epochs=60", "--json", str(out))
    monkeypatch.setattr(confidence, "sure_instances", lambda seg, least=confidence.SURE: seen.append(real(seg, least)) or seen[-1])
    assert simulate.run(args) == 0
    rows = json.loads(out.read_text())["shapes"]
    assert [r["stored"] for r in rows] == [0, 1, 2]
    assert len(seen) == 2 and all((s.instance_score >= confidence.SURE).all() for s in seen)  # shapes 2 and 3
