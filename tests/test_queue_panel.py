"""The Queue panel over the app's websocket: the list, Next (prediction as a one-step proposal), Accept."""

from __future__ import annotations

import re

import numpy as np
import pytest

from app.server import Studio
from app.viser_client import ViserClient
from pipeline.batch import record
from pipeline.demo import write_demo_project
from pipeline.formats import load_scan
from pipeline.predictions import Prediction
from pipeline.store import Store

POINTS = 3000


def _predict(folder, name: str, confidence: float, sem_fn) -> np.ndarray:
    """Record a prediction for scans/<name> made from its own labels by `sem_fn` (no detector run)."""
    scan = load_scan(folder / "scans" / name)
    sem = sem_fn(scan.sem).astype(np.int32)
    ins = np.where(sem >= 0, scan.ins, -1).astype(np.int32)
    keys = np.unique(np.stack([sem[ins >= 0], ins[ins >= 0]], 1), axis=0)
    dense = np.full(scan.n, -1, np.int32)
    for k, (s, i) in enumerate(keys):
        dense[(sem == s) & (ins == i)] = k
    with Store(folder) as store:
        record(store, folder, Prediction(
            scan=name, category=scan.category, parts=scan.parts, sem=sem, ins=dense,
            instance_score=np.full(len(keys), confidence, np.float32), detector="prototype", prompt_version=None,
            confidence=confidence, seconds=0.1, cpu_seconds=0.1, content_hash="x" * 40))
    return sem


@pytest.fixture
def studio(tmp_path):
    folder = tmp_path / "project"
    write_demo_project(folder, points=POINTS)
    low = _predict(folder, "Chair_1.npz", 0.3, lambda sem: np.where(sem == 3, 1, sem))  # seat called back
    _predict(folder, "Chair_2.npz", 0.8, lambda sem: sem)
    app = Studio(folder, port=0, detector="simulated", start_worker=False).start()
    app.low_sem = low
    yield app
    app.stop()


def test_queue_lists_next_opens_the_prediction_and_accept_pushes_it(studio):
    c = ViserClient(studio.port)
    c.camera((1.2, 0.8, 1.7), (0, 0, 0))
    c.wait(lambda: "to review of 9 scans" in c.texts(), 60, "the queue list")
    text = c.texts()
    assert text.index("Chair_1.npz") < text.index("Chair_2.npz")  # lowest confidence first
    assert "2 to review of 9 scans" in text and "unlabeled" in text

    c.click_button("Next")
    c.wait(lambda: re.search(r"\*\*Chair_1\.npz\*\*: [\d,]+ points, \d+ superpoints", c.texts())
           and "in review" in c.texts(), 60, "Chair_1 opened from the queue")
    session = studio.registry.get("Chair_1.npz")
    c.wait(lambda: np.array_equal(session.sem, studio.low_sem), 30, "the prediction as the proposal")
    own = load_scan(studio.controller.project.scans_dir / "Chair_1.npz").sem
    assert session.can_undo and session.undo() and np.array_equal(session.sem, own)  # one undo step back
    assert session.redo() and np.array_equal(session.sem, studio.low_sem)

    c.click_button("Accept")
    c.wait(lambda: studio.controller._store().shapes(), 30, "the push")
    (shape,) = studio.controller._store().shapes()
    assert shape.source == "Chair_1.npz"
    assert np.array_equal(studio.controller._store().load_shape(shape.id).sem, studio.low_sem)  # pushed as it was
    c.wait(lambda: "1 to review of 9 scans" in c.texts(), 30, "the queue after Accept")
    rows = {r.scan: r.status for r in studio.controller.queue_rows()}
    assert rows["Chair_1.npz"] == "pushed" and rows["Chair_2.npz"] == "predicted"

    c.click_button("Next")  # the next one to review
    c.wait(lambda: {r.scan: r.status for r in studio.controller.queue_rows()}["Chair_2.npz"] == "in review", 60, "Chair_2")
    c.close()
