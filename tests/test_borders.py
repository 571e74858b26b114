"""The border affinity learned from stored shapes (pipeline.borders): a border the hand-made
affinity cannot see, learned from a labeled copy, and the model's way through the store."""

from __future__ import annotations

import dataclasses

import numpy as np

from app.editing import EditSession
from pipeline import borders
from pipeline import region as rg
from pipeline import region_graph
from pipeline.scan import make_scan
from pipeline.superpoints import Superpoints, adjacency, knn_edges

H = 0.05  # grid spacing


def flush_fronts(seam: float, width: float = 2.0, height: float = 1.0, strip: float = 0.6, seed: int = 0):
    """Two drawer fronts side by side in one plane, the right one standing proud by half a
    spacing (a flush drawer's step): same normals, same color, no gap, so the hand-made affinity
    sees nothing at the seam. Superpoints: two strips split at `strip`, the right one straddling
    the seam. Returns the scan (labels: front 0 / 1) and the superpoints."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(round(width / H)) + 0.5, np.arange(round(height / H)) + 0.5, indexing="ij")
    x, y = (H * i).ravel(), (H * j).ravel()
    right = x > seam
    z = np.where(right, H / 2, 0.0) + rng.normal(0, H * 0.01, x.size)
    xyz = np.stack([x, y, z], axis=1)
    normal = np.tile([0.0, 0.0, 1.0], (x.size, 1))
    ins = right.astype(np.int32)
    scan = make_scan(xyz, np.full((x.size, 3), 128, np.uint8), normal=normal, sem=np.zeros(x.size, np.int32), ins=ins, parts=("drawer",))
    labels = (scan.xyz[:, 0] > scan.xyz[:, 0].min() + strip * (scan.xyz[:, 0].max() - scan.xyz[:, 0].min()) / width).astype(np.int32)
    return scan, Superpoints(labels, adjacency(labels, knn_edges(scan.xyz, 10)))


def _click_left(scan, sp, model):
    session = EditSession(scan, sp, parts=("drawer",))
    session.set_levels([sp])
    session.set_borders(model)
    left = scan.ins == 0
    idx = np.flatnonzero(left)
    centre = idx[np.argmin(np.linalg.norm(scan.xyz[idx] - scan.xyz[idx].mean(axis=0), axis=1))]
    instance = session.region_click(int(centre), 0)
    got = session.ins == instance
    return float((got & left).sum() / (got | left).sum())


def test_a_border_learned_from_a_labeled_copy_lets_one_click_select_one_front():
    scan, sp = flush_fronts(seam=1.0)
    graph = rg.point_graph(scan)
    cross = scan.ins[graph.edges[:, 0]] != scan.ins[graph.edges[:, 1]]
    assert np.median(graph.affinity[cross]) > 0.5  # the hand-made affinity: no border there
    copy, _ = flush_fronts(seam=0.8, width=1.6, seed=1)  # a stored shape: another size, another seam
    model = borders.fit([copy])
    learned = rg.point_graph(scan, borders=model)
    assert np.quantile(learned.affinity[cross], 0.95) < region_graph.LEARNED_CREASE < np.median(learned.affinity[~cross])
    assert _click_left(scan, sp, None) < 0.8  # one click takes the straddling strip's side or nothing
    assert _click_left(scan, sp, model) > 0.95


def test_the_border_model_goes_through_the_store_as_text(tmp_path):
    from pipeline.detectors.base import Prompt, load_prompt, save_prompt

    copy, _ = flush_fronts(seam=0.8, width=1.6, seed=1)
    meta = borders.prompt_meta([copy])
    stem = tmp_path / "v1"
    save_prompt(Prompt(tensors={"x": np.zeros(1, np.float32)}, meta={"parts": ["drawer"], **meta}), stem)
    assert stem.with_suffix(".json").read_text().count("tree") > 0  # LightGBM's text, in the JSON meta
    back = load_prompt(stem)
    scan, _ = flush_fronts(seam=1.0)
    edges = knn_edges(scan.xyz, 10)
    assert np.allclose(borders.same_probability(borders.model_of(back), scan, edges), borders.same_probability(meta[borders.META_KEY], scan, edges))
    assert borders.model_of(Prompt(tensors={}, meta={borders.META_KEY: 3})) is None  # not a model: the hand affinity
    assert borders.model_of(None) is None


def test_the_prototype_tune_learns_borders_from_the_store(tmp_path):
    """A real store and worker: the published prompt carries a border model a session can use."""
    from pipeline.demo import generate
    from pipeline.project import Project
    from pipeline.store import Store
    from pipeline.worker import run_worker

    project = Project.open(tmp_path)
    project.set_detector("prototype:epochs=60")
    store = Store(project)
    store.push(generate("StorageFurniture", seed=0, points=2500), "StorageFurniture", source="c0")
    assert run_worker(tmp_path, once=True) == 1
    _, prompt = store.newest_prompt("StorageFurniture", "prototype:epochs=60")
    model = borders.model_of(prompt)
    assert model is not None
    scan = generate("StorageFurniture", seed=1, points=2500)
    graph = rg.point_graph(scan, borders=model)
    assert graph.crease == region_graph.LEARNED_CREASE and (graph.affinity <= rg.point_graph(scan).affinity + 1e-12).all()


def test_a_stored_shape_keeps_its_border_context_so_a_cold_tune_does_not_compute_it(tmp_path, monkeypatch):
    """The push keeps each shape's per-point context beside its input variants; the border rows of
    the shape loaded back equal those computed from scratch, without point_context at tune time."""
    from pipeline.demo import generate
    from pipeline.store import Store

    shape = generate("StorageFurniture", seed=0, points=2500)
    store = Store(tmp_path)
    sid = store.push(shape, "StorageFurniture", source="c0")
    loaded = store.load_shape(sid)
    bare = dataclasses.replace(loaded, variants=None)
    assert borders.kept_context(bare) is None
    fresh = borders.shape_rows(bare)  # the context computed here
    assert borders.kept_context(loaded) is not None
    monkeypatch.setattr(borders, "point_context", lambda *a, **k: (_ for _ in ()).throw(AssertionError("context computed at tune time")))
    kept = borders.shape_rows(loaded)
    assert np.array_equal(kept[0], fresh[0]) and np.array_equal(kept[1], fresh[1])


def test_a_stored_shape_keeps_its_knn_edges_so_a_cold_tune_does_not_query_them(tmp_path, monkeypatch):
    """The push keeps each shape's kNN edges beside its border context; the border rows of the
    shape loaded back equal those computed from scratch, without a kNN query at tune time. A
    variants file from before (no edges) still opens, and its shape's edges are queried."""
    from pipeline.atomic import atomic_save_npz
    from pipeline.demo import generate
    from pipeline.formats import read_arrays
    from pipeline.store import Store, variants_file

    shape = generate("StorageFurniture", seed=1, points=2500)
    store = Store(tmp_path)
    sid = store.push(shape, "StorageFurniture", source="c1")
    loaded = store.load_shape(sid)
    assert np.array_equal(borders.kept_edges(loaded), borders.knn_edges(loaded.xyz, borders.KNN))
    fresh = borders.shape_rows(dataclasses.replace(loaded, variants=None))
    monkeypatch.setattr(borders, "knn_edges", lambda *a, **k: (_ for _ in ()).throw(AssertionError("kNN queried at tune time")))
    kept = borders.shape_rows(loaded)
    assert np.array_equal(kept[0], fresh[0]) and np.array_equal(kept[1], fresh[1])
    monkeypatch.undo()
    path = tmp_path / variants_file(next(i for i in store.shapes() if i.id == sid).scan_file)
    old = {k: v for k, v in read_arrays(path).items() if k not in ("border_v", "border_per_u")}
    atomic_save_npz(path, **old)  # as written before the edges were kept
    before = Store(tmp_path).load_shape(sid)
    assert before.variants is not None and borders.kept_context(before) is not None and borders.kept_edges(before) is None
    again = borders.shape_rows(before)
    assert np.array_equal(again[0], fresh[0]) and np.array_equal(again[1], fresh[1])


def test_simulate_skip_leaves_out_the_first_shapes(tmp_path):
    import json

    from app.commands import simulate
    from tests.test_simulate import _demo_args

    out = tmp_path / "sim.json"
    args = _demo_args(tmp_path, "--category", "Kettle", "--detector", "simulated", "--skip", "1", "--json", str(out))
    assert simulate.run(args) == 0
    assert [s["id"] for s in json.loads(out.read_text())["shapes"]] == ["Kettle_1"]


def test_a_seam_the_model_is_sure_of_splits_the_straddling_superpoint(monkeypatch):
    """A border the classifier calls 95% sure (P(same) 0.05) falls under LEARNED_CREASE once its
    odds are scaled by ODDS (3: 0.136), so the superpoint straddling the seam splits into atoms
    and one click selects one front; at the old ODDS 10 (0.345) it stayed one atom."""
    scan, sp = flush_fronts(seam=1.0)

    def sure(text, s, edges):
        return np.where(s.ins[edges[:, 0]] != s.ins[edges[:, 1]], 0.05, 0.95)

    monkeypatch.setattr(borders, "same_probability", sure)
    assert _click_left(scan, sp, "tree stand-in") > 0.95
    monkeypatch.setattr(borders, "ODDS", 10.0)
    assert _click_left(scan, sp, "tree stand-in") < 0.8
