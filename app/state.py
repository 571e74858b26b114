"""Per-tab and per-scan state of the app (plain dataclasses; no viser, no actions).

A ClientView is one browser tab; panels subscribe to its events with `view.on(event, fn)` and
the controller announces them with `view.emit(event)` (the events are listed in app/controller.py).
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from app.editing import EditSession
from pipeline.scan import Scan


@dataclass
class ScanInfo:
    """What the app keeps per loaded scan besides its session: display geometry and picking scale."""

    scan: Scan
    spacing: float  # median nearest-neighbour distance (unit sphere)

    @functools.cached_property
    def sq_norms(self) -> np.ndarray:
        """|x|^2 per point, so a pick is two mat-vec products instead of an (N, 3) difference."""
        return np.einsum("ij,ij->i", self.scan.xyz, self.scan.xyz)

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
    tool: str = "paint"  # paint | erase | merge | split | pick
    pending: list[int] = field(default_factory=list)  # instances clicked for merge
    shown: np.ndarray | None = None  # indices of points on screen (hide / isolate)
    focus: np.ndarray | None = None  # points the camera should frame (None: the whole scan)
    review: np.ndarray | None = None  # (N,) bool wrong points when reviewing a prediction
    review_rows: list[tuple[str, float]] = field(default_factory=list)  # (part, IoU 0-1), worst first
    status: str = "No scan loaded."
    cloud: object | None = None
    cache: tuple[str, int, np.ndarray] | None = None  # (color mode, session version, (N, 3) colors)
    gui: dict = field(default_factory=dict)  # the panels' handles, by name
    listeners: dict[str, list[Callable]] = field(default_factory=dict)
    lock: threading.RLock = field(default_factory=threading.RLock)  # drawing state (cloud, cache, shown)
    actions: threading.Lock = field(default_factory=threading.Lock)  # one scene gesture at a time, in order

    def on(self, event: str, fn: Callable[[ClientView], object]) -> None:
        self.listeners.setdefault(event, []).append(fn)

    def emit(self, event: str) -> None:
        for fn in list(self.listeners.get(event, ())):
            fn(self)
