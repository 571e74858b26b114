"""The fast paths of pipeline.region's click helpers give exactly what the plain queries give."""

import numpy as np
from scipy.spatial import cKDTree

import pipeline.click_rules as click_rules


def _cloud(seed: int, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(0, 1, (n, 3))
    xyz[: n // 2, 2] = 0.3 + 0.002 * rng.standard_normal(n // 2)  # a flat slab and scattered points
    xyz[n - 50 :] = xyz[:50]  # duplicates: equally near pairs
    normal = rng.standard_normal((n, 3))
    normal[: n // 2] = [0, 0, 1]
    normal[n // 4 : n // 2, 2] = -1
    return xyz, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def test_nearest_matches_the_default_tree_with_ties():
    xyz, _ = _cloud(0)
    points, query = xyz[:2000], np.r_[xyz[2000:], xyz[:30] + 0.0]  # queries on duplicated points: ties
    for bound in (0.01, 0.05, np.inf):
        want = cKDTree(points).query(query, distance_upper_bound=bound)
        got = click_rules._nearest(points, query, bound)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_within_matches_brute_force():
    xyz, _ = _cloud(1)
    points, query = xyz[:1500], xyz[1500:]
    for reach in (0.004, 0.02, 0.1, 0.5):
        want = cKDTree(points).query(query, distance_upper_bound=reach * (1 + 1e-9))[0] <= reach
        got = click_rules._within(points, query, reach)
        assert np.array_equal(got, want)


def test_facing_near_drops_only_points_lip_drops():
    xyz, normal = _cloud(2)
    region, rest = np.arange(1000), np.arange(1000, 3000)
    axis = np.array([0.0, 0.0, 1.0])
    along, near_along = normal[region] @ axis, normal[rest] @ axis
    facing = rest[np.abs(near_along) > 0.9]
    kept = click_rules._facing_near(xyz[region], along, xyz[facing], normal[facing] @ axis, facing, 0.05)
    d, j = cKDTree(xyz[region]).query(xyz[facing], distance_upper_bound=0.05)
    ok = np.isfinite(d)
    same = np.zeros(len(facing), bool)
    same[ok] = np.einsum("ij,ij->i", normal[facing[ok]], normal[region[j[ok]]]) > 0.9
    assert set(facing[same]) <= set(kept)  # every point lip could keep is still there
    assert len(kept) < len(facing)  # and the prefilter did drop some


def test_in_box_matches_the_float64_test():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
    among = rng.random(5000) < 0.7
    for _ in range(20):
        lo = xyz[rng.integers(5000)].astype(np.float64) - rng.uniform(0, 0.5, 3)
        hi = lo + rng.uniform(0, 1, 3)
        lo[0] = float(xyz[rng.integers(5000), 0])  # bounds on a point, and between two floats
        hi[1] = np.nextafter(float(xyz[rng.integers(5000), 1]), -2.0)
        want = np.flatnonzero(np.all((xyz >= lo) & (xyz <= hi), axis=1) & among)
        assert np.array_equal(click_rules._in_box(xyz, lo, hi, among), want)
        assert np.array_equal(click_rules._in_box(xyz.astype(np.float64), lo, hi, among), want)
