"""Point colors of one tab: by part / instance / superpoint / rgb from the shared session, or
right (grey) / wrong (red) while reviewing. Pure numpy over the tab's state (no viser).

Colors are made for the drawn points only (`view.draw`, at most pipeline.draw.DRAW_POINTS of
the shown ones). After a plain edit only the drawn ones among the edited points are recolored:
the tab keeps the color array of the session version it last drew (`view.cache`), so a click
costs O(points of the superpoint), whatever the scan's size.
"""

from __future__ import annotations

import numpy as np

from pipeline import palette
from pipeline.draw import DRAW_POINTS, DrawSet, draw_set, recolor
from pipeline.scan import Scan


def initial_colors(scan: Scan, mode: str, idx: np.ndarray | None = None) -> np.ndarray:
    """Colors before the session exists: the scan's own labels (part / instance) or its rgb
    (of the points `idx`, default all)."""
    rgb = scan.rgb if idx is None else scan.rgb[idx]
    if scan.labeled and mode in ("part", "instance"):
        sem, ins = (scan.sem, scan.ins) if idx is None else (scan.sem[idx], scan.ins[idx])
        return palette.colorize(mode, rgb, sem, ins, np.zeros(len(rgb), np.int32), len(scan.parts))
    return rgb


def drawn(view) -> DrawSet:
    """The tab's drawn subset of its shown points (made here if the viewer has not drawn yet)."""
    n = view.info.scan.n
    if view.draw is None or view.draw.n != n:
        view.draw = draw_set(view.info.scan.xyz, DRAW_POINTS, None if len(view.shown) == n else view.shown)
    return view.draw


def view_colors(view) -> np.ndarray:
    """(M, 3) uint8 colors of the points the tab draws (view.draw.idx; app.state.ClientView)."""
    info, session, draw = view.info, view.session, drawn(view)
    if view.mode == "review" and view.review is not None:
        view.cache = None
        return np.where(view.review[draw.idx][:, None], palette.ERROR, palette.CORRECT).astype(np.uint8)
    if session is None:
        view.cache = None
        return initial_colors(info.scan, view.mode, draw.idx)
    with session.lock:
        return session_colors(view, session)


def session_colors(view, session) -> np.ndarray:
    """The drawn points' colors in the tab's mode, recoloring only the last change if it can."""
    mode = view.mode if view.mode in palette.COLOR_MODES else "part"
    cache, change, draw = view.cache, session.last_change, drawn(view)
    if cache is not None and cache[:3] == (mode, session.version, draw):
        return cache[3]
    rgb, labels, count = view.info.scan.rgb, session.superpoints.labels, len(session.parts)
    if (
        cache is not None
        and cache[0] == mode
        and cache[2] is draw
        and mode in ("part", "instance")
        and cache[1] == session.version - 1
        and change is not None
        and change.parts is None
        and change.superpoints is None
    ):
        colors = cache[3].copy()  # the array last sent may still be queued: never write into it
        recolor(colors, draw, change.idx,
                lambda p: palette.colorize(mode, rgb[p], session.sem[p], session.ins[p], labels[p], count))
    else:
        p = draw.idx
        colors = palette.colorize(mode, rgb[p], session.sem[p], session.ins[p], labels[p], count)
    view.cache = (mode, session.version, draw, colors)
    return colors
