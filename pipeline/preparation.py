"""Per-scan preparation (superpoints, then views) on a background thread, with progress.

A 2M-point scan takes seconds to prepare; the app shows the scan at once and lets the panel show
a progress bar meanwhile. Superpoints come first because clicking needs them; the views only
matter for Propose. One Preparation per scan; `superpoints()` and `scene()` block until ready.
"""

from __future__ import annotations

import threading
from typing import Callable, Sequence

from pipeline.scan import Scan
from pipeline.scene import Scene
from pipeline.superpoints import Superpoints
from pipeline.views import OFFICIAL_VIEWS, Views

Progress = Callable[[float, str], None]
# Share of the bar each stage fills: measured CPU seconds at 1M points (superpoints ~3 s,
# 10 views at 800x800 ~1.5 s).
SUPERPOINT_SHARE = 0.65


class Preparation:
    """Superpoints and views of one scan, computed on a daemon thread started at construction.

    `progress(fraction, text)` is called from that thread (fraction 0..1, 1.0 once at the end,
    also after a failure, whose error `superpoints()` / `scene()` then raise)."""

    def __init__(
        self,
        scan: Scan,
        progress: Progress | None = None,
        angles: Sequence[tuple[float, float]] = OFFICIAL_VIEWS,
        size: int = 800,
        reg: float = 0.05,
        views: bool = True,
    ) -> None:
        self.scan = scan
        self.fraction, self.text = 0.0, "waiting"
        self._progress = progress
        self._angles, self._size, self._reg, self._want_views = tuple(angles), size, reg, views
        self._superpoints: Superpoints | None = None
        self._views: Views | None = None
        self._error: BaseException | None = None
        self._sp_ready, self._done = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name="prepare scan", daemon=True)
        self._thread.start()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the thread to finish (an app closing must not leave torch running in it)."""
        return self._done.wait(timeout)

    def superpoints(self, timeout: float | None = None) -> Superpoints:
        if not self._sp_ready.wait(timeout):
            raise TimeoutError("superpoints are not ready yet")
        if self._superpoints is None:
            raise self._error  # type: ignore[misc]
        return self._superpoints

    def scene(self, timeout: float | None = None) -> Scene:
        """The scene (views and superpoints); renders the views now if they were not asked for."""
        if not self._done.wait(timeout):
            raise TimeoutError("the scan is still being prepared")
        if self._error is not None:
            raise self._error
        if self._views is None:
            from pipeline.views import render_views

            self._views = render_views(self.scan, angles=self._angles, size=self._size)
        return Scene(self.scan, self._views, self._superpoints)

    def _report(self, fraction: float, text: str) -> None:
        self.fraction, self.text = fraction, text
        if self._progress is not None:
            self._progress(fraction, text)

    def _run(self) -> None:
        from pipeline.apart import APART_ABOVE, cut_apart, prepare_superpoints
        from pipeline.superpoints import prepare_second_cut
        from pipeline.views import render_views

        try:
            share = SUPERPOINT_SHARE if self._want_views else 1.0
            # cut pursuit of a large scan in the cut worker process: it holds the GIL (~1.5 s CPU
            # at 2M points), which froze the server's clicks and websocket while a scan prepared
            self._superpoints = prepare_superpoints(self.scan, self._reg, progress=lambda f, t: self._report(share * f, t))
            self._sp_ready.set()
            try:  # a scan without normals: the prototype labels it on this cut too (Propose cuts it itself if this failed)
                prepare_second_cut(self.scan, cut_with=cut_apart if self.scan.n > APART_ABOVE else None)
            except Exception:  # noqa: BLE001 - the scan's own cut is ready; Propose meets any error itself
                pass
            if self._want_views:
                self._report(share, f"rendering {len(self._angles)} views")
                self._views = render_views(self.scan, angles=self._angles, size=self._size)
            self._report(1.0, "ready")
        except Exception as exc:  # noqa: BLE001 - handed to whoever waits for the result
            self._error = exc
            self._report(1.0, f"failed: {exc}")
        finally:
            self._sp_ready.set()
            self._done.set()
