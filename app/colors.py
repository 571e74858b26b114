"""Point colors of one tab: by part / instance / superpoint / rgb from the shared session, or
right (grey) / wrong (red) while reviewing. Pure numpy over the tab's state (no viser).

After a plain edit only the edited points are recolored: the tab keeps the full color array of
the session version it last drew (`view.cache`), so a click costs O(points of the superpoint).
"""

from __future__ import annotations

import numpy as np

from pipeline import palette
from pipeline.scan import Scan


def initial_colors(scan: Scan, mode: str) -> np.ndarray:
    """Colors before the session exists: the scan's own labels (part / instance) or its rgb."""
    if scan.labeled and mode in ("part", "instance"):
        zeros = np.zeros(scan.n, np.int32)
        return palette.colorize(mode, scan.rgb, scan.sem, scan.ins, zeros, len(scan.parts))
    return scan.rgb


def view_colors(view) -> np.ndarray:
    """(len(view.shown), 3) uint8 colors of the points the tab shows (app.controller.ClientView)."""
    info, session = view.info, view.session
    if view.mode == "review" and view.review is not None:
        view.cache = None
        out = np.where(view.review[:, None], palette.ERROR, palette.CORRECT).astype(np.uint8)
    elif session is None:
        view.cache = None
        out = initial_colors(info.scan, view.mode)
    else:
        with session.lock:
            out = session_colors(view, session)
    return out if len(view.shown) == info.scan.n else out[view.shown]


def session_colors(view, session) -> np.ndarray:
    """All N colors of the session in the tab's mode, recoloring only the last change if it can."""
    mode = view.mode if view.mode in palette.COLOR_MODES else "part"
    cache, change = view.cache, session.last_change
    if cache is not None and cache[0] == mode and cache[1] == session.version:
        return cache[2]
    rgb = view.info.scan.rgb
    if (
        cache is not None
        and cache[0] == mode
        and mode in ("part", "instance")
        and cache[1] == session.version - 1
        and change is not None
        and change.parts is None
        and change.superpoints is None
    ):
        colors, idx = cache[2].copy(), change.idx
        colors[idx] = palette.colorize(
            mode, rgb[idx], session.sem[idx], session.ins[idx], session.superpoints.labels[idx], len(session.parts)
        )
    else:
        colors = palette.colorize(mode, rgb, session.sem, session.ins, session.superpoints.labels, len(session.parts))
    view.cache = (mode, session.version, colors)
    return colors
