"""Views: exact z-buffered index maps, projection, visibility, camera helpers."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.scan import make_scan
from pipeline.views import OFFICIAL_VIEWS, camera_pose, default_radius, render_views, ring_views, sphere_views


def _scan(xyz, rgb=None):
    xyz = np.asarray(xyz, np.float64)
    rgb = np.full((len(xyz), 3), 100, np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    return make_scan(xyz, rgb, np.tile([0.0, 0.0, 1.0], (len(xyz), 1)), normalize=False)


def test_front_point_occludes_the_one_behind():
    # Index 0 is behind, index 1 in front: the winner is decided by depth, not by index order.
    scan = _scan([[0, 0, -0.5], [0, 0, 0.5], [0.9, 0.9, 0.9]], rgb=[[255, 0, 0], [0, 0, 255], [0, 255, 0]])
    views = render_views(scan, angles=[(0, 0)], size=64, radius=0.05)
    center = views.index[0, 32, 32]
    assert center == 1
    assert views.visible[0].tolist()[:2] == [False, True]
    assert views.images[0, 32, 32].tolist() == [0, 0, 255]
    # From the other side (azimuth 180) the order flips.
    back = render_views(scan, angles=[(0, 180)], size=64, radius=0.05)
    assert back.index[0, 32, 32] == 0


def test_uv_of_known_points_and_background():
    scan = _scan([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0]])
    size, fov, distance = 200, 60.0, 2.2
    views = render_views(scan, angles=[(0, 0)], size=size, fov=fov, distance=distance, radius=0.02)
    f = (size / 2) / np.tan(np.radians(fov / 2))
    uv = views.uv[0]
    np.testing.assert_allclose(uv[0], [size / 2, size / 2], atol=1e-4)
    np.testing.assert_allclose(uv[1], [size / 2 + f * 0.5 / distance, size / 2], atol=1e-3)  # +x is right
    np.testing.assert_allclose(uv[2], [size / 2, size / 2 - f * 0.5 / distance], atol=1e-3)  # +y is up
    assert views.index[0, 0, 0] == -1 and views.index[0, -1, -1] == -1
    assert (views.images[0, 0, 0] == 255).all()
    assert views.visible[0].all()
    for i, (u, v) in enumerate(uv):
        assert views.index[0, int(v), int(u)] == i


def test_disc_radius_sets_the_footprint():
    scan = _scan([[0, 0, 0]])
    small = render_views(scan, angles=[(0, 0)], size=100, radius=0.02)  # 1 px
    large = render_views(scan, angles=[(0, 0)], size=100, radius=0.1)  # 5 px
    assert (small.index >= 0).sum() == 5  # the pixel and its 4 neighbours
    assert 70 <= (large.index >= 0).sum() <= 90  # about pi * 5^2


def test_shapes_dtypes_and_official_defaults():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(3000, 3))
    xyz /= np.linalg.norm(xyz, axis=1, keepdims=True)
    scan = make_scan(xyz, rng.integers(0, 255, (3000, 3)).astype(np.uint8), xyz)
    views = render_views(scan, size=96)
    k = len(OFFICIAL_VIEWS)
    assert views.images.shape == (k, 96, 96, 3) and views.images.dtype == np.uint8
    assert views.index.shape == (k, 96, 96) and views.index.dtype == np.int32
    assert views.uv.shape == (k, 3000, 2) and views.uv.dtype == np.float32
    assert views.visible.shape == (k, 3000) and views.visible.dtype == np.bool_
    np.testing.assert_array_equal(views.angles, np.asarray(OFFICIAL_VIEWS, float))
    # Visible is exactly "owns a pixel".
    for i in range(k):
        owned = np.zeros(3000, bool)
        owned[views.index[i][views.index[i] >= 0]] = True
        np.testing.assert_array_equal(owned, views.visible[i])
    # A closed sphere: each camera sees well under half of it (no leaking through the gaps).
    assert views.visible.mean() < 0.45


def test_camera_pose_is_a_rigid_look_at():
    for elev, azim in [*OFFICIAL_VIEWS, (90, 30), (-90, 0)]:
        pose = camera_pose(elev, azim, 2.2)
        rot = pose[:3, :3]
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        np.testing.assert_allclose(pose[:3, 3], [0, 0, 2.2], atol=1e-9)  # origin straight ahead


def test_ring_and_sphere_views():
    ring = ring_views(4, elevation=20)
    assert ring == ((20, 0), (20, 90), (20, 180), (20, 270))
    sphere = sphere_views(12, max_elevation=60)
    elev = np.array([e for e, _ in sphere])
    assert len(sphere) == 12 and elev.max() <= 60 and elev.min() >= -60
    assert len({round(a, 3) for _, a in sphere}) == 12
    with pytest.raises(ValueError):
        ring_views(0)


def test_radius_grows_for_sparse_clouds():
    rng = np.random.default_rng(1)
    dense = rng.normal(size=(100_000, 3))
    dense /= np.linalg.norm(dense, axis=1, keepdims=True)
    assert default_radius(dense[:2000]) > 2 * default_radius(dense)
    assert 0.005 <= default_radius(dense) <= 0.05


def test_index_maps_equal_a_brute_force_splat():
    # Many points per pixel (the dense-scan case the center-pixel shortcut is for): the z-buffer
    # must equal splatting every point's whole disc and keeping the nearest (then lowest index).
    from pipeline.views import _disc_offsets, camera_pose, pixel_intrinsics

    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(4000, 3)) * [0.4, 0.3, 0.2]
    xyz[:200] = xyz[200:400]  # exact duplicates: ties go to the lower index
    scan = _scan(xyz)
    size, radius, angle = 48, 0.08, (20.0, 30.0)
    views = render_views(scan, angles=[angle], size=size, radius=radius)
    pose, intr = camera_pose(*angle, 2.2), pixel_intrinsics(size, 60.0)
    cam = scan.xyz.astype(np.float32) @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
    u = np.floor(intr[0, 0] * cam[:, 0] / cam[:, 2] + intr[0, 2]).astype(int)
    v = np.floor(intr[1, 1] * cam[:, 1] / cam[:, 2] + intr[1, 2]).astype(int)
    order = np.lexsort((np.arange(scan.n), views_depth_order(cam[:, 2])))
    expected = np.full((size, size), -1)
    for i in order[::-1]:  # farthest first, so the nearest writes last
        for dy, dx in _disc_offsets(radius * size / 2):
            r, c = v[i] + dy, u[i] + dx
            if 0 <= r < size and 0 <= c < size:
                expected[r, c] = i
    np.testing.assert_array_equal(views.index[0], expected)


def views_depth_order(z: np.ndarray) -> np.ndarray:
    """The renderer's quantized depth (nearer = smaller), so ties are broken the same way."""
    z_near, z_far = 2.2 - 1.5, 2.2 + 1.5
    return (np.clip((z - z_near) / (z_far - z_near), 0, 1) * (2**31 - 1)).astype(np.int64)


def test_cpu_render_uses_its_thread_count_and_restores_torch_s():
    import torch

    import pipeline.views as views

    before = torch.get_num_threads()
    seen = []
    real = views._render
    try:
        views._render = lambda *a: seen.append(torch.get_num_threads()) or real(*a)
        render_views(_scan([[0, 0, 0], [0.1, 0, 0]]), angles=[(0, 0)], size=32, radius=0.05, device="cpu")
    finally:
        views._render = real
    assert seen == [views.CPU_THREADS or before]
    assert torch.get_num_threads() == before
