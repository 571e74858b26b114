"""The viser labeling app, the orchestrator: the server, one tab per connecting client, the
scene's click / rectangle events, the point cloud, the camera and the two polling loops.

What the app does is app.controller (sessions and actions, no GUI); each panel of the GUI is a
module of app.panels that builds its controls and subscribes to the controller's events. Each
browser tab gets its own panel and its own point cloud (client.scene / client.gui); an edit
recolors every tab showing that scan by sending colors only.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import viser

from app import camera as cameras
from app.colors import view_colors
from app.controller import UPLOAD_LIMIT_BYTES, ClientView, Controller
from app.panels import build_all, guard
from app.picking import Camera
from pipeline.draw import DRAW_POINTS, draw_set

log = logging.getLogger("partslip.app")
STATUS_PERIOD_S = 2.0
REMEMBER_TIMEOUT_S = 3.0


class Studio:
    """The app over one project folder. `start()` binds the server; `stop()` ends it and the worker.
    Attributes it does not have (project, registry, info, views, ...) are the controller's."""

    def __init__(
        self,
        project_dir: str | Path,
        host: str = "127.0.0.1",
        port: int = 8080,
        detector: str | None = None,
        upload_limit: int = UPLOAD_LIMIT_BYTES,
        start_worker: bool = True,
    ) -> None:
        self.controller = Controller(project_dir, detector=detector, upload_limit=upload_limit)
        self.host, self.port = host, port
        self.want_worker = start_worker
        self.worker = None
        self.server: viser.ViserServer | None = None
        self._stop = threading.Event()
        self._panel_dirty = threading.Condition()
        self._panel_views: set[int] = set()

    def __getattr__(self, name: str):
        if name == "controller":  # not set yet: no recursion while unpickling or during __init__
            raise AttributeError(name)
        return getattr(self.controller, name)

    @property
    def upload_limit(self) -> int:
        return self.controller.upload_limit

    @upload_limit.setter
    def upload_limit(self, value: int) -> None:
        self.controller.upload_limit = value

    # ------------------------------------------------------------ lifecycle
    def start(self) -> Studio:
        self.server = viser.ViserServer(host=self.host, port=self.port, label="PartSLIP Studio", verbose=False)
        self.port = self.server.get_port()
        self.server.gui.configure_theme(show_share_button=False, control_width="large", brand_color=(40, 90, 160))
        self.server.scene.set_up_direction("+y")
        self.server.initial_camera.position = (1.15, 0.75, 1.6)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self.server.initial_camera.up = (0.0, 1.0, 0.0)
        self.server.on_client_connect(self._guard_connect(self._connect))
        self.server.on_client_disconnect(lambda client: self.controller.views.pop(client.client_id, None))
        self.server.scene.on_click()(self._on_click)
        self.server.scene.on_click(modifier="cmd/ctrl")(self._on_erase_click)
        self.server.scene.on_rect_select(modifier="shift")(self._on_rect)
        if self.want_worker:
            self._start_worker()
        threading.Thread(target=self._status_loop, name="store status", daemon=True).start()
        threading.Thread(target=self._panel_loop, name="panel refresh", daemon=True).start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.controller.registry.flush()
        if self.worker is not None:
            self.worker.terminate()
            try:
                self.worker.wait(timeout=10)
            except Exception:  # noqa: BLE001 - a stuck worker is killed, not waited on forever
                self.worker.kill()
            self.worker = None
        self.controller.close()
        if self.server is not None:
            self.server.stop()

    def _start_worker(self) -> None:
        try:
            from pipeline.worker import start_worker
        except ImportError:
            log.warning("pipeline.worker is not available: pushes are stored but tuning waits for `partslip worker`")
            return
        self.worker = start_worker(self.controller.project.folder)

    # ------------------------------------------------------------ a tab
    def _connect(self, client: viser.ClientHandle) -> None:
        view = self.controller.add_view(client.client_id, client)
        # The cloud and camera listen first, so a panel redrawing on the same event sees the new scan.
        view.on("scan", self._draw_scan)
        view.on("session", self.recolor)
        view.on("colors", self.recolor)
        view.on("shown", self.reshow)
        view.on("edit", self._edited)
        view.on("frame", self._frame)
        view.on("review", self._review_camera)
        client.camera.on_update(lambda camera: guard(view, self._camera_reported, view))
        view.on("scan", self._remember)
        build_all(self.controller, view)
        client.gui.add_html(cameras.CSS_PROBE)  # tells the page's CSS size (app.camera)
        # Ask the browser which scan it showed before a reload; viser reads the answer only
        # after this connect handler returns, so the first load runs in its own thread.
        threading.Thread(target=self._first_load, args=(view,), name="first load", daemon=True).start()

    def _first_load(self, view: ClientView) -> None:
        keys = self.controller.scan_keys()
        view.css = self._css_size(view)
        if keys:
            remembered = self._remembered(view)
            if view.key is None:  # unless the user opened a scan meanwhile (load checks again, under the tab's lock)
                guard(view, lambda: self.controller.load(view, remembered if remembered in keys else keys[0], first=True))

    def _storage_key(self) -> str:
        return f"partslip-scan:{self.controller.project.folder}"

    def _remember(self, view: ClientView) -> None:
        """The browser keeps which scan it shows (localStorage), so a reload opens that one."""
        if view.client.client_id in self.controller.views:  # not after the tab went
            view.client.local_storage.set_item(self._storage_key(), view.key)

    def _remembered(self, view: ClientView) -> str | None:
        try:
            return view.client.local_storage.get_item(self._storage_key(), timeout=REMEMBER_TIMEOUT_S)
        except (RuntimeError, TimeoutError):  # storage blocked, or an old client: the first scan
            return None

    def _guard_connect(self, fn):
        @functools.wraps(fn)
        def wrapper(client):
            try:
                fn(client)
            except Exception:  # noqa: BLE001
                log.error("building the panel failed:\n%s", traceback.format_exc())

        return wrapper

    # ------------------------------------------------------------ the point cloud and camera
    def _draw_scan(self, view: ClientView) -> None:
        """A new scan: send its points (a subsample of a large one), then frame it."""
        t0 = time.perf_counter()
        self.reshow(view)
        log.info("load %s: scan sent in %.0f ms", view.key, 1000 * (time.perf_counter() - t0))
        self._frame_camera(view)

    def _frame_camera(self, view: ClientView) -> None:
        """Fit what the tab shows (view.focus, else the shown points) inside the free canvas."""
        idx = view.focus if view.focus is not None and len(view.focus) else view.shown
        xyz = view.info.scan.xyz if len(idx) == view.info.scan.n else view.info.scan.xyz[idx]
        view.fitted = cameras.fit(view.client.camera, xyz, view.css)

    def _frame(self, view: ClientView) -> None:
        if view.info is not None:
            self._frame_camera(view)

    def _camera_reported(self, view: ClientView) -> None:
        """Fit again when the last fit guessed the canvas (the first report arrives after the first
        load; the page's CSS size a little later) or the canvas changed size while the camera was
        still where the fit put it."""
        if view.fitted is None or view.info is None:
            return
        position, canvas = view.fitted
        now = cameras.canvas_of(view.client.camera, view.css)
        if not now.reported:
            return
        resized = (now.width, now.height) != (canvas.width, canvas.height)
        if view.css is None or resized:
            view.css = self._css_size(view)
            now = cameras.canvas_of(view.client.camera, view.css)
        untouched = np.allclose(view.client.camera.position, position, atol=1e-4)
        rescaled = abs(now.scale - canvas.scale) > 1e-3
        if not canvas.reported or (untouched and (resized or rescaled)):
            self._frame_camera(view)

    def _css_size(self, view: ClientView) -> tuple[float, float] | None:
        try:
            return cameras.parse_css(view.client.local_storage.get_item(cameras.CSS_KEY, timeout=REMEMBER_TIMEOUT_S))
        except (RuntimeError, TimeoutError):
            return None

    def _review_camera(self, view: ClientView) -> None:
        """Keep the camera from before a review; put it back when the review ends."""
        cam = view.client.camera
        if view.review is not None and view.camera_saved is None:
            try:
                view.camera_saved = (cam.position.copy(), cam.look_at.copy(), cam.up_direction.copy())
            except AssertionError:  # no camera reported yet: nothing to go back to
                view.camera_saved = None
        elif view.review is None and view.camera_saved is not None:
            position, look_at, up = view.camera_saved
            view.camera_saved = None
            cam.look_at = tuple(look_at)
            cam.position = tuple(position)  # viser moves look_at along with the position...
            cam.look_at = tuple(look_at)  # ...so aim again
            cam.up_direction = tuple(up)

    def recolor(self, view: ClientView) -> None:
        with view.lock:
            if view.cloud is not None and view.info is not None:
                view.cloud.colors = view_colors(view)

    def reshow(self, view: ClientView) -> None:
        """Send the shown subset of points again (positions change, so not colors only); of a
        large scan at most DRAW_POINTS of them are drawn (pipeline.draw), clicks still act on all."""
        with view.lock:
            xyz = view.info.scan.xyz
            view.draw = draw_set(xyz, DRAW_POINTS, None if len(view.shown) == len(xyz) else view.shown)
            view.cloud = view.client.scene.add_point_cloud(
                "/scan",
                view.draw.xyz,
                view_colors(view),
                point_size=view.point_size,
                point_shape="circle",
                point_shading="flat",
            )

    def _edited(self, view: ClientView) -> None:
        """Recolor now; the legend and undo buttons follow in the panel thread, so a click's
        latency is the recolor only."""
        self.recolor(view)
        with self._panel_dirty:
            self._panel_views.add(view.client.client_id)
            self._panel_dirty.notify()

    # ------------------------------------------------------------ polling loops
    def _panel_loop(self) -> None:
        while not self._stop.is_set():
            with self._panel_dirty:
                while not self._panel_views and not self._stop.is_set():
                    self._panel_dirty.wait(0.5)
                ids, self._panel_views = self._panel_views, set()
            for client_id in ids:
                view = self.controller.views.get(client_id)
                if view is not None and view.gui:
                    try:
                        view.emit("labels")
                    except Exception:  # noqa: BLE001 - a closed tab must not stop the loop
                        log.debug("panel refresh failed:\n%s", traceback.format_exc())

    def _status_loop(self) -> None:
        while not self._stop.wait(STATUS_PERIOD_S):
            for view in list(self.controller.views.values()):
                try:
                    view.emit("store")
                except Exception:  # noqa: BLE001 - a status refresh must never kill the loop
                    log.debug("store status refresh failed:\n%s", traceback.format_exc())

    # ------------------------------------------------------------ scene events
    def _view_of(self, event) -> ClientView | None:
        return self.controller.views.get(event.client.client_id)

    def _on_click(self, event) -> None:
        view = self._view_of(event)
        if view is not None:
            with view.actions:
                guard(view, self.controller.click, view, event.ray_origin, event.ray_direction)

    def _on_erase_click(self, event) -> None:
        view = self._view_of(event)
        if view is not None:
            with view.actions:
                guard(view, self.controller.click, view, event.ray_origin, event.ray_direction, True)

    def _on_rect(self, event) -> None:
        view = self._view_of(event)
        if view is None:
            return
        cam = event.client.camera
        camera = Camera.from_wxyz(cam.position, cam.wxyz, cam.fov, cam.aspect)
        with view.actions:
            guard(view, self.controller.rectangle, view, camera, event.screen_min, event.screen_max)
