"""The eval loop end to end on small demo scans, with a ground-truth box detector as a test double."""

from __future__ import annotations

import argparse
import functools
import json

import numpy as np
import pytest

import pipeline.detectors
from pipeline import demo
from pipeline.detections import Detections
from pipeline.errors import ScanError
from pipeline.evaluate import evaluate, evaluate_many, format_report, split_shots
from pipeline.lifting import LiftOptions
from tests.conftest import SHARED_DATA, needs_shared_data

ANGLES = ((10, 0), (10, 120), (10, 240), (40, 60), (-20, 180))


class OracleDetector:
    """Boxes of every ground-truth instance's visible points per view, score 0.9 (or nothing at all)."""

    spec = "oracle"

    def __init__(self, blind: bool = False):
        self.blind = blind
        self.tuned: list[int] = []

    def detect(self, scene, parts, prompt=None) -> Detections:
        scan, views = scene.scan, scene.views
        if self.blind:
            return Detections.empty(tuple(parts))
        boxes, view, part = [], [], []
        keys = np.unique(np.stack([scan.sem, scan.ins], 1)[scan.sem >= 0], axis=0)
        for v in range(views.k):
            for sem, ins in keys:
                m = views.visible[v] & (scan.sem == sem) & (scan.ins == ins)
                if m.sum() >= 5:
                    uv = views.uv[v, m]
                    boxes.append(np.r_[uv.min(0) - 1, uv.max(0) + 1])
                    view.append(v)
                    part.append(sem)
        m = len(boxes)
        return Detections(
            np.array(boxes, np.float32).reshape(-1, 4), np.array(view, np.int32), np.array(part, np.int32), np.full(m, 0.9, np.float32), tuple(parts)
        )

    def tune(self, shapes, parts, progress=None):
        self.tuned.append(len(shapes))
        return None


def write_scans(folder, counts: dict[str, int], points: int = 3000):
    folder.mkdir(exist_ok=True)
    for category, count in counts.items():
        for k in range(count):
            scan = demo.generate(category, seed=k, points=points)
            np.savez(folder / f"{category}_{k}.npz", xyz=scan.xyz, rgb=scan.rgb, normal=scan.normal, sem=scan.sem, ins=scan.ins)
            (folder / f"{category}_{k}.json").write_text(json.dumps({"category": category, "parts": list(scan.parts)}))
    return folder


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_scans(tmp_path_factory.mktemp("scans"), {"Chair": 2, "Kettle": 1})


def test_split_is_seeded_disjoint_and_skips_small_categories(tmp_path):
    for i in range(6):
        (tmp_path / f"A_{i}.npz").write_bytes(b"")
        (tmp_path / f"A_{i}.json").write_text(json.dumps({"category": "A"}))
    (tmp_path / "B_0.npz").write_bytes(b"")
    (tmp_path / "B_0.json").write_text(json.dumps({"category": "B"}))
    files = sorted(tmp_path.glob("*.npz"))
    tune, test, skipped = split_shots(files, 2, seed=0)
    assert set(skipped) == {"B"} and "B" not in test
    assert len(tune["A"]) == 2 and len(test["A"]) == 4
    assert set(tune["A"]).isdisjoint(test["A"]) and set(tune["A"]) | set(test["A"]) == {p for p in files if p.name.startswith("A")}
    assert split_shots(files, 2, seed=0)[0] == tune
    assert any(split_shots(files, 2, seed=s)[0]["A"] != tune["A"] for s in range(1, 6))
    assert split_shots(files, 0, seed=0)[1]["A"] == [p for p in files if p.name.startswith("A")]


def test_oracle_boxes_score_high_and_variants_share_the_scenes(data):
    variants = [LiftOptions(), LiftOptions(method="naive"), LiftOptions(grouping="components")]
    lines: list[str] = []
    reports = evaluate(data, OracleDetector(), variants, angles=ANGLES, size=200, progress=lines.append)
    assert len(lines) == 3  # each shape prepared and detected once for all three variants
    voting = reports[0].to_json()
    assert set(voting) == {"overall", "categories", "seconds_per_shape"}
    assert set(voting["categories"]) == {"Chair", "Kettle"}
    chair = voting["categories"]["Chair"]
    assert chair["shapes"] == 2 and set(chair) == {"miou", "map50", "miou_pooled", "map50_pooled", "shapes", "parts"}
    assert all(set(p) == {"iou", "ap50"} for p in chair["parts"].values())
    assert 0 <= voting["overall"]["miou"] <= 100 and voting["overall"]["miou"] > 40
    assert set(voting["seconds_per_shape"]) == {"load", "views", "superpoints", "detect", "lifting"}
    table = format_report(reports[1])
    assert "Chair" in table and "overall" in table and "naive" in table


def test_detectors_share_the_scenes_and_a_blind_one_scores_zero(data):
    lines: list[str] = []
    (seeing,), (blind,) = evaluate_many(data, [OracleDetector(), OracleDetector(blind=True)], angles=ANGLES, size=120, limit=1, progress=lines.append)
    assert len(lines) == 2  # one Chair (--limit caps shapes per category) and one Kettle, prepared once for both
    assert blind.to_json()["overall"] == {"miou": 0.0, "map50": 0.0}
    assert seeing.to_json()["overall"]["miou"] > 0
    assert blind.to_json()["categories"]["Chair"]["shapes"] == 1


def test_shots_tune_then_evaluate_the_rest_and_list_skipped(data):
    detector = OracleDetector()
    (report,) = evaluate(data, detector, shots=1, angles=ANGLES, size=120, progress=lambda _: None)
    assert detector.tuned == [1]
    assert report.to_json()["categories"]["Chair"]["shapes"] == 1
    assert "Kettle" in report.skipped and "Kettle" not in report.categories
    assert "skipped Kettle" in format_report(report)


def test_cli_writes_json_and_bad_folder_is_a_scan_error(data, tmp_path, monkeypatch):
    from app.commands import eval as eval_command

    monkeypatch.setattr(pipeline.detectors, "load_detector", lambda spec: OracleDetector())
    monkeypatch.setattr("pipeline.evaluate.evaluate", functools.partial(evaluate, angles=ANGLES, size=120))
    parser = argparse.ArgumentParser()
    eval_command.add_arguments(parser)
    out = tmp_path / "scores.json"
    args = parser.parse_args(["--data", str(data), "--detector", "oracle", "--limit", "1", "--json", str(out)])
    assert eval_command.run(args) == 0
    assert set(json.loads(out.read_text())["categories"]) == {"Chair", "Kettle"}
    with pytest.raises(ScanError, match="no such folder"):
        eval_command.run(parser.parse_args(["--data", str(tmp_path / "nope"), "--detector", "oracle"]))


@needs_shared_data
def test_real_shapes_voting_beats_naive_with_the_simulated_detector(tmp_path):
    from pipeline.detectors import load_detector

    for stem in ("Faucet_1280", "KitchenPot_100023"):
        for suffix in (".npz", ".json"):
            (tmp_path / f"{stem}{suffix}").symlink_to(SHARED_DATA / "fused" / f"{stem}{suffix}")
    voting, naive = evaluate(
        tmp_path, load_detector("simulated:mild"), [LiftOptions(), LiftOptions(method="naive")], size=320, progress=lambda _: None
    )
    assert voting.to_json()["overall"]["miou"] > naive.to_json()["overall"]["miou"] + 8
    assert voting.to_json()["overall"]["map50"] > naive.to_json()["overall"]["map50"]


def test_protocol_rows_per_k_average_seeds_and_like_for_like(tmp_path):
    from pipeline.protocol import draw, format_grid, pools, run_protocol

    train_dir = write_scans(tmp_path / "a", {"Chair": 3, "Kettle": 1})
    test_dir = write_scans(tmp_path / "b", {"Chair": 1, "Kettle": 1})
    train, test = pools(train_dir, test_dir)
    assert {c: len(p) for c, p in train.items()} == {"Chair": 3, "Kettle": 1}
    detector = OracleDetector()
    grid = run_protocol(train, test, detector, shots=[1, 2], seeds=[0, 1], angles=ANGLES, size=120, progress=lambda _: None)
    assert detector.tuned == [1, 1, 1, 1, 2, 2]  # K=1: Chair and Kettle per seed; K=2: Chair only
    out = grid.to_json()
    assert out["seeds"] == [0, 1] and set(out["shots"]) == {"1", "2"}
    one = out["shots"]["1"]
    assert {"overall", "categories", "seconds_per_shape"} <= set(one)  # today's schema per K
    assert set(one["categories"]) == {"Chair", "Kettle"} and set(out["shots"]["2"]["categories"]) == {"Chair"}
    assert out["skipped"]["2"] == {"Kettle": "1 training shape(s), fewer than 2"}
    assert out["like_for_like"]["categories"] == ["Chair"]
    chair = [grid.reports[(1, s)].summaries()["Chair"]["miou"] for s in (0, 1)]
    assert one["categories"]["Chair"]["miou"] == pytest.approx(np.mean(chair))
    assert out["like_for_like"]["shots"]["1"]["miou"] == pytest.approx(one["categories"]["Chair"]["miou"])
    assert "like-for-like over 1 categories: Chair" in format_grid(grid)
    # draws are seeded per category and differ between seeds
    assert draw(train["Chair"], 2, 0, "Chair") == draw(train["Chair"], 2, 0, "Chair")
    assert any(draw(train["Chair"], 1, s, "Chair") != draw(train["Chair"], 1, 0, "Chair") for s in range(1, 6))


def test_dev_split_is_disjoint_and_names_real_shapes():
    from pipeline.protocol import MAX_TRAIN, load_dev_split

    split = load_dev_split()
    for cat, ids in split.items():
        assert ids["train"] and ids["test"] and set(ids["train"]).isdisjoint(ids["test"]), cat
        assert len(ids["train"]) <= MAX_TRAIN and all(i.startswith(cat + "_") for i in ids["train"] + ids["test"])
    if (SHARED_DATA / "fused").is_dir():
        stems = {p.stem for p in (SHARED_DATA / "fused").glob("*.npz")}
        assert {i for v in split.values() for i in v["train"] + v["test"]} <= stems


def test_cli_protocol_takes_several_shots_and_seeds(tmp_path, monkeypatch):
    from app.commands import eval as eval_command

    train_dir = write_scans(tmp_path / "a", {"Chair": 2})
    test_dir = write_scans(tmp_path / "b", {"Chair": 1})
    from pipeline import protocol

    monkeypatch.setattr(pipeline.detectors, "load_detector", lambda spec: OracleDetector())
    monkeypatch.setattr(protocol, "run_protocol", functools.partial(protocol.run_protocol, angles=ANGLES, size=120))
    parser = argparse.ArgumentParser()
    eval_command.add_arguments(parser)
    out = tmp_path / "grid.json"
    args = parser.parse_args(["--train", str(train_dir), "--data", str(test_dir), "--detector", "oracle", "--shots", "1", "2", "--seeds", "0", "1", "--json", str(out)])
    assert eval_command.run(args) == 0
    assert set(json.loads(out.read_text())["shots"]) == {"1", "2"}
    with pytest.raises(ScanError, match="--train DIR"):
        eval_command.run(parser.parse_args(["--data", str(test_dir), "--detector", "oracle", "--shots", "1", "2"]))


def test_val_split_uses_only_the_dev_training_pools():
    """`--split val` (for choosing settings) never names a dev test shape, and its two sides are
    disjoint: the last third of each training pool is tested on, the rest is drawn from."""
    from pipeline.protocol import load_dev_split, val_split

    dev = load_dev_split()
    val = val_split(dev)
    assert val and set(val) <= set(dev)
    for cat, ids in val.items():
        pool = dev[cat]["train"]
        assert set(ids["train"]) | set(ids["test"]) == set(pool) and not set(ids["train"]) & set(ids["test"])
        assert not (set(ids["train"]) | set(ids["test"])) & set(dev[cat]["test"])
        assert len(ids["test"]) == max(1, len(pool) // 3)
    assert all(len(dev[c]["train"]) < 3 for c in set(dev) - set(val))  # too small to split again
    assert val_split({"A": {"train": ["a", "b", "c", "d", "e", "f"], "test": ["t"]}}) == {"A": {"train": ["a", "b", "c", "d"], "test": ["e", "f"]}}
