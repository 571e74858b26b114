"""Where a tab's camera goes: framing the whole scan or a set of points. Works on a viser
CameraHandle (position, look_at, up_direction, fov); no GUI code."""

from __future__ import annotations

import numpy as np

DIRECTION = np.array([0.55, 0.35, 0.76]) / np.linalg.norm([0.55, 0.35, 0.76])  # front-right, a little above
DEFAULT_FOV = np.deg2rad(75.0)  # before the client has reported its camera


def client_fov(camera) -> float:
    try:
        return float(camera.fov)
    except AssertionError:  # the client has not reported its camera yet
        return float(DEFAULT_FOV)


def frame_scan(camera) -> None:
    """Fit the unit-sphere scan in the view: distance so the sphere fills the vertical fov."""
    distance = 0.95 / np.sin(client_fov(camera) / 2)  # nearly the bounding sphere: shapes reach its poles
    camera.look_at = (0.0, 0.0, 0.0)
    camera.position = tuple(DIRECTION * distance)
    camera.up_direction = (0.0, 1.0, 0.0)


def frame_points(camera, xyz: np.ndarray) -> None:
    """Aim at a subset of points (the worst part of a review), from the usual direction."""
    center = xyz.mean(axis=0)
    extent = float(np.linalg.norm(xyz - center, axis=1).max()) or 0.1
    camera.look_at = tuple(center)
    camera.position = tuple(center + DIRECTION * 2.2 * extent)
