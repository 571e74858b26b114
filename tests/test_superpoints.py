"""Superpoints: deterministic, respect sharp boundaries, no tiny pieces, correct adjacency."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.scan import make_scan
from pipeline.superpoints import (
    Superpoints,
    adjacency,
    compute_superpoints,
    knn_edges,
    majority,
    merge_small,
    purity,
    transfer_labels,
)
from tests.conftest import SHARED_DATA, needs_shared_data


def grid(n: int = 40) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    return np.stack([u.ravel(), v.ravel()], axis=1)


def color_scan(jitter: float = 0.002, seed: int = 0):
    """A flat square, left half red, right half blue; side = 0/1 per point."""
    rng = np.random.default_rng(seed)
    uv = grid() + rng.normal(0, jitter, (1600, 2))
    xyz = np.c_[uv, np.zeros(len(uv))]
    side = (uv[:, 0] > 0.5).astype(np.int32)
    rgb = np.where(side[:, None] == 1, [20, 40, 230], [230, 30, 20]).astype(np.uint8)
    normal = np.tile([0.0, 0.0, 1.0], (len(uv), 1))
    return make_scan(xyz, rgb, normal, sem=side, ins=side), side


def fold_scan():
    """Two perpendicular faces of one color meeting at a sharp edge; side = which face."""
    uv = grid()
    floor = np.c_[uv[:, 0], uv[:, 1], np.zeros(len(uv))]
    wall = np.c_[np.zeros(len(uv)), uv[:, 1], uv[:, 0] + 0.02]
    xyz = np.vstack([floor, wall])
    normal = np.vstack([np.tile([0.0, 0.0, 1.0], (len(uv), 1)), np.tile([1.0, 0.0, 0.0], (len(uv), 1))])
    side = np.r_[np.zeros(len(uv)), np.ones(len(uv))].astype(np.int32)
    rgb = np.full((len(xyz), 3), 128, np.uint8)
    return make_scan(xyz, rgb, normal, sem=side, ins=side), side


def assert_valid(sp: Superpoints, n: int) -> None:
    assert sp.labels.shape == (n,) and sp.labels.dtype == np.int32
    assert np.array_equal(np.unique(sp.labels), np.arange(sp.count))  # every id used
    assert sp.edges.dtype == np.int32 and sp.edges.ndim == 2 and sp.edges.shape[1] == 2


@pytest.mark.parametrize("make", [color_scan, fold_scan])
def test_sharp_boundary_is_respected(make):
    scan, side = make()
    sp = compute_superpoints(scan)
    assert_valid(sp, scan.n)
    assert sp.count >= 2
    for s in range(sp.count):
        assert len(np.unique(side[sp.labels == s])) == 1, f"superpoint {s} straddles the boundary"
    assert purity(sp, side) == 1.0


def test_deterministic():
    scan, _ = color_scan(jitter=0.01, seed=3)
    a, b = compute_superpoints(scan), compute_superpoints(scan)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.edges, b.edges)


def test_small_components_merged_into_most_tied_neighbour():
    rng = np.random.default_rng(1)
    uv = grid(30) + rng.normal(0, 0.003, (900, 2))
    xyz = np.c_[uv, np.zeros(900)]
    rgb = np.full((900, 3), 200, np.uint8)
    speck = np.argsort(np.linalg.norm(uv - [0.3, 0.5], axis=1))[:6]  # 6 points of another color
    rgb[speck] = [0, 0, 0]
    scan = make_scan(xyz, rgb, np.tile([0.0, 0.0, 1.0], (900, 1)))
    sp = compute_superpoints(scan, min_size=10, dense_points=0)  # min_size as given (no sparse-scan scaling)
    assert_valid(sp, scan.n)
    assert np.bincount(sp.labels).min() > 10
    assert len(np.unique(sp.labels[speck])) == 1
    # with min_size=0 nothing is merged and the black speck stays its own superpoint
    raw = compute_superpoints(scan, min_size=0)
    assert set(np.unique(raw.labels[speck])).isdisjoint(np.unique(raw.labels[np.setdiff1d(np.arange(900), speck)]))


def test_merge_small_hand_made():
    # a chain 0-1-2-3-4-5: components {0,1,2} (3 points), {3} (1 point), {4,5} (2 points)
    labels = np.array([0, 0, 0, 1, 2, 2])
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    weights = np.array([1.0, 1.0, 0.2, 0.9, 1.0])
    # {3} is tied 0.2 to the first component and 0.9 to the last: it joins {4,5}
    out = merge_small(labels, edges, weights, min_size=1)
    assert out.tolist() == [0, 0, 0, 1, 1, 1]
    # with min_size=3 everything ends in one component
    assert merge_small(labels, edges, weights, min_size=3).tolist() == [0] * 6


def test_adjacency_symmetric_and_correct():
    scan, _ = color_scan(jitter=0.01, seed=5)
    sp = compute_superpoints(scan, reg=0.01, min_size=2, sparse_k=10)
    edges = knn_edges(scan.xyz, 10)
    a, b = sp.labels[edges[:, 0]], sp.labels[edges[:, 1]]
    expected = {(min(x, y), max(x, y)) for x, y in zip(a.tolist(), b.tolist()) if x != y}
    got = [tuple(e) for e in sp.edges.tolist()]
    assert len(got) == len(set(got))  # unique
    assert all(u < v for u, v in got)  # one row per unordered pair, so the graph is symmetric
    assert set(got) == expected
    assert np.array_equal(adjacency(sp.labels, edges), sp.edges)


def test_knn_edges_are_undirected_and_unique():
    xyz = np.random.default_rng(0).random((200, 3)).astype(np.float32)
    e = knn_edges(xyz, 5)
    assert (e[:, 0] < e[:, 1]).all()
    assert len(np.unique(e, axis=0)) == len(e)
    assert np.all(np.diff(e[:, 0]) >= 0)  # sorted by source: the forward-star order


def test_majority_and_transfer():
    labels = np.array([0, 0, 0, 1, 1, 2])
    values = np.array([5, 5, -1, -1, -1, 7])
    assert majority(labels, values).tolist() == [5, -1, 7]
    assert majority(np.array([0, 0]), np.array([3, 2])).tolist() == [2]  # tie: smallest value
    new = Superpoints(np.array([0, 0, 1, 1, 1, 1], np.int32), np.array([[0, 1]], np.int32))
    sem = np.array([0, 0, 1, 1, 1, -1])
    ins = np.array([3, 3, 4, 4, 9, -1])  # the instances vote jointly with their part
    sem2, ins2 = transfer_labels(new, sem, ins)
    assert sem2.tolist() == [0, 0, 1, 1, 1, 1]
    assert ins2.tolist() == [3, 3, 4, 4, 4, 4]
    assert sem2.dtype == sem.dtype


def test_purity_counts_unlabeled_as_a_class():
    sp = Superpoints(np.array([0, 0, 0, 0], np.int32), np.zeros((0, 2), np.int32))
    assert purity(sp, np.array([-1, -1, -1, 2])) == 0.75


def test_tiny_scans():
    one = make_scan(np.zeros((1, 3)), normal=np.array([[0.0, 0.0, 1.0]]))
    assert compute_superpoints(one).labels.tolist() == [0]
    few = make_scan(np.random.default_rng(0).random((5, 3)))
    sp = compute_superpoints(few)
    assert_valid(sp, 5)
    assert sp.count == 1  # 5 points are all one "small" component


@needs_shared_data
def test_real_shape_purity():
    path = sorted((SHARED_DATA / "fused").glob("Bottle_*.npz"))[0]
    d = np.load(path)
    scan = make_scan(d["xyz"], d["rgb"], d["normal"], d["sem"], d["ins"], source=path)
    sp = compute_superpoints(scan)
    assert_valid(sp, scan.n)
    assert purity(sp, scan.ins) > 0.95
    assert 10 < sp.count < scan.n // 20


def test_position_term_bounds_superpoints_on_a_uniform_plane():
    # one flat, one-color square: the official features see one constant region
    uv = grid(50) + np.random.default_rng(2).normal(0, 0.002, (2500, 2))
    scan = make_scan(np.c_[uv, np.zeros(2500)], np.full((2500, 3), 90, np.uint8), np.tile([0.0, 0.0, 1.0], (2500, 1)))
    assert compute_superpoints(scan, position_weight=0.0).count == 1
    fine, coarse = compute_superpoints(scan, reg=0.01).count, compute_superpoints(scan, reg=0.05).count
    assert fine > coarse > 1  # the granularity slider (reg) now has an effect


# ---------------------------------------------------------------- large scans: cut on a subsample
def _labels_digest(points: int, max_points: int) -> str:
    """Superpoint labels and edges of a demo chair, as a hash (what a subprocess prints)."""
    import hashlib

    from pipeline.demo import generate

    sp = compute_superpoints(generate("Chair", seed=1, points=points), max_points=max_points)
    return hashlib.sha256(sp.labels.tobytes() + sp.edges.tobytes()).hexdigest()


def test_subsampled_cut_reaches_every_point_and_keeps_boundaries():
    scan, side = color_scan(jitter=0.004, seed=7)  # 1600 points, cut on about 500 of them
    sp = compute_superpoints(scan, max_points=500)
    assert_valid(sp, scan.n)
    assert sp.count >= 2
    assert purity(sp, side) == 1.0  # the color boundary is kept when points join sampled superpoints
    # the adjacency is symmetric and unique, between existing superpoints
    got = [tuple(e) for e in sp.edges.tolist()]
    assert len(got) == len(set(got)) and all(u < v < sp.count for u, v in got) and got


def test_voxel_sample_is_near_the_target_and_deterministic():
    from pipeline.superpoints import voxel_sample

    xyz = np.random.default_rng(0).random((20000, 3)).astype(np.float32)
    xyz[:, 2] = 0.0  # a surface
    grid, again = voxel_sample(xyz, 3000), voxel_sample(xyz, 3000)
    a, counts = grid.idx, grid.counts
    assert np.array_equal(a, again.idx)
    assert 0.6 * 3000 <= a.size <= 3000
    assert np.all(np.diff(a) > 0)
    assert counts.sum() == 20000 and counts.min() >= 1  # every point is represented once
    assert np.array_equal(np.bincount(grid.voxel, minlength=a.size), counts)
    assert np.array_equal(grid.voxel[a], np.arange(a.size))  # a sample lies in its own voxel
    # points of one voxel share its integer cell
    size = np.ptp(xyz[grid.voxel == 5], axis=0).max()
    assert size < 2.0 / np.sqrt(3000)
    assert voxel_sample(xyz[:100], 3000).idx.tolist() == list(range(100))


def test_interior_voxels_see_their_26_neighbours():
    from pipeline.superpoints import VoxelSample, interior_voxels

    cells = np.array([[x, y, 0] for x in range(4) for y in range(3)])  # a 4 x 3 sheet of voxels
    labels = (cells[:, 0] >= 2).astype(np.int32)  # left half 0, right half 1
    grid = VoxelSample(np.arange(len(cells)), np.ones(len(cells), np.int64), None, cells)
    interior = interior_voxels(grid, labels)
    assert np.array_equal(interior, (cells[:, 0] == 0) | (cells[:, 0] == 3))  # columns 1, 2 touch the other label


def test_sampled_points_keep_their_own_superpoint():
    from pipeline.superpoints import assign_to_samples

    rng = np.random.default_rng(3)
    xyz = rng.random((500, 3)).astype(np.float32)
    values = rng.random((500, 6)).astype(np.float32)
    sample = np.sort(rng.choice(500, 60, replace=False))
    sample_labels = rng.integers(0, 7, 60).astype(np.int32)
    labels = assign_to_samples(xyz, values, sample, sample_labels)
    assert labels.shape == (500,) and labels.dtype == np.int32
    assert np.array_equal(labels[sample], sample_labels)
    assert set(labels.tolist()) <= set(sample_labels.tolist())


def test_partition_is_identical_across_runs_and_thread_counts(monkeypatch):
    import os
    import subprocess
    import sys

    import pipeline.superpoints as superpoints

    here = _labels_digest(6000, 2000)
    assert _labels_digest(6000, 2000) == here  # run to run
    monkeypatch.setattr(superpoints, "KNN_WORKERS", 1)  # the kNN queries on one thread
    assert _labels_digest(6000, 2000) == here
    code = "from tests.test_superpoints import _labels_digest; print(_labels_digest(6000, 2000))"
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == here, f"{threads} BLAS/OpenMP threads gave another partition"


# ---------------------------------------------------------------- sparse scans (issue 11)
def cabinet_front(points: int, seed: int = 0):
    """A closed box (part 0) with a bar handle (part 1) on its front face, one color, surfaces
    sampled uniformly: the handle gets about 0.6% of the points (57-69 of 10k)."""
    rng = np.random.default_rng(seed)

    def faces(lo, hi, front_only=False):
        out = []
        for a in range(3):
            for sign in (-1.0, 1.0):
                flo, fhi = np.array(lo, float), np.array(hi, float)
                (fhi if sign < 0 else flo)[a] = (flo if sign < 0 else fhi)[a]
                normal = np.eye(3)[a] * sign
                if not front_only or normal[2] >= 0:
                    out.append((flo, fhi, normal))
        return out

    rects = [(f, 0) for f in faces((-0.4, -0.6, -0.5), (0.4, 0.6, 0.0))] + [(f, 1) for f in faces((0.28, -0.12, 0.0), (0.31, 0.12, 0.03), True)]
    area = np.array([np.prod(np.delete(hi - lo, np.argmax(np.abs(n)))) for (lo, hi, n), _ in rects])
    which = rng.choice(len(rects), points, p=area / area.sum())
    xyz, normal, sem = np.empty((points, 3)), np.empty((points, 3)), np.empty(points, np.int32)
    for i, ((lo, hi, n), part) in enumerate(rects):
        at = which == i
        xyz[at], normal[at], sem[at] = lo + rng.random((int(at.sum()), 3)) * (hi - lo), n, part
    return make_scan(xyz.astype(np.float32), np.full((points, 3), 150, np.uint8), normal.astype(np.float32), sem=sem, ins=sem)


def handle_iou(scan, sp) -> float:
    """IoU of the handle when each superpoint takes its majority part (what labeling can reach)."""
    pred = majority(sp.labels, scan.sem, sp.count)[sp.labels] == 1
    handle = scan.sem == 1
    return float((pred & handle).sum() / (pred | handle).sum())


def test_sparse_merge_size_scales_with_the_point_count():
    from pipeline.superpoints import DENSE_POINTS, sparse_min_size

    assert sparse_min_size(DENSE_POINTS, 10) == sparse_min_size(1_000_000, 10) == 10  # dense scans: as before
    assert sparse_min_size(DENSE_POINTS // 2, 10) == 5 and sparse_min_size(10_000, 10) == 2
    assert sparse_min_size(100, 10) == 2 and sparse_min_size(10_000, 1) == 1  # at least 2, never above min_size
    assert sparse_min_size(10_000, 10, dense_points=0) == 10  # off


@pytest.mark.parametrize("seed", [0, 1])
def test_a_10k_point_scan_keeps_its_handle_apart(seed):
    sparse = cabinet_front(10_000, seed)
    # as the 10k scan was cut before (min_size 10 at any density), the handle merged into the box
    # (IoU 0.54 and 0.42 here); merging only pieces of 2 points or fewer keeps it (0.65, 0.67)
    before, now = handle_iou(sparse, compute_superpoints(sparse, dense_points=0)), handle_iou(sparse, compute_superpoints(sparse))
    assert before < 0.55 and now > 0.6 and now > before + 0.1


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_10k_point_scan_cuts_on_a_smaller_neighbour_graph(seed):
    # with k = 10 neighbours at 10k points the kNN graph reaches across the handle's standoff and
    # the handle shares superpoints with the front (majority-label IoU 0.65 0.67 0.51 0.61 here);
    # sparse scans cut on SPARSE_K = 4 neighbours keep it apart (0.93 0.76 0.91 0.80)
    sparse = cabinet_front(10_000, seed)
    before, now = handle_iou(sparse, compute_superpoints(sparse, sparse_k=10)), handle_iou(sparse, compute_superpoints(sparse))
    assert now >= 0.75 and now > before + 0.08


def test_a_dense_scan_is_cut_exactly_as_before():
    scan, _ = color_scan()  # 1600 points: dense when dense_points is at most that
    a, b = compute_superpoints(scan, dense_points=scan.n), compute_superpoints(scan, dense_points=0)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.edges, b.edges)
