"""Label transfer and the ensemble members of the prototype (pipeline.transfer, pipeline.ensemble)."""

from __future__ import annotations

import numpy as np

from pipeline.demo import generate
from pipeline.detectors.prototype import PrototypeDetector, predict
from pipeline.ensemble import TRANSFER, fit_gbm, fit_knn, gbm_probs, knn_probs, size_prior, transfer_share
from pipeline.features import moments
from pipeline.superpoints import compute_superpoints
from pipeline.transfer import box_normalized, from_tensors, shape_references, transfer, voters

POINTS = 4000


def test_box_normalized_fills_the_unit_box():
    xyz = np.random.default_rng(0).uniform([-2, 0, 1], [3, 0.5, 1.2], (500, 3))
    p = box_normalized(xyz)
    assert np.allclose(p.min(axis=0), -1) and np.allclose(p.max(axis=0), 1)


def test_every_superpoint_gets_voters():
    labels = np.random.default_rng(1).integers(0, 40, 3000)
    labels[labels == 7] = 8  # one id unused would break `count`; keep all 0..39 but 7
    labels[0] = 7
    pts = voters(labels, 40, per=5)
    counts = np.bincount(labels[pts], minlength=40)
    assert counts.min() >= 1 and counts.max() <= 5 and np.unique(pts).size == pts.size


def test_a_shape_transferred_onto_a_stretched_copy_keeps_its_labels():
    """A stored chair's labels land on the same chair made wider and taller: the box normalization
    and the per-axis ICP take the stretch out."""
    chair = generate("Chair", seed=0, points=POINTS)
    t = shape_references([(chair.xyz, chair.sem, chair.ins, None)], seed=0)
    stretched = chair.xyz * np.array([1.3, 0.8, 1.0], np.float32)
    sp = compute_superpoints(chair)
    m = moments(chair, sp)
    tr = transfer(from_tensors(t), stretched, stretched, sp.labels, sp.count, len(chair.parts) + 1)
    pred = tr.votes.argmax(axis=1) - 1
    truth = chair.sem
    hit = (pred[sp.labels] == truth).mean()
    assert hit > 0.85, f"transfer gave {hit:.2f} of the points their own label back"
    assert m.count.sum() == chair.n


def test_an_alignment_fitted_on_a_subsample_moves_every_point_alike():
    """`transfer(..., fit=k)`: each alignment is fitted on at most k voting points (sparse scans'
    references: ensemble.SPARSE_FIT_POINTS); the labels still land, and k past the voters is the full fit."""
    chair = generate("Chair", seed=0, points=POINTS)
    t = from_tensors(shape_references([(chair.xyz, chair.sem, chair.ins, None)], seed=0))
    stretched = chair.xyz * np.array([1.3, 0.8, 1.0], np.float32)
    sp = compute_superpoints(chair)
    args = (t, stretched, stretched, sp.labels, sp.count, len(chair.parts) + 1)
    full, sub = transfer(*args), transfer(*args, fit=200)
    assert len(sub.points) > 1000  # the fit saw a fifth of the voters or less
    hit = ((sub.votes.argmax(axis=1) - 1)[sp.labels] == chair.sem).mean()
    assert hit > 0.85, hit
    assert np.array_equal(transfer(*args, fit=len(full.points)).votes, full.votes)


def test_transfer_share_falls_when_the_transfer_disagrees_with_the_members():
    probs = np.tile([[0.2, 0.8]], (10, 1))  # the members: part 1 everywhere
    size = np.ones(10)
    known = np.ones(10, bool)
    agreeing = np.tile([[0.1, 0.9]], (10, 1))
    assert transfer_share(probs, agreeing, known, size) == np.float64(TRANSFER)
    half = agreeing.copy()
    half[:5] = [0.9, 0.1]  # "other" on half the scan (by size)
    assert transfer_share(probs, half, known, size) < 0.3 * TRANSFER
    # superpoints no stored point reaches count as agreeing; size weighs the rest
    assert transfer_share(probs, half, np.r_[np.zeros(5, bool), np.ones(5, bool)], size) == np.float64(TRANSFER)
    big = np.r_[np.full(5, 0.01), np.ones(5)]
    assert transfer_share(probs, half, known, big) > 0.9 * TRANSFER


def test_knn_and_gbm_members_learn_separable_classes():
    rng = np.random.default_rng(0)
    x = np.r_[rng.normal(-2, 0.5, (200, 4)), rng.normal(2, 0.5, (200, 4))]
    y = np.r_[np.zeros(200), np.ones(200)].astype(np.int64)
    w = np.ones(400, np.float32)
    q = np.array([[-2.0] * 4, [2.0] * 4])
    knn = knn_probs(fit_knn(x, y, w), q, 3)
    gbm = gbm_probs(fit_gbm(x, y, w, 3), q)
    for p in (knn, gbm):
        assert p.shape == (2, 3) and np.allclose(p.sum(axis=1), 1)
        assert p[0].argmax() == 0 and p[1].argmax() == 1
    assert fit_gbm(x, np.zeros(400, np.int64), w, 3) is None  # one class: nothing to boost


def test_the_ensemble_proposes_a_held_out_chair():
    train = [generate("Chair", seed=s, points=POINTS) for s in (0, 1)]
    test = generate("Chair", seed=5, points=POINTS)
    prompt = PrototypeDetector(epochs=150).tune(train, train[0].parts)
    assert "knn_x" in prompt.tensors and prompt.meta.get("gbm") and "transfer_xyz" in prompt.tensors  # 2 shapes: transfer too
    many = PrototypeDetector(epochs=20).tune(train + [generate("Chair", seed=s, points=2000) for s in (2, 3)], train[0].parts)
    assert "knn_x" in many.tensors  # past TRANSFER_SHAPES the references are for sparse scans only
    assert "transfer_xyz" not in many.tensors or "transfer_sparse" in many.tensors
    sp = compute_superpoints(test)
    pred, conf, _ = predict(prompt, test, sp, test.parts)
    hit = (pred[sp.labels] == test.sem)[test.sem >= 0].mean()
    assert hit > 0.7 and ((conf > 0) & (conf <= 1)).all()


def test_fragments_score_below_whole_instances():
    chair = generate("Chair", seed=0, points=POINTS)
    prompt = PrototypeDetector(epochs=50).tune([chair], chair.parts)
    least = prompt.tensors["size_min"]
    j = int(np.argmax(least))
    part = np.array([j, j, -1])
    f = size_prior(prompt, part, np.array([least[j], least[j] * 0.05, 0.01]), chair.parts)
    assert f[0] == 1.0 and f[1] < 0.2 and f[2] == 1.0


def test_contact_is_weak_across_a_seam_and_strong_within_a_part():
    """Two doors side by side with a 1 cm seam: superpoint edges across the seam carry few kNN
    pairs (`pipeline.instances.contact`), edges within one door many."""
    from pipeline.instances import contact
    from tests.test_prototype import two_doors

    scan = two_doors(0, points=6000)
    sp = compute_superpoints(scan, dense_points=0)  # as a dense scan (k = 10): this is about contact, not the sparse-scan cut
    strength = contact(scan.xyz, sp)
    ins = np.where(scan.sem >= 0, scan.ins, -1)
    key = np.array([np.bincount(ins[sp.labels == s] + 1).argmax() - 1 for s in range(sp.count)])
    e = sp.edges
    door = (key[e[:, 0]] >= 0) & (key[e[:, 1]] >= 0)
    across = door & (key[e[:, 0]] != key[e[:, 1]])
    within = door & (key[e[:, 0]] == key[e[:, 1]])
    assert within.any() and across.any() and strength.shape == (len(e),) and ((strength >= 0) & (strength <= 1)).all()
    assert np.median(strength[across]) < np.median(strength[within])


def test_the_alignments_on_threads_give_the_votes_one_after_the_other(monkeypatch):
    import pipeline.transfer as T

    shapes = [generate("Chair", seed=s, points=3000) for s in range(4)]
    refs = T.from_tensors(T.shape_references([(s.xyz, s.sem, s.ins, None) for s in shapes[:3]], 0))
    scan = shapes[3]
    labels = np.arange(scan.n, dtype=np.int64) // 30
    count = int(labels.max()) + 1
    monkeypatch.setattr(T, "ALIGN_THREADS", 2)
    two = T.transfer(refs, scan.xyz, scan.xyz, labels, count, int(scan.sem.max()) + 2)
    monkeypatch.setattr(T, "ALIGN_THREADS", 1)
    one = T.transfer(refs, scan.xyz, scan.xyz, labels, count, int(scan.sem.max()) + 2)
    assert len(one.weight) == 6 and one.votes.sum() > 0
    for a, b in ((one.votes, two.votes), (one.nearest, two.nearest), (one.weight, two.weight), (one.points, two.points)):
        assert a.tobytes() == b.tobytes()
