"""Few-shot store: push/list/load/remove, history, coalesced jobs, damaged files, schema guard, and
two real processes pushing at once into one real SQLite database."""

from __future__ import annotations

import argparse
import json
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from pipeline.demo import generate
from pipeline.detectors.prototype import PrototypeDetector
from pipeline.errors import ScanError, StoreError
from pipeline.store import SCHEMA_VERSION, Store
from tests.conftest import ROOT, SHARED_DATA, needs_shared_data


@pytest.fixture(scope="module")
def chair():
    return generate("Chair", seed=1, points=3000)


@pytest.fixture(scope="module")
def table():
    return generate("Table", seed=2, points=2000)


def test_push_then_load_gives_the_same_labeled_scan(tmp_path, chair):
    store = Store(tmp_path)
    shape_id = store.push(chair, "Chair", source="scans/chair1.npz", who="ann")
    [info] = store.shapes()
    assert (info.id, info.category, info.points, info.who, info.revision) == (shape_id, "Chair", chair.n, "ann", 1)
    loaded = store.load_shape(shape_id)
    for name in ("xyz", "rgb", "normal", "sem", "ins", "center"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(chair, name))
    assert loaded.scale == chair.scale and loaded.parts == chair.parts and loaded.category == "Chair"
    assert store.categories() == {"Chair": chair.parts}
    assert store.schema_version() == SCHEMA_VERSION and store.integrity_check() == "ok"
    assert sqlite3.connect(tmp_path / "store.db").execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_repush_replaces_labels_and_keeps_history(tmp_path, chair):
    store = Store(tmp_path)
    first = store.push(chair, "Chair", source="s1")
    relabeled = chair.with_labels(np.where(chair.sem == 0, -1, chair.sem), chair.ins)
    again = store.push(relabeled, "Chair", source="s1")
    assert again == first and len(store.shapes()) == 1
    np.testing.assert_array_equal(store.load_shape(first).sem, relabeled.sem)
    history = store.revisions(first)
    assert [r["revision"] for r in history] == [1, 2]
    assert history[0]["label_file"] != history[1]["label_file"]
    assert (tmp_path / history[0]["label_file"]).is_file()  # the old labels are kept
    assert history[0]["scan_file"] == history[1]["scan_file"]  # same points: one shared copy


def test_pushes_coalesce_into_one_queued_job_per_category(tmp_path, chair, table):
    store = Store(tmp_path)
    for i in range(3):
        store.push(chair, "Chair", source=f"c{i}")
    store.push(table, "Table", source="t0")
    queued = store.jobs(states=("queued",))
    assert sorted(j.category for j in queued) == ["Chair", "Table"]
    cancelled = store.jobs("Chair", states=("cancelled",))
    assert len(cancelled) == 2 and all(j.error.startswith("superseded by job") for j in cancelled)


def test_categories_gain_parts_and_old_labels_follow(tmp_path, chair):
    store = Store(tmp_path)
    a = store.push(chair, "Chair", source="a")
    # the same shape labeled by someone who named the parts in another order, plus a new one
    order = tuple(reversed(chair.parts)) + ("headrest",)
    lookup = np.array([order.index(p) for p in chair.parts] + [-1])
    b = store.push(replace(chair, sem=lookup[chair.sem], parts=order), "Chair", source="b")
    assert store.categories()["Chair"] == chair.parts + ("headrest",)
    for shape_id in (a, b):
        loaded = store.load_shape(shape_id)
        assert loaded.parts == chair.parts + ("headrest",)
        np.testing.assert_array_equal(loaded.sem, chair.sem)


def test_remove_deletes_rows_and_files_and_spares_the_rest(tmp_path, chair, table):
    store = Store(tmp_path)
    keep = store.push(table, "Table", source="t")
    gone = store.push(chair, "Chair", source="c")
    info = store.shape(gone)
    store.remove(gone)
    assert [s.id for s in store.shapes()] == [keep]
    assert not (tmp_path / info.label_file).exists() and not (tmp_path / info.scan_file).exists()
    assert store.load_shape(keep).n == table.n
    with pytest.raises(StoreError, match=f"no shape {gone}"):
        store.load_shape(gone)


def test_bad_pushes_are_refused_with_one_line(tmp_path, chair):
    store = Store(tmp_path)
    unlabeled = replace(chair, sem=None, ins=None)
    with pytest.raises(ScanError, match="has no part labels"):
        store.push(unlabeled, "Chair")
    with pytest.raises(StoreError, match="not a valid name"):
        store.push(replace(chair, category=None), None)
    with pytest.raises(ScanError, match="semantic labels must lie"):
        store.push(replace(chair, parts=chair.parts[:1]), "Chair")
    assert store.shapes() == [] and store.jobs() == []


def _one_line(exc: Exception, path) -> None:
    text = str(exc)
    assert str(path) in text and "\n" not in text


@pytest.mark.parametrize("damage", ["truncate", "garbage", "delete"])
@pytest.mark.parametrize("which", ["label_file", "scan_file"])
def test_damaged_or_missing_files_fail_alone(tmp_path, chair, table, damage, which):
    store = Store(tmp_path)
    bad = store.push(chair, "Chair", source="bad")
    good = store.push(table, "Table", source="good")
    path = tmp_path / getattr(store.shape(bad), which)
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    else:
        path.unlink()
    with pytest.raises(ScanError) as info:
        store.load_shape(bad)
    _one_line(info.value, path)
    assert ("missing" if damage == "delete" else "truncated or corrupted") in str(info.value)
    # nothing else is affected: listing, loading other shapes, pushing, reopening
    assert len(store.shapes()) == 2
    assert store.load_shape(good).n == table.n
    store.push(table, "Table", source="good2")
    assert len(Store(tmp_path).shapes()) == 3 and store.integrity_check() == "ok"


def test_store_from_a_newer_schema_is_refused_untouched(tmp_path, chair):
    Store(tmp_path).push(chair, "Chair", source="x")
    db = tmp_path / "store.db"
    with sqlite3.connect(db) as conn:
        conn.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    before = db.read_bytes()
    with pytest.raises(StoreError, match="newer PartSLIP Studio") as info:
        Store(tmp_path)
    _one_line(info.value, db)
    assert db.read_bytes() == before


def test_a_file_that_is_not_a_database_is_a_one_line_error(tmp_path):
    (tmp_path / "store.db").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match="not a readable store database") as info:
        Store(tmp_path)
    _one_line(info.value, tmp_path / "store.db")


def test_an_old_schema_is_migrated_once(tmp_path):
    sqlite3.connect(tmp_path / "store.db").close()  # an empty database: schema 0
    assert Store(tmp_path).schema_version() == SCHEMA_VERSION
    assert Store(tmp_path).shapes() == []  # reopening does not migrate twice


PUSHER = """
import sys
import threading
import time
from dataclasses import replace
from pipeline.demo import generate
from pipeline.detectors.prototype import PrototypeDetector
from pipeline.store import Store
folder, tag, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
import pipeline.detectors.prototype as prototype
from pipeline.superpoints import compute_superpoints
base = generate("Kettle", seed=3, points=1500)
sp, arrays = compute_superpoints(base), prototype.variant_arrays(base)  # cut once: the test times the database, not the cuts
prototype.variant_arrays = lambda scan: arrays
store = Store(folder)
print("ready", flush=True)
sys.stdin.readline()  # start together
for i in range(count):
    store.push(replace(base, xyz=base.xyz + i * 1e-3), "Kettle", source=f"{tag}-{i}", who=tag, superpoints=sp)
"""


def test_two_processes_pushing_at_once_lose_nothing(tmp_path):
    folder = tmp_path / "proj"  # both processes also create the store at the same moment
    procs = [
        subprocess.Popen([sys.executable, "-c", PUSHER, str(folder), tag, "50"], cwd=ROOT, text=True,
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for tag in ("p1", "p2")
    ]
    for p in procs:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    results = [p.communicate(timeout=120) for p in procs]
    for p, (out, err) in zip(procs, results):
        assert p.returncode == 0 and "locked" not in err, err
    store = Store(folder)
    sources = sorted(s.source for s in store.shapes())
    assert sources == sorted(f"{t}-{i}" for t in ("p1", "p2") for i in range(50))
    assert len(store.jobs("Kettle", states=("queued",))) == 1
    assert store.integrity_check() == "ok"


def _cli(*argv: str) -> argparse.Namespace:
    from app.commands import store as command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(argv)
    return command.run(args)


def test_cli_list_json_and_remove(tmp_path, chair, capsys):
    store = Store(tmp_path)
    shape_id = store.push(chair, "Chair", source="c")
    assert _cli("list", "--project", str(tmp_path), "--json") == 0
    [row] = json.loads(capsys.readouterr().out)
    assert row["id"] == shape_id and row["category"] == "Chair" and row["points"] == chair.n and row["created"]
    assert _cli("show", "--project", str(tmp_path), str(shape_id)) == 0
    assert "revision 1" in capsys.readouterr().out
    assert _cli("remove", "--project", str(tmp_path), str(shape_id)) == 0
    capsys.readouterr()
    _cli("list", "--project", str(tmp_path), "--json")
    assert json.loads(capsys.readouterr().out) == []


def test_cli_push_prints_the_new_id(tmp_path, capsys):
    from pipeline.demo import write_demo_project

    scan_file = write_demo_project(tmp_path / "demo", points=2000)[0]
    assert _cli("push", "--project", str(tmp_path / "p"), str(scan_file)) == 0
    shape_id = int(capsys.readouterr().out.strip())
    info = Store(tmp_path / "p").shape(shape_id)
    assert info.source == str(scan_file.resolve()) and info.points == 2000


def _hold_write_lock(db_path, seconds: float, started: threading.Event) -> None:
    conn = sqlite3.connect(db_path, isolation_level=None)
    conn.execute("BEGIN IMMEDIATE")
    started.set()
    time.sleep(seconds)
    conn.execute("COMMIT")
    conn.close()


def test_a_writer_holding_the_lock_past_the_busy_timeout_is_waited_out(tmp_path, chair, monkeypatch):
    import pipeline.store as store_module

    monkeypatch.setattr(store_module, "BUSY_TIMEOUT_MS", 50)
    store = Store(tmp_path)
    started = threading.Event()
    holder = threading.Thread(target=_hold_write_lock, args=(tmp_path / "store.db", 0.6, started))
    holder.start()
    started.wait()
    begin = time.monotonic()
    shape_id = store.push(chair, "Chair", source="waited")  # SQLite gives up after 50 ms; the retry loop does not
    assert time.monotonic() - begin >= 0.5
    holder.join()
    assert store.shape(shape_id).source == "waited"


def test_a_lock_held_past_the_retry_bound_is_one_clear_error(tmp_path, chair, monkeypatch):
    import pipeline.store as store_module

    monkeypatch.setattr(store_module, "BUSY_TIMEOUT_MS", 50)
    monkeypatch.setattr(store_module, "LOCK_RETRY_S", 0.2)
    from pipeline.detectors import prototype

    sp, arrays = store_module.compute_superpoints(chair), prototype.variant_arrays(chair)  # the push's cuts, done
    monkeypatch.setattr(prototype, "variant_arrays", lambda scan: arrays)  # before the lock: only the lock is timed
    store = Store(tmp_path)
    started = threading.Event()
    holder = threading.Thread(target=_hold_write_lock, args=(tmp_path / "store.db", 0.8, started))
    holder.start()
    started.wait()
    with pytest.raises(StoreError, match="still locked by another process") as info:
        store.push(chair, "Chair", source="late", superpoints=sp)
    holder.join()
    _one_line(info.value, tmp_path / "store.db")
    assert store.shapes() == [] and list((tmp_path / "labels").glob("l-*.npz")) == []  # nothing half-pushed


@needs_shared_data
def test_real_shapes_round_trip_through_the_store(tmp_path):
    from pipeline.formats import load_scan

    files = sorted((SHARED_DATA / "scans").glob("StorageFurniture_*.npz"))[:2]
    store = Store(tmp_path)
    for path in files:
        scan = load_scan(path)
        shape_id = store.push(scan, source=str(path))
        loaded = store.load_shape(shape_id)
        assert loaded.category == "StorageFurniture" and loaded.parts == scan.parts
        np.testing.assert_array_equal(loaded.xyz, scan.xyz)
        np.testing.assert_array_equal(loaded.sem, scan.sem)
        np.testing.assert_array_equal(loaded.ins, scan.ins)
        np.testing.assert_allclose(loaded.original_xyz(), scan.original_xyz())
    assert len(store.shapes("StorageFurniture")) == len(files)


def test_push_keeps_the_scans_superpoints_and_tuning_uses_them(tmp_path, chair, monkeypatch):
    """Issue 11 (cold tune): the superpoints of the scan and of its input variants (prototype
    augment=1: no normals, 10k points) are cut at push time and loaded with the shape, so a
    worker's first tuning cuts nothing; a store from before (no file), a changed cut or variant
    recipe (stale file) or a damaged file still works: they are computed once and kept."""
    import pipeline.detectors.prototype as prototype
    import pipeline.store as store_module
    from pipeline.project import Project
    from pipeline.store import superpoints_file, variants_file
    from pipeline.superpoints import compute_superpoints
    from pipeline.worker import training_set

    monkeypatch.setattr(prototype, "VARIANT_POINTS", 1000)  # the 3000-point chair gets its 10k-point variant too
    store = Store(tmp_path)
    sid = store.push(chair, "Chair", source="c")
    kept = store.load_shape(sid).superpoints
    fresh = compute_superpoints(chair)
    assert kept is not None and np.array_equal(kept.labels, fresh.labels) and np.array_equal(kept.edges, fresh.edges)
    assert sorted(store.load_shape(sid).variants) == ["border_context", "border_per_u", "border_spacing", "border_v", "edges0", "edges1", "labels0", "labels1", "normal0"]
    prototype._SAMPLES.clear()
    shape = store.load_shape(sid)
    no_cut = lambda *a, **k: pytest.fail("superpoints cut at tune time")  # noqa: E731
    monkeypatch.setattr(prototype, "compute_superpoints", no_cut)
    monkeypatch.setattr("pipeline.scan.estimate_normals", lambda *a, **k: pytest.fail("normals estimated at tune time"))
    PrototypeDetector(epochs=20).tune([shape], chair.parts)
    monkeypatch.undo()
    monkeypatch.setattr(prototype, "VARIANT_POINTS", 1000)

    path = tmp_path / superpoints_file(store.shape(sid).scan_file)
    vpath = tmp_path / variants_file(store.shape(sid).scan_file)
    good = vpath.read_bytes()
    monkeypatch.setattr(store_module, "superpoint_cut", lambda: "another cut")
    assert store.load_shape(sid).superpoints is None and store.load_shape(sid).variants is None  # stale: ignored, not an error
    monkeypatch.undo()
    monkeypatch.setattr(prototype, "VARIANT_POINTS", 1000)
    with monkeypatch.context() as m:
        m.setattr(prototype, "VARIANTS_VERSION", prototype.VARIANTS_VERSION + 1)
        assert store.load_shape(sid).superpoints is not None and store.load_shape(sid).variants is None  # another variant recipe: stale
    assert store.load_shape(sid).variants is not None
    path.write_bytes(b"not an npz")
    vpath.write_bytes(good[: len(good) // 2])
    assert store.load_shape(sid).superpoints is None and store.load_shape(sid).variants is None  # damaged: ignored, not an error
    path.unlink()
    vpath.unlink()
    assert store.load_shape(sid).superpoints is None and store.load_shape(sid).variants is None  # a store from before
    shapes = training_set(store, Project.open(tmp_path), "Chair").shapes
    assert shapes[0].superpoints is not None and path.is_file() and shapes[0].variants is not None and vpath.is_file()  # computed once and kept
    assert np.array_equal(store.load_shape(sid).superpoints.labels, fresh.labels)
    assert sorted(store.load_shape(sid).variants) == ["border_context", "border_per_u", "border_spacing", "border_v", "edges0", "edges1", "labels0", "labels1", "normal0"]
    store.remove(sid)
    assert not path.exists() and not vpath.exists()


def test_kept_variants_tune_what_cutting_them_tunes(tmp_path, chair, monkeypatch):
    """The kept input variants are the variants tuning would make (same estimated normals, same
    seeded 10k sample, same superpoints): the training rows, the tuned prompt and its labels on
    another scan are identical with and without the store's files."""
    import pipeline.detectors.prototype as prototype

    monkeypatch.setattr(prototype, "VARIANT_POINTS", 1000)
    store = Store(tmp_path)
    sid = store.push(chair, "Chair", source="c")
    kept = store.load_shape(sid)
    assert kept.variants is not None
    cut = replace(kept, variants=None)
    detector = PrototypeDetector(epochs=30)
    runs = []
    for shape in (kept, cut):
        prototype._SAMPLES.clear()
        rows = prototype.cached_samples(shape, chair.parts)
        prototype._SAMPLES.clear()
        runs.append((rows, detector.tune([shape], chair.parts)))
    (rows_kept, prompt_kept), (rows_cut, prompt_cut) = runs
    assert len(rows_kept[0]) > len(prototype.shape_samples(kept, kept.superpoints, chair.parts)[0])  # variant rows are in
    for a, b in zip(rows_kept, rows_cut):
        assert np.array_equal(a, b)
    assert sorted(prompt_kept.tensors) == sorted(prompt_cut.tensors)
    for key in prompt_kept.tensors:
        assert np.array_equal(prompt_kept.tensors[key], prompt_cut.tensors[key]), key
    assert {k: v for k, v in prompt_kept.meta.items() if k not in ("seconds", "date")} == {k: v for k, v in prompt_cut.meta.items() if k not in ("seconds", "date")}
    other = generate("Chair", seed=4, points=2500)
    sp = prototype.compute_superpoints(other)
    pred_kept = prototype.predict(prompt_kept, other, sp, chair.parts)
    pred_cut = prototype.predict(prompt_cut, other, sp, chair.parts)
    assert all(np.array_equal(a, b) for a, b in zip(pred_kept, pred_cut))


def test_push_takes_the_apps_prepared_superpoints(tmp_path, chair, monkeypatch):
    import pipeline.store as store_module
    from pipeline.superpoints import compute_superpoints

    sp = compute_superpoints(chair)
    monkeypatch.setattr(store_module, "compute_superpoints", lambda *a, **k: pytest.fail("cut again"))
    sid = Store(tmp_path).push(chair, "Chair", source="c", superpoints=sp)
    assert np.array_equal(Store(tmp_path).load_shape(sid).superpoints.labels, sp.labels)


def test_the_apps_push_leaves_the_variants_to_the_worker(tmp_path, chair, monkeypatch):
    """The app's Push (`variants=False`) does not make the user wait for the input variants' cuts:
    the shape is stored without them and the worker's next tuning keeps them."""
    import pipeline.detectors.prototype as prototype
    from pipeline.project import Project
    from pipeline.store import variants_file
    from pipeline.worker import training_set

    monkeypatch.setattr(prototype, "VARIANT_POINTS", 1000)
    store = Store(tmp_path)
    with monkeypatch.context() as m:
        m.setattr(prototype, "variant_arrays", lambda *a, **k: pytest.fail("variants cut at push time"))
        sid = store.push(chair, "Chair", source="c", variants=False)
    vpath = tmp_path / variants_file(store.shape(sid).scan_file)
    assert not vpath.exists() and store.load_shape(sid).variants is None
    training_set(store, Project.open(tmp_path), "Chair")
    assert vpath.is_file() and sorted(store.load_shape(sid).variants) == ["border_context", "border_per_u", "border_spacing", "border_v", "edges0", "edges1", "labels0", "labels1", "normal0"]
