"""app.camera's fit, as pure math: every demo category, several canvases (a phone, a retina
screen), the scan's projected bounding box inside the canvas left of the panel and not a speck."""

from __future__ import annotations

import numpy as np
import pytest

from app.camera import PANEL_PAD_PX, PANEL_PX, Canvas, fit_pose
from app.picking import Camera
from pipeline.demo import generate


def extent(xyz, position, look_at, canvas: Canvas):
    z = look_at - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    cam = Camera(position, np.stack([x, np.cross(z, x), z], axis=1), canvas.fov, canvas.width / canvas.height)
    uv, depth = cam.project(xyz.astype(np.float64))
    assert (depth > 0).all()
    px = uv * [canvas.width, canvas.height] / canvas.scale  # CSS pixels
    return px.min(axis=0), px.max(axis=0)


@pytest.mark.parametrize("css,scale", [((1400, 900), 1.0), ((1000, 800), 1.0), ((1920, 1080), 0.75), ((1440, 900), 2.0), ((400, 800), 3.0)])
@pytest.mark.parametrize("category", ["Chair", "Table", "StorageFurniture", "Kettle"])
def test_fit_puts_the_scan_beside_the_panel(css, scale, category):
    w, h = css
    canvas = Canvas(np.deg2rad(75.0), round(w * scale), round(h * scale), True, scale=scale)
    xyz = generate(category, seed=0, points=3000).xyz
    position, look_at = fit_pose(xyz, canvas)
    lo, hi = extent(xyz, position, look_at, canvas)
    right = w if w < 576 else w - PANEL_PX - 2 * PANEL_PAD_PX
    assert lo[0] >= 0 and lo[1] >= 0 and hi[0] <= right and hi[1] <= h, (lo, hi, right)
    assert (hi - lo).max() > 0.5 * min(right, h)  # fills the free canvas, not a speck
    assert np.allclose((look_at - position) / np.linalg.norm(look_at - position), -np.array([0.55, 0.35, 0.76]) / np.linalg.norm([0.55, 0.35, 0.76]))
