"""Per-tab and per-scan state of the app (plain dataclasses; no viser, no actions).

A ClientView is one browser tab; panels subscribe to its events with `view.on(event, fn)` and
the controller announces them with `view.emit(event)` (the events are listed in app/controller.py).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from app.editing import EditSession
from pipeline.draw import DrawSet
from pipeline.scan import Scan


@dataclass
class ScanInfo:
    """What the app keeps per loaded scan besides its session: display geometry and picking scale."""

    scan: Scan
    spacing: float  # median nearest-neighbour distance (unit sphere)

    @property
    def point_size(self) -> float:
        return float(np.clip(1.8 * self.spacing, 0.002, 0.05))


@dataclass
class ClientView:
    """One browser tab: which scan it shows and how; all labels live in the shared session.
    `client` is the viser ClientHandle, kept for the viewer and panels (the controller never uses it)."""

    client: object
    key: str | None = None
    info: ScanInfo | None = None
    session: EditSession | None = None
    category: str = ""
    mode: str = "part"
    active_part: int = 0
    active_instance: int | None = None
    fresh: bool = False  # "New instance" pressed: the next region click starts one, even over an instance of the part
    tool: str = "region"  # region | paint | erase | remove | merge | split | pick
    pending: list[int] = field(default_factory=list)  # instances clicked for merge
    shown: np.ndarray | None = None  # indices of points on screen (hide / isolate)
    focus: np.ndarray | None = None  # points the camera should frame (None: the whole scan)
    review: np.ndarray | None = None  # (N,) bool wrong points when reviewing a prediction
    review_rows: list[tuple[str, float, float | None]] = field(default_factory=list)  # (part, IoU, AP50) 0-100, worst first
    review_miou: float = 0.0
    review_of: str = ""  # what is being reviewed (a project file, an upload, the edited labels)
    review_saved: tuple | None = None  # (color mode, shown points) from before the review
    camera_saved: tuple | None = None  # (position, look_at, up) from before the review (the viewer's)
    status: str = "No scan loaded."
    fitted: tuple | None = None  # (camera position, app.camera.Canvas) of the last fit
    css: tuple[float, float] | None = None  # the page's CSS size, when it told it (app.camera.CSS_PROBE)
    cloud: object | None = None
    draw: DrawSet | None = None  # the shown points actually sent (at most pipeline.draw.DRAW_POINTS)
    cache: tuple | None = None  # (color mode, session version, draw, (M, 3) colors of the drawn points)
    progress: tuple[float, str] = (1.0, "")  # background preparation of the scan (fraction, stage)
    gui: dict = field(default_factory=dict, repr=False)  # the panels' handles, by name
    listeners: dict[str, list[Callable]] = field(default_factory=dict, repr=False)
    lock: threading.RLock = field(default_factory=threading.RLock)  # drawing state (cloud, cache, shown)
    actions: threading.Lock = field(default_factory=threading.Lock)  # one scene gesture at a time, in order

    @property
    def point_size(self) -> float:
        """Drawn point size: thinned drawings use bigger points, so the surface stays closed."""
        thinning = self.draw.thinning if self.draw is not None else 1.0
        return float(min(self.info.point_size * thinning, 0.05))

    def on(self, event: str, fn: Callable[[ClientView], object]) -> None:
        self.listeners.setdefault(event, []).append(fn)

    def emit(self, event: str) -> None:
        for fn in list(self.listeners.get(event, ())):
            fn(self)
