"""Scans whose normals the loader estimated (issue 11): told from a file's, cut with their normals
weighted less, while scans with a file's normals and the prototype's training variants are cut
exactly as before."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.scan import estimate_normals, make_scan
from pipeline.superpoints import compute_superpoints, normals_estimated, scan_digest
from tests.conftest import SHARED_DATA, needs_shared_data


def lumpy_sphere(points: int = 6000, seed: int = 0):
    """A sphere with bumps, one color; its exact normals carry a little noise, as a file's do."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(points, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = 1.0 + 0.05 * np.sin(6 * d[:, 0]) * np.sin(5 * d[:, 1])
    normal = d + rng.normal(0, 0.03, d.shape)
    return (d * r[:, None]).astype(np.float32), (normal / np.linalg.norm(normal, axis=1, keepdims=True)).astype(np.float32)


def same(a, b) -> bool:
    return np.array_equal(a.labels, b.labels) and np.array_equal(a.edges, b.edges)


def test_the_loaders_estimated_normals_are_told_from_given_ones():
    xyz, normal = lumpy_sphere()
    given, loaded = make_scan(xyz, normal=normal), make_scan(xyz)
    assert not normals_estimated(given) and normals_estimated(loaded)
    assert normals_estimated(replace(given, normal=estimate_normals(given.xyz)))  # how the prototype makes its variant
    assert not normals_estimated(loaded.subset(np.arange(0, loaded.n, 3)))  # estimated on other points


def test_estimated_normals_weigh_less_in_the_cut_and_given_ones_are_cut_as_before():
    xyz, normal = lumpy_sphere()
    given, loaded = make_scan(xyz, normal=normal), make_scan(xyz)
    assert same(compute_superpoints(given), compute_superpoints(given, estimated_normal_weight=1.0))
    assert compute_superpoints(loaded).count < compute_superpoints(loaded, estimated_normal_weight=1.0).count


def test_the_prototypes_variant_without_normals_is_cut_at_full_weight():
    """Its rows train the model that labels scans with a file's normals too: they stay as they were."""
    from pipeline.detectors.prototype import input_variants, variant_arrays, variant_superpoints

    xyz, normal = lumpy_sphere(points=2500)
    shape = make_scan(xyz, normal=normal, sem=(xyz[:, 1] > 0.5).astype(np.int32), ins=np.zeros(len(xyz), np.int32))
    variant = input_variants(shape)[0]
    assert normals_estimated(variant)
    full = compute_superpoints(variant, estimated_normal_weight=1.0)
    assert not same(full, compute_superpoints(variant))
    kept = variant_arrays(shape)
    assert np.array_equal(kept["labels0"], full.labels) and np.array_equal(kept["edges0"], full.edges)
    assert same(variant_superpoints(shape)[0][1], full)


@needs_shared_data
def test_fused_scans_normals_and_their_copies_are_told_apart():
    from pipeline.formats import load_scan
    from tests.copies import copy_arrays

    for stem in ("Bottle_3615", "Box_100162"):  # Box_100162: 93% of its points' normals are PCA-parallel to 0.999
        path = SHARED_DATA / "fused" / f"{stem}.npz"
        assert not normals_estimated(load_scan(path))
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        no_normals, sparse = copy_arrays(arrays, "nonormals"), copy_arrays(arrays, "10k")
        assert normals_estimated(make_scan(no_normals["xyz"], no_normals["rgb"]))
        assert not normals_estimated(make_scan(sparse["xyz"], sparse["rgb"], sparse["normal"]))


def test_per_superpoint_averages_each_superpoints_points():
    from pipeline.detectors.prototype import per_superpoint
    from pipeline.superpoints import Superpoints

    sp = Superpoints(labels=np.array([0, 0, 1, 1, 1], np.int32), edges=np.array([[0, 1]], np.int32))
    points = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    assert np.allclose(per_superpoint(points, sp), [[0.5, 0.5], [2 / 3, 1 / 3]])


def test_a_scan_with_estimated_normals_is_also_labeled_on_its_full_weight_cut(monkeypatch):
    """A file's normals: `predict` never takes the second cut (the labels are those of one cut);
    estimated ones: it does, and its probabilities move the labels' confidence."""
    import pipeline.detectors.prototype as P
    from pipeline.demo import generate

    train = [generate("Kettle", seed=s, points=3000) for s in (0, 1)]
    prompt = P.PrototypeDetector(epochs=60).tune(train, train[0].parts)
    given = generate("Kettle", seed=5, points=3000)
    loaded = make_scan(given.xyz, given.rgb, sem=given.sem, ins=given.ins, parts=given.parts)
    taken = []
    second = P.second_cut
    monkeypatch.setattr(P, "second_cut", lambda scan: taken.append(scan) or second(scan))
    share = P.SECOND_CUT_SHARE
    assert share > 0
    for scan in (given, loaded):
        sp = compute_superpoints(scan)
        both = P.predict(prompt, scan, sp, scan.parts)
        monkeypatch.setattr(P, "SECOND_CUT_SHARE", 0.0)
        one = P.predict(prompt, scan, sp, scan.parts)
        monkeypatch.setattr(P, "SECOND_CUT_SHARE", share)
        if scan is given:
            assert not taken and all(np.array_equal(a, b) for a, b in zip(both, one))
        else:
            assert len(taken) == 1 and not np.array_equal(both[1], one[1])
    assert P.second_cut(loaded) is P.second_cut(loaded)  # remembered per scan


def test_one_digest_serves_the_estimated_normals_answer_and_the_second_cut():
    import pipeline.superpoints as S

    xyz, normal = lumpy_sphere(points=500)
    given, loaded = make_scan(xyz, normal=normal), make_scan(xyz)
    assert S.scan_digest(given) == S.scan_digest(make_scan(xyz.copy(), normal=normal.copy()))  # by content
    assert S.scan_digest(given) != S.scan_digest(loaded)  # other normals
    assert S.scan_digest(given) != S.scan_digest(replace(given, rgb=given.rgb + 1))  # other colors: another cut
    normals_estimated(loaded)
    assert S._ESTIMATED[S.scan_digest(loaded)] is True and S._DIGESTS[loaded] == S.scan_digest(loaded)


def test_the_preparation_makes_the_second_cut_of_a_scan_without_normals(monkeypatch):
    """So the first Propose finds it remembered; a scan with a file's normals gets none."""
    import pipeline.superpoints as S
    from pipeline.preparation import Preparation

    xyz, normal = lumpy_sphere(points=3000, seed=3)
    given, loaded = make_scan(xyz, normal=normal), make_scan(xyz)
    S._SECOND.clear()
    for scan in (given, loaded):
        assert Preparation(scan, views=False).wait(60)
    assert list(S._SECOND) == [scan_digest(loaded)]
    assert same(S._SECOND[scan_digest(loaded)], compute_superpoints(loaded, estimated_normal_weight=1.0))
    monkeypatch.setattr(S, "compute_superpoints", lambda *a, **k: (_ for _ in ()).throw(AssertionError("cut again")))
    assert S.second_cut(loaded) is S._SECOND[scan_digest(loaded)]
