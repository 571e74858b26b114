"""Rendered views of a scan: RGB images, exact per-pixel point indices, per-point screen coordinates.

The index maps are the visibility test for every later stage (voting, projected boxes,
multi-view aggregation), so they must be exact: a z-buffer over points, not a mesh renderer.
"""

from __future__ import annotations

import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:
    from pipeline.scan import Scan

# Torch intra-op threads while rendering on the CPU (None: torch's own choice). The renderer is
# ~25 small ops per view; on the shared 2-core machine 2 threads spent 2-5x the CPU spinning
# (10 views of 1M points: 1.24 s CPU on one thread, 2.81 s on two; of 50k: 0.30 vs 1.67 s).
CPU_THREADS: int | None = 1
_threads_lock = threading.Lock()
_threads_users = [0, 0]  # renders in progress, torch's thread count before the first of them

# (elevation, azimuth) in degrees, from the official PartSLIP release.
OFFICIAL_VIEWS: tuple[tuple[float, float], ...] = (
    (10, 0), (10, 90), (10, 180), (10, 270),
    (40, 0), (40, 120), (40, 240),
    (-20, 60), (-20, 180), (-20, 300),
)


@dataclass(frozen=True, eq=False)
class Views:
    images: np.ndarray  # (K, H, W, 3) uint8, white background
    index: np.ndarray  # (K, H, W) int32, point index seen at each pixel, -1 = background
    uv: np.ndarray  # (K, N, 2) float32 pixel coordinates (x right, y down) of every point
    visible: np.ndarray  # (K, N) bool, the point is seen at one pixel or more
    world_to_camera: np.ndarray  # (K, 4, 4) float64, OpenCV convention (x right, y down, z forward)
    intrinsics: np.ndarray  # (K, 3, 3) float64 pixel intrinsics
    angles: np.ndarray  # (K, 2) float64 (elevation, azimuth) in degrees

    @property
    def k(self) -> int:
        return int(self.images.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) in pixels."""
        return int(self.images.shape[1]), int(self.images.shape[2])


def ring_views(k: int, elevation: float = 10.0, start: float = 0.0) -> tuple[tuple[float, float], ...]:
    """K cameras evenly spaced in azimuth at one elevation (a turntable)."""
    if k < 1:
        raise ValueError(f"a ring needs at least one view, got {k}")
    return tuple((float(elevation), float((start + 360.0 * i / k) % 360.0)) for i in range(k))


def sphere_views(k: int, max_elevation: float = 60.0) -> tuple[tuple[float, float], ...]:
    """K cameras spread evenly over a band of the sphere (Fibonacci lattice), poles left out.

    Poles are excluded because a camera looking straight down has no defined image "up".
    """
    if k < 1:
        raise ValueError(f"a sphere needs at least one view, got {k}")
    limit = np.sin(np.radians(max_elevation))
    golden = np.pi * (3.0 - np.sqrt(5.0))
    i = np.arange(k) + 0.5
    elev = np.degrees(np.arcsin(limit * (1.0 - 2.0 * i / k)))
    azim = np.degrees(golden * np.arange(k)) % 360.0
    return tuple((float(e), float(a)) for e, a in zip(elev, azim))


def camera_pose(elevation: float, azimuth: float, distance: float) -> np.ndarray:
    """World-to-camera (4,4), OpenCV axes, camera on a sphere around the origin looking at it.

    World is y-up (PartNet); azimuth 0 looks from +z, azimuth 90 from +x, as in PyTorch3D's
    look_at_view_transform used by the official release.
    """
    e, a = np.radians(elevation), np.radians(azimuth)
    eye = distance * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
    forward = -eye / np.linalg.norm(eye)
    up = np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down: pick the azimuth direction as up
        right = np.cross(forward, np.array([np.sin(a), 0.0, np.cos(a)]) * -np.sign(np.sin(e)))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = -rot @ eye
    return pose


def pixel_intrinsics(size: int, fov: float) -> np.ndarray:
    """Square-pixel pinhole intrinsics; pixel (i, j) covers [j, j+1) x [i, i+1)."""
    f = (size / 2.0) / np.tan(np.radians(fov) / 2.0)
    return np.array([[f, 0.0, size / 2.0], [0.0, f, size / 2.0], [0.0, 0.0, 1.0]])


def default_radius(xyz: np.ndarray, fov: float = 60.0, distance: float = 2.2, sample: int = 2000) -> float:
    """Point radius in NDC that closes the surface: 1.5 x the mean point spacing (from the
    8th-neighbour distance, robust to the clumping of randomly subsampled scans) as seen from
    `distance`, never below the official 0.005 nor above 0.05.

    Too small and back surfaces leak through the gaps (wrong visibility); too large and thin parts
    are hidden behind fat neighbours. Measured on fused 50k-point shapes of ../shared/data (pixels
    whose point lies > 0.1 behind the nearest depth within 4 px): the official 0.005 leaks 28-39%
    (Table, Dishwasher), 1.2 x spacing 7-10%, 1.5 x spacing (r about 0.012-0.014) 3-5%.
    """
    from scipy.spatial import cKDTree

    n = xyz.shape[0]
    if n < 2:
        return 0.05
    probe = xyz[np.random.default_rng(0).choice(n, min(sample, n), replace=False)]
    # an unbalanced tree builds 2x faster at 1M points and answers the same exact distances
    dist, _ = cKDTree(xyz, balanced_tree=False, compact_nodes=False).query(probe, k=min(9, n))
    spacing = np.median(dist[:, -1]) * np.sqrt(np.pi / (dist.shape[1] - 1))  # 1/sqrt(local density)
    focal_ndc = 1.0 / np.tan(np.radians(fov) / 2.0)
    return float(np.clip(1.5 * spacing * focal_ndc / distance, 0.005, 0.05))


def _disc_offsets(radius_px: float) -> np.ndarray:
    """Integer pixel offsets (dy, dx) whose centers lie within the disc around a point's pixel."""
    r = max(radius_px, 0.5)
    reach = int(np.floor(r))
    d = np.arange(-reach, reach + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    keep = dy**2 + dx**2 <= r * r
    return np.stack([dy[keep], dx[keep]], axis=1)


def _low_words(torch, keys):
    """The low 32 bits of int64 keys as int32, without arithmetic (a strided view of the words)."""
    words = keys.contiguous().view(torch.int32)
    return (words[..., 0::2] if sys.byteorder == "little" else words[..., 1::2]).contiguous()


@contextmanager
def _cpu_threads(torch, device):
    """Render on CPU_THREADS torch threads, restored after the last concurrent render ends."""
    if CPU_THREADS is None or device.type != "cpu":
        yield
        return
    with _threads_lock:
        if _threads_users[0] == 0:
            _threads_users[1] = torch.get_num_threads()
            torch.set_num_threads(CPU_THREADS)
        _threads_users[0] += 1
    try:
        yield
    finally:
        with _threads_lock:
            _threads_users[0] -= 1
            if _threads_users[0] == 0:
                torch.set_num_threads(_threads_users[1])


def render_views(
    scan: Scan,
    angles: Sequence[tuple[float, float]] = OFFICIAL_VIEWS,
    size: int = 800,
    fov: float = 60.0,
    distance: float = 2.2,
    radius: float | None = None,
    device: str | None = None,
) -> Views:
    """Rasterize the scan from each (elevation, azimuth): images, exact index maps, uv, visibility.

    Every point is splatted as a disc of `radius` NDC units (half the image width = 1, as in
    PyTorch3D) and z-buffered by one scatter-min over packed (depth, index) int64 keys, so the
    index map is exact and ties break toward the lower index. CUDA is used when present.
    """
    import torch

    angles_arr = np.asarray(angles, dtype=np.float64).reshape(-1, 2)
    if angles_arr.shape[0] == 0:
        raise ValueError("render_views needs at least one (elevation, azimuth) pair")
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    with _cpu_threads(torch, dev):
        return _render(torch, dev, scan, angles_arr, size, fov, distance, radius)


def _render(torch, dev, scan: Scan, angles_arr: np.ndarray, size: int, fov: float, distance: float, radius: float | None) -> Views:
    n, k = scan.n, angles_arr.shape[0]
    radius = default_radius(scan.xyz, fov, distance) if radius is None else float(radius)
    offsets = torch.as_tensor(_disc_offsets(radius * size / 2.0), device=dev)
    poses = np.stack([camera_pose(e, a, distance) for e, a in angles_arr])
    intr = pixel_intrinsics(size, fov)

    xyz = torch.as_tensor(scan.xyz, device=dev, dtype=torch.float32)
    rot = torch.as_tensor(poses[:, :3, :3], device=dev, dtype=torch.float32)
    trans = torch.as_tensor(poses[:, :3, 3], device=dev, dtype=torch.float32)
    # Packed key: 32 bits of depth above 32 bits of point index; smaller key = nearer point.
    z_near, z_far = max(distance - 1.5, 1e-3), distance + 1.5
    point = torch.arange(n, device=dev, dtype=torch.int64)
    # The z-buffer has a border of `reach` pixels, so a disc never needs a bounds check.
    reach = int(offsets.abs().max())
    side = size + 2 * reach
    shifts = [dy * side + dx for dy, dx in offsets.tolist() if dy or dx]
    empty = torch.iinfo(torch.int64).max  # its low 32 bits read as int32 are -1: the background index
    uv = torch.empty((k, n, 2), device=dev, dtype=torch.float32)
    index = torch.empty((k, size, size), device=dev, dtype=torch.int32)
    # One view at a time: its (N,) temporaries and (side^2,) z-buffer stay in cache, where a
    # (K, N) batch spent most of its time streaming memory.
    for i in range(k):
        cam = xyz @ rot[i].T + trans[i]  # (N, 3)
        z = cam[:, 2]
        inv_z = z.clamp_min(1e-6).reciprocal_()
        u = torch.addcmul(torch.full_like(z, intr[0, 2]), cam[:, 0], inv_z, value=intr[0, 0])
        v = torch.addcmul(torch.full_like(z, intr[1, 2]), cam[:, 1], inv_z, value=intr[1, 1])
        uv[i, :, 0], uv[i, :, 1] = u, v
        depth_q = ((z - z_near) / (z_far - z_near)).clamp_(0, 1).mul_(2**31 - 1)
        key = (depth_q.to(torch.int64) << 32) | point
        col, row = u.floor_(), v.floor_()
        keep = (z > 1e-3) & (col >= -reach) & (col < size + reach) & (row >= -reach) & (row < size + reach)
        flat = (row.to(torch.int64) + reach) * side + (col.to(torch.int64) + reach)
        if not bool(keep.all()):
            flat, key = flat[keep], key[keep]
        # Points whose center falls in the same pixel cover the same disc of pixels, so only the
        # nearest of them can win anywhere: one scatter-min over the centers, then only those
        # winners are splatted (a few per pixel on a dense scan instead of every point per offset).
        zbuf = torch.full((side * side,), empty, dtype=torch.int64, device=dev)
        zbuf.scatter_reduce_(0, flat, key, reduce="amin")
        if shifts:
            centers = torch.nonzero(zbuf != empty).reshape(-1)
            winners = zbuf[centers]
            shifted = torch.empty_like(centers)
            for shift in shifts:
                torch.add(centers, shift, out=shifted)
                zbuf.scatter_reduce_(0, shifted, winners, reduce="amin")
        index[i] = _low_words(torch, zbuf.view(side, side)[reach : reach + size, reach : reach + size])

    # Visible = owns a pixel; background (-1) writes into a spare last column.
    seen = index.reshape(k, -1).to(torch.int64)
    visible = torch.zeros((k, n + 1), dtype=torch.bool, device=dev)
    visible[torch.arange(k, device=dev)[:, None], seen] = True
    visible = visible[:, :n]

    # Colors gathered as packed 32-bit words (one gather, not three); index -1 picks white.
    rgba = np.full((n + 1, 4), 255, np.uint8)
    rgba[:n, :3] = scan.rgb
    packed = torch.as_tensor(rgba.view(np.int32).reshape(-1), device=dev)
    images = packed[seen.reshape(-1)].cpu().numpy().view(np.uint8).reshape(k, size, size, 4)[..., :3]

    return Views(
        images=np.ascontiguousarray(images),
        index=index.cpu().numpy(),
        uv=uv.cpu().numpy(),
        visible=visible.cpu().numpy(),
        world_to_camera=poses,
        intrinsics=np.repeat(intr[None], k, axis=0),
        angles=angles_arr,
    )
