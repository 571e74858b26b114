"""pipeline.review and `partslip review`: per-part IoU / AP50 of a prediction file against the
scan's own labels, every label format the project reads or writes, one-line errors, no code run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo import generate
from pipeline.errors import ScanError
from pipeline.export import export_json, export_label_npy, export_npz, export_ply
from pipeline.review import read_prediction, review

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def chair():
    return generate("Chair", 0, points=3000)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return 100.0 * (a & b).sum() / (a | b).sum()


def _damaged(chair):
    """The chair's labels with half of part 0 moved to part 1: a known IoU for both."""
    sem, ins = chair.sem.copy(), chair.ins.copy()
    moved = np.flatnonzero(sem == 0)[::2]
    sem[moved] = 1
    ins[moved] = int(ins[sem == 1].max()) + 1
    return sem, ins


def test_a_perfect_prediction_scores_100(chair, tmp_path):
    path = export_label_npy(chair, tmp_path / "pred_label.npy")
    sem, ins = read_prediction(path, chair)
    result = review(chair, sem, ins)
    present = {chair.parts[j] for j in np.unique(chair.sem[chair.sem >= 0])}
    assert set(result.parts) == present
    assert all(v == pytest.approx(100.0) for v in result.parts.values())
    assert result.ap50 is not None and all(v == pytest.approx(100.0) for v in result.ap50.values())
    assert result.miou == pytest.approx(100.0)


def test_iou_of_a_damaged_prediction_and_no_ap_without_instances(chair, tmp_path):
    sem, _ = _damaged(chair)
    np.save(tmp_path / "plain.npy", sem.astype(np.int64))
    got_sem, got_ins = read_prediction(tmp_path / "plain.npy", chair)
    assert got_ins is None
    result = review(chair, got_sem)
    assert result.ap50 is None and result.map50 is None
    for j in (0, 1):
        assert result.parts[chair.parts[j]] == pytest.approx(_iou(sem == j, chair.sem == j))
    assert result.miou == pytest.approx(np.mean(list(result.parts.values())))
    assert result.parts[chair.parts[0]] < 60


@pytest.mark.parametrize("fmt", ["json", "npz", "ply", "prediction.npz"])
def test_every_label_format_reads_the_same_labels(chair, tmp_path, fmt):
    damaged = chair.with_labels(*_damaged(chair))
    if fmt == "json":
        path = export_json(damaged, tmp_path / "p.json")
    elif fmt == "npz":
        path = export_npz(damaged, tmp_path / "p.npz")[0]
    elif fmt == "ply":
        path = export_ply(damaged, tmp_path / "p.ply")
    else:
        path = tmp_path / "pred.npz"
        np.savez(path, sem=damaged.sem, ins=damaged.ins)
    sem, ins = read_prediction(path, chair)
    np.testing.assert_array_equal(sem, damaged.sem)
    assert ins is not None
    expected = review(chair, damaged.sem, damaged.ins)
    got = review(chair, sem, ins)
    assert got.parts == pytest.approx(expected.parts) and got.ap50 == pytest.approx(expected.ap50)
    assert got.ap50[chair.parts[0]] < 100.0


def test_a_file_with_its_own_part_order_is_mapped_by_name(chair, tmp_path):
    order = tuple(reversed(chair.parts))
    lookup = np.array([order.index(p) for p in chair.parts] + [-1])
    relabeled = chair.with_labels(lookup[chair.sem], chair.ins, order)
    sem, _ = read_prediction(export_json(relabeled, tmp_path / "p.json"), chair)
    np.testing.assert_array_equal(sem, chair.sem)


def _one_line(exc: BaseException, name: str) -> None:
    assert "\n" not in str(exc) and name in str(exc), str(exc)


def test_bad_predictions_give_one_line_naming_the_users_file(chair, tmp_path):
    np.save(tmp_path / "short.npy", chair.sem[:-5])
    (tmp_path / "garbage.npy").write_bytes(b"\x93NUMPY garbage that is not an array" * 3)
    (tmp_path / "noise.npz").write_bytes(np.random.default_rng(0).bytes(500))
    np.save(tmp_path / "floats.npy", np.full(chair.n, 0.5))
    np.save(tmp_path / "toobig.npy", np.full(chair.n, len(chair.parts) + 3))
    (tmp_path / "x.txt").write_text("1 2 3")
    for name in ("short.npy", "garbage.npy", "noise.npz", "floats.npy", "toobig.npy", "x.txt", "absent.npy"):
        with pytest.raises(ScanError) as info:
            read_prediction(tmp_path / name, chair, display_name=f"my-{name}")
        _one_line(info.value, f"my-{name}")
        assert str(tmp_path) not in str(info.value)


def test_a_pickled_object_prediction_runs_nothing(chair, tmp_path):
    from tests.test_no_code import _evil_npy, _evil_npz

    marker = tmp_path / "marker"
    for path in (_evil_npy(tmp_path / "evil.npy", marker), _evil_npz(tmp_path / "evil.npz", marker, sem=chair.sem)):
        with pytest.raises(ScanError, match="refused") as info:
            read_prediction(path, chair, display_name="upload" + path.suffix)
        _one_line(info.value, "upload" + path.suffix)
    assert not marker.exists()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.cli", "review", *args], capture_output=True, text=True, cwd=ROOT,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "1"})


def test_cli_prints_and_writes_json(chair, tmp_path):
    scan_path = export_npz(chair, tmp_path / "chair.npz")[0]
    damaged = chair.with_labels(*_damaged(chair))
    pred = export_label_npy(damaged, tmp_path / "pred.npy")
    proc = _cli("--scan", str(scan_path), "--prediction", str(pred), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 0, proc.stderr
    assert "mIoU" in proc.stdout and "AP50" in proc.stdout and chair.parts[0] in proc.stdout
    doc = json.loads((tmp_path / "r.json").read_text())
    expected = review(chair, damaged.sem, damaged.ins)
    assert set(doc) == {"parts", "miou", "map50"}
    assert doc["miou"] == pytest.approx(expected.miou)
    assert {p: v["iou"] for p, v in doc["parts"].items()} == pytest.approx(expected.parts)
    assert {p: v["ap50"] for p, v in doc["parts"].items()} == pytest.approx(expected.ap50)

    np.save(tmp_path / "plain.npy", damaged.sem)
    proc = _cli("--scan", str(scan_path), "--prediction", str(tmp_path / "plain.npy"), "--json", str(tmp_path / "s.json"))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((tmp_path / "s.json").read_text())
    assert set(doc) == {"parts", "miou"} and all(set(v) == {"iou"} for v in doc["parts"].values())


def test_cli_refuses_a_pickled_object_prediction_with_one_error_line(chair, tmp_path):
    from tests.test_no_code import _evil_npy

    marker = tmp_path / "marker"
    scan_path = export_npz(chair, tmp_path / "chair.npz")[0]
    proc = _cli("--scan", str(scan_path), "--prediction", str(_evil_npy(tmp_path / "evil.npy", marker)), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "evil.npy" in lines[0], proc.stderr
    assert not marker.exists() and not (tmp_path / "r.json").exists()
