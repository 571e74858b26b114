"""Where a tab's camera goes: the shown points fitted inside the part of the canvas that the
control panel does not cover. Pure numpy (`fit_pose`) plus `fit`, which writes a viser
CameraHandle (position, look_at, up_direction); no GUI code.

viser floats its control panel over the top-right of the canvas (control_width "large" = 24 em
= 384 CSS px, 15 px from the edges; below 576 px wide it becomes a bottom sheet). The scan's bounding
sphere is centered in the free left part and sized to fit it with a margin; the camera keeps the
usual front-right-above direction, and orbits about the point straight ahead of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DIRECTION = np.array([0.55, 0.35, 0.76]) / np.linalg.norm([0.55, 0.35, 0.76])  # front-right, a little above
UP = np.array([0.0, 1.0, 0.0])
DEFAULT_FOV = np.deg2rad(75.0)  # viser's default, before the client has reported its camera
DEFAULT_SIZE = (1280, 800)  # (width, height) assumed before the client has reported its canvas
PANEL_PX = 24 * 16  # control_width="large" (viser client: controlWidth.ts)
PANEL_PAD_PX = 15  # the floating panel's gap to the canvas edges (viser client: dock/types.ts)
MOBILE_PX = 576  # narrower than this, viser shows the panel as a bottom sheet
MARGIN = 0.88  # the sphere's projected radius as a fraction of the free half-size


# viser reports the canvas's drawing buffer (CSS pixels x an adaptive device pixel ratio), but the
# panel is sized in CSS pixels: this hidden image asks the page for its CSS size once and on every
# resize, into localStorage, where the server reads it (viser's client.local_storage).
CSS_KEY = "partslip-css"
CSS_PROBE = (
    '<img src="data:," alt="" style="display:none" onerror="'
    f"const f=()=>localStorage.setItem('viser-user:{CSS_KEY}',innerWidth+','+innerHeight);f();"
    "addEventListener('resize',f);this.onerror=null\">"
)


@dataclass(frozen=True)
class Canvas:
    """What the client reported: vertical fov (radians) and canvas size in pixels."""

    fov: float
    width: int
    height: int
    reported: bool  # False: defaults, the client has not reported its camera yet
    scale: float = 1.0  # canvas pixels per CSS pixel (1 until the page told its CSS size)

    def free_width(self, panel_px: int = PANEL_PX) -> float:
        """Width of the canvas left of the control panel (all of it on a phone-sized canvas)."""
        if self.width / self.scale < MOBILE_PX:
            return float(self.width)
        return float(max(self.width - (panel_px + 2 * PANEL_PAD_PX) * self.scale, self.width * 0.3))


def canvas_of(camera, css: tuple[float, float] | None = None) -> Canvas:
    """The client's canvas; `css` is the page's CSS size (CSS_PROBE), when known."""
    try:
        fov = float(camera.fov)
        width, height = int(camera.image_width), int(camera.image_height)
    except AssertionError:  # the client has not reported its camera yet
        return Canvas(float(DEFAULT_FOV), *DEFAULT_SIZE, reported=False)
    if width <= 0 or height <= 0:
        return Canvas(fov, *DEFAULT_SIZE, reported=False)
    scale = width / css[0] if css and css[0] > 0 else 1.0
    return Canvas(fov, width, height, reported=True, scale=scale)


def parse_css(text: str | None) -> tuple[float, float] | None:
    try:
        w, h = (float(v) for v in (text or "").split(","))
    except ValueError:
        return None
    return (w, h) if w > 0 and h > 0 else None


def bounding_sphere(xyz: np.ndarray) -> tuple[np.ndarray, float]:
    """Center of the bounding box and the largest distance from it (close to the smallest sphere)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    center = (xyz.min(axis=0) + xyz.max(axis=0)) / 2
    radius = float(np.sqrt(((xyz - center) ** 2).sum(axis=1).max())) if len(xyz) else 0.0
    return center, max(radius, 1e-3)


def fit_pose(xyz: np.ndarray, canvas: Canvas, direction=DIRECTION, up=UP, panel_px: int = PANEL_PX) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) that show the points' bounding sphere inside the free canvas.

    A sphere of radius r at distance d projects to a circle of radius f r / sqrt(d^2 - r^2) pixels
    (f = focal length in pixels); it is placed at the middle of the free part by moving camera and
    target sideways, so the viewing direction stays `direction`."""
    center, radius = bounding_sphere(xyz)
    direction = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    right = np.cross(-direction, np.asarray(up, dtype=np.float64))
    right /= np.linalg.norm(right)
    f = (canvas.height / 2) / np.tan(canvas.fov / 2)
    free = canvas.free_width(panel_px)
    t = MARGIN * min(free, canvas.height) / 2 / f  # tan of the half-angle the sphere may take
    distance = radius * np.sqrt(1 + 1 / t**2)
    shift = (canvas.width / 2 - free / 2) * distance / f  # world units at the sphere's depth
    look_at = center + right * shift
    return look_at + direction * distance, look_at


def fit(camera, xyz: np.ndarray, css: tuple[float, float] | None = None, direction=DIRECTION, up=UP) -> tuple[np.ndarray, Canvas]:
    """Point a viser CameraHandle at the points; returns the position it set and the canvas used."""
    canvas = canvas_of(camera, css)
    position, look_at = fit_pose(xyz, canvas, direction, up)
    look_at_t, position_t = tuple(float(v) for v in look_at), tuple(float(v) for v in position)
    camera.look_at = look_at_t  # first: it marks the state as set, which the position setter needs
    camera.position = position_t  # viser moves look_at along with the position...
    camera.look_at = look_at_t  # ...so aim again
    camera.up_direction = tuple(float(v) for v in up)
    return position, canvas


def projected_extent(camera, xyz: np.ndarray, css: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) coordinates of the points as the client's camera shows them, in CSS pixels
    when `css` is known, else canvas pixels (tests)."""
    from app.picking import Camera

    canvas = canvas_of(camera, css)
    cam = Camera.from_wxyz(camera.position, camera.wxyz, canvas.fov, canvas.width / canvas.height)
    uv, _ = cam.project(np.asarray(xyz, dtype=np.float64))
    px = uv * [canvas.width, canvas.height] / canvas.scale
    return px.min(axis=0), px.max(axis=0)
