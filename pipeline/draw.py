"""What the app draws of a large scan: a fixed subsample of its points, recolored by slot.

A browser canvas cannot show more points than it has pixels under the object (about 0.5 Mpx of
a 1080p canvas at the default framing, half of them facing away), so sending 2M points costs
transfer and GPU memory for nothing. The server keeps every point: picking, editing and saving
act on all of them; only the drawing is thinned. Colors of the drawn points are kept in one
(M, 3) array and an edit rewrites just the drawn ones among the points it changed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

DRAW_POINTS = 500_000


@dataclass(frozen=True, eq=False)
class DrawSet:
    idx: np.ndarray  # (M,) int64 sorted scan indices of the drawn points
    slot: np.ndarray  # (N,) int32 position of each scan point in `idx`, -1 = not drawn
    xyz: np.ndarray  # (M, 3) float32 the drawn points (what is sent, and what a click can hit)
    sq_norms: np.ndarray  # (M,) |xyz|^2, so picking a drawn point is two mat-vecs

    @property
    def m(self) -> int:
        return int(self.idx.size)

    @property
    def n(self) -> int:
        return int(self.slot.size)

    @property
    def thinning(self) -> float:
        """How much farther apart the drawn points are than the scan's (points lie on a surface)."""
        return float(np.sqrt(self.n / max(self.m, 1)))

    def drawn(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(slots, points) of the drawn ones among scan indices `points`."""
        slots = self.slot[np.asarray(points, dtype=np.int64)]
        keep = slots >= 0
        return slots[keep].astype(np.int64), np.asarray(points)[keep]


def draw_set(xyz: np.ndarray, limit: int = DRAW_POINTS, shown: np.ndarray | None = None, seed: int = 0) -> DrawSet:
    """Draw every one of `shown` (default: all points of `xyz`) up to `limit`, else a uniform
    random `limit` of them (seeded, so one scan always draws the same points).

    Random rather than voxel thinning: it costs one partial shuffle (about 40 ms at 2M points,
    where a voxel grid's sort costs several times that, inside the 2 s a load may take) and a
    scan's own sampling is already about uniform over its surface.
    """
    n = xyz.shape[0]
    candidates = np.arange(n, dtype=np.int64) if shown is None else np.asarray(shown, dtype=np.int64)
    if candidates.size > limit:
        candidates = np.sort(np.random.default_rng(seed).choice(candidates, limit, replace=False))
    slot = np.full(n, -1, np.int32)
    slot[candidates] = np.arange(candidates.size, dtype=np.int32)
    drawn = np.ascontiguousarray(xyz[candidates], dtype=np.float32)
    return DrawSet(candidates, slot, drawn, np.einsum("ij,ij->i", drawn, drawn))


def recolor(colors: np.ndarray, draw: DrawSet, points: np.ndarray, color_of: Callable[[np.ndarray], np.ndarray]) -> int:
    """Rewrite in place the drawn colors (M, 3) of the changed scan `points`; `color_of(points)`
    gives their new (len, 3) colors. Returns how many drawn points changed."""
    slots, which = draw.drawn(points)
    if slots.size:
        colors[slots] = color_of(which)
    return int(slots.size)
