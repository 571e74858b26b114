"""Batch labeling, the review queue and outside predictions on a tmp copy of projects/demo.

The copy is regenerated at 4,000 points (pipeline.demo, the demo project's own generator) and
keeps 5 scans (Chair and Kettle); Chair_0 and Kettle_0 are pushed and tuned, so the other three
get real prototype proposals.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.batch import label_project
from pipeline.demo import write_demo_project
from pipeline.errors import PartslipError
from pipeline.export import export_json, export_label_npy
from pipeline.formats import load_scan
from pipeline.predictions import read_prediction
from pipeline.review_queue import queue
from pipeline.store import Store
from pipeline.worker import run_job, worker_token

ROOT = Path(__file__).resolve().parents[1]
KEEP = ("Chair_0", "Chair_1", "Chair_2", "Kettle_0", "Kettle_1")
PROPOSED = ("Chair_1.npz", "Chair_2.npz", "Kettle_1.npz")


def _tune_all(store: Store) -> None:
    worker = worker_token()
    while (job := store.claim_job(worker)) is not None:
        run_job(store, job, worker, log=lambda line: None)


def _copy_demo(folder: Path) -> Path:
    write_demo_project(folder, points=4000)
    for path in (folder / "scans").iterdir():
        if path.stem not in KEEP:
            path.unlink()
    return folder


@pytest.fixture(scope="module")
def tuned(tmp_path_factory) -> Path:
    """A demo copy with Chair_0 and Kettle_0 pushed (by scan name, as the app does) and tuned."""
    folder = _copy_demo(tmp_path_factory.mktemp("batch") / "demo")
    with Store(folder) as store:
        for stem in ("Chair_0", "Kettle_0"):
            store.push(load_scan(folder / "scans" / f"{stem}.npz"), source=f"{stem}.npz")
        _tune_all(store)
    return folder


@pytest.fixture(scope="module")
def labeled(tuned, tmp_path_factory) -> tuple[Path, dict]:
    """`tuned` copied, then labeled by the local engine (2 workers)."""
    folder = tmp_path_factory.mktemp("local") / "demo"
    shutil.copytree(tuned, folder)
    summary = label_project(folder, engine="local", workers=2, progress=False)
    return folder, summary.to_json()


def _arrays(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for scan in PROPOSED:
        p = read_prediction(folder, scan)
        out[scan] = {"sem": p.sem, "ins": p.ins, "instance_score": p.instance_score}
    return out


def test_label_writes_every_prediction_and_a_second_run_skips_all(labeled):
    folder, first = labeled
    assert first["scans"] == 5 and first["labeled"] == 3 and first["skipped"] == 2 and first["failed"] == 0  # 2 pushed
    for scan in PROPOSED:
        p = read_prediction(folder, scan)
        n = load_scan(folder / "scans" / scan).n
        assert p.sem.shape == (n,) and p.ins.dtype == np.int32 and p.instance_score.dtype == np.float32
        assert (p.sem >= 0).any() and 0 < p.confidence <= 1 and p.prompt_version == 1
        meta = json.loads((folder / "predictions" / scan.replace(".npz", ".json")).read_text())
        assert meta["detector"] == "prototype" and meta["seconds"] > 0 and meta["prompt_version"] == 1
    with Store(folder) as store:
        rows = {r.scan: r for r in store.predictions()}
    assert set(rows) == set(PROPOSED) and all(r.status == "predicted" and len(r.content_hash) == 40 for r in rows.values())
    again = label_project(folder, engine="local", workers=1, progress=False).to_json()
    assert again["labeled"] == 0 and again["skipped"] == 5 and again["failed"] == 0


def test_ray_engine_gives_the_same_labels_bit_for_bit(labeled, tuned, tmp_path):
    ray = pytest.importorskip("ray")
    folder = tmp_path / "demo"
    shutil.copytree(tuned, folder)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        summary = label_project(folder, engine="ray", workers=2, progress=False).to_json()
    finally:
        ray.shutdown()
    assert summary["labeled"] == 3 and summary["engine"] == "ray"
    local, remote = _arrays(labeled[0]), _arrays(folder)
    for scan in PROPOSED:
        for key in ("sem", "ins", "instance_score"):
            assert np.array_equal(local[scan][key], remote[scan][key]), (scan, key)


def test_a_bad_scan_fails_with_one_line_and_the_others_go_on(tuned, tmp_path):
    folder = tmp_path / "demo"
    shutil.copytree(tuned, folder)
    (folder / "scans" / "Chair_9.npz").write_bytes(b"not a zip at all")
    (folder / "scans" / "Chair_9.json").write_text(json.dumps({"category": "Chair"}))
    summary = label_project(folder, scans="Chair_[19].npz", workers=1, progress=False)
    assert summary.scans == 2 and summary.labeled == 1 and summary.failed == 1
    (failure,) = summary.failures
    assert failure.scan == "Chair_9.npz" and "\n" not in failure.reason and "Chair_9.npz" in failure.reason
    assert str(tmp_path) not in failure.reason


def test_sigkill_mid_run_then_rerun_leaves_every_prediction_complete(tuned, tmp_path):
    folder = tmp_path / "demo"
    shutil.copytree(tuned, folder)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "app.cli", "label", "--project", str(folder), "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        while not list((folder / "predictions").glob("*.json")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        time.sleep(0.3)  # somewhere in the next scan's work or its writes
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its pool workers
        proc.wait()
    finished = sorted(p.name for p in (folder / "predictions").glob("*.json"))
    assert finished, "the run was killed before its first prediction"
    for name in finished:  # what was written before the kill is complete
        read_prediction(folder, name.replace(".json", ".npz"))
    rerun = label_project(folder, workers=1, progress=False)
    assert rerun.failed == 0 and rerun.labeled + rerun.skipped == 5 and rerun.labeled <= 3
    assert not list((folder / "predictions").glob(".*"))  # no partial temp file left
    for scan in PROPOSED:
        read_prediction(folder, scan)


def test_queue_order_and_status_transitions(labeled, tmp_path):
    folder = tmp_path / "demo"
    shutil.copytree(labeled[0], folder)
    rows = queue(folder)
    by_scan = {r.scan: r for r in rows}
    assert [r.status for r in rows[:3]] == ["predicted"] * 3 and {r.status for r in rows[3:]} == {"pushed"}
    confs = [r.confidence for r in rows[:3]]
    assert confs == sorted(confs)  # lowest confidence first
    assert by_scan["Chair_1.npz"].to_json().keys() == {"scan", "category", "confidence", "status"}
    with Store(folder) as store:
        store.set_prediction_status("Chair_2.npz", "in review")
        assert {r.scan: r.status for r in queue(folder, store=store)}["Chair_2.npz"] == "in review"
        store.push(load_scan(folder / "scans" / "Chair_1.npz"), source="Chair_1.npz")  # predicted -> pushed
        status = {r.scan: r.status for r in queue(folder, store=store)}
        assert status["Chair_1.npz"] == "pushed" and status["Chair_2.npz"] == "in review"
        _tune_all(store)  # Chair's prompt v2 is newer than the predictions made with v1
        status = {r.scan: r.status for r in queue(folder, store=store)}
    assert status == {"Chair_0.npz": "pushed", "Chair_1.npz": "pushed", "Chair_2.npz": "stale",
                      "Kettle_0.npz": "pushed", "Kettle_1.npz": "predicted"}
    rerun = label_project(folder, workers=1, progress=False)  # only the stale one is redone
    assert rerun.labeled == 1 and {r.scan: r.status for r in queue(folder)}["Chair_2.npz"] == "predicted"
    active = queue(folder, order="active")
    assert {r.scan for r in active[:2]} == {"Chair_2.npz", "Kettle_1.npz"}


def test_unlabeled_scans_come_after_predicted_ones(tuned, tmp_path):
    folder = tmp_path / "demo"
    shutil.copytree(tuned, folder)
    rows = queue(folder)
    assert {r.status for r in rows} == {"unlabeled", "pushed"} and rows[0].status == "unlabeled"


def test_import_outside_predictions_with_a_bad_one(tuned, tmp_path):
    folder = tmp_path / "demo"
    shutil.copytree(tuned, folder)
    outside = tmp_path / "outside"
    outside.mkdir()
    chair1 = load_scan(folder / "scans" / "Chair_1.npz")
    np.savez(outside / "Chair_1.npz", sem=chair1.sem, ins=chair1.ins)  # perfect
    chair2 = load_scan(folder / "scans" / "Chair_2.npz")
    export_json(chair2.with_labels(np.where(chair2.sem == 3, 1, chair2.sem), chair2.ins), outside / "Chair_2.json")  # seat called back
    kettle = load_scan(folder / "scans" / "Kettle_1.npz")
    export_label_npy(kettle, outside / "Kettle_1.npy")
    np.savez(outside / "Kettle_0.npz", sem=np.zeros(10, np.int32), ins=np.zeros(10, np.int32))  # wrong length
    (outside / "Nothing_3.npz").write_bytes(b"garbage")
    (folder / "scans" / "Table_1.npz").write_bytes((ROOT / "projects" / "demo" / "scans" / "Table_1.npz").read_bytes())
    (folder / "scans" / "Table_1.json").write_text(json.dumps({"category": "Table"}))
    with open(outside / "Table_1.npy", "wb") as f:  # a pickled object that is not an array: never unpickled
        np.lib.format.write_array(f, np.array([Path("x")], dtype=object), allow_pickle=True)
    from pipeline.batch import import_predictions

    summary = import_predictions(folder, outside)
    assert summary.labeled == 3 and summary.failed == 3
    reasons = {f.scan: f.reason for f in summary.failures}
    assert set(reasons) == {"Kettle_0.npz", "Nothing_3.npz", "Table_1.npy"} and all("\n" not in r for r in reasons.values())
    assert "Table_1.npy" in reasons["Table_1.npy"] and str(tmp_path) not in reasons["Table_1.npy"]
    assert "10 labels for a scan of" in reasons["Kettle_0.npz"] and "no scan named Nothing_3" in reasons["Nothing_3.npz"]
    p = read_prediction(folder, "Chair_1.npz")
    assert p.source == "import" and p.iou == pytest.approx(1.0) and np.array_equal(p.sem, chair1.sem)
    worst = [r.scan for r in queue(folder, order="iou")]
    assert worst[:3] == ["Chair_2.npz", "Chair_1.npz", "Kettle_1.npz"]  # worst first, then ties by confidence, name
    assert read_prediction(folder, "Chair_2.npz").iou < 1.0
    # imported predictions are in the queue and a label run does not overwrite them
    assert label_project(folder, workers=1, progress=False).labeled == 0


def test_bad_arguments_are_one_line_errors(tmp_path):
    with pytest.raises(PartslipError, match="--engine"):
        label_project(tmp_path / "p", engine="spark", progress=False)
    with pytest.raises(PartslipError, match="--order"):
        queue(tmp_path / "p", order="random")
