"""What the app does, without any GUI: per-scan edit sessions and one method per user action.

State lives on the server: one EditSession per scan (app.editing), shared by every tab that opens
it, so a reload loses nothing and two tabs see each other's edits in order. Each tab is a
ClientView (which scan, which part and tool, which points are shown). Actions change that state
and announce it with `view.emit(event)`; the viewer (app/server.py) and the panels
(app/panels/*) subscribe with `view.on(event, fn)` and redraw themselves. Panels import this
module, never the reverse. Events, each called with the ClientView:

    scan     a scan is shown (cloud replaced, camera framed, panels reset)
    session  its edit session is attached (everything about labels and parts redraws)
    edit     the session's labels changed (recolor now; called in the editing thread)
    labels   the same, coalesced by the viewer's panel thread (legends, undo buttons)
    parts    the part list changed        active  active part / instance / tool changed
    colors   color mode or review changed shown   the shown subset changed (hide / isolate)
    frame    aim the camera at view.focus (None = the whole scan)
    status   view.status changed          store   the store changed (push, polling)
    scans    the project's scan list changed (upload, push)
    review   view.review_rows changed
    queue    the review queue changed (a scan opened from it, accepted, pushed)
"""

from __future__ import annotations

import functools
import json
import logging
import threading
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from app.editing import EditSession, SessionRegistry
from app.picking import point_spacing
from app.state import ClientView, ScanInfo
from app.tools import ToolActions
from pipeline.errors import PartslipError, ScanError
from pipeline.formats import load_scan, read_label_npy
from pipeline.project import Project
from pipeline.scan import Scan

log = logging.getLogger("partslip.app")
UPLOAD_LIMIT_BYTES = 200 * 1024 * 1024
DEFAULT_REG = 0.05


class Controller(ToolActions):
    """Sessions, scans, store, detector and the actions over one project folder."""

    def __init__(self, project_dir: str | Path, detector: str | None = None, upload_limit: int = UPLOAD_LIMIT_BYTES) -> None:
        self.project = Project.open(project_dir)
        self.detector_spec = detector or self.project.detector
        self.upload_limit = upload_limit
        self.views: dict[int, ClientView] = {}
        self.registry = SessionRegistry(self._make_session)
        self._infos: dict[str, ScanInfo] = {}
        self._scenes: dict[str, object] = {}
        self._scene_locks: dict[str, threading.Lock] = {}
        self._detector = None
        self._store_handle = None
        self._lock = threading.RLock()

    def close(self) -> None:
        self.registry.flush()
        if self._store_handle is not None:
            self._store_handle.close()

    def add_view(self, client_id: int, client: object) -> ClientView:
        view = ClientView(client)
        self.views[client_id] = view
        return view

    def emit_all(self, event: str) -> None:
        for view in list(self.views.values()):
            view.emit(event)

    # ------------------------------------------------------------ scans and sessions
    def scan_keys(self) -> list[str]:
        return [p.name for p in self.project.scan_paths()]

    def scan_status(self, key: str, pushed: set[str] | None = None) -> str:
        """pushed (in the store), edited (has an autosave), new."""
        if key in (self.pushed_sources() if pushed is None else pushed):
            return "pushed"
        if (self.project.autosave_dir / f"{key}.npz").exists():
            return "edited"
        return "new"

    def scan_statuses(self) -> list[tuple[str, str]]:
        pushed = self.pushed_sources()
        return [(k, self.scan_status(k, pushed)) for k in self.scan_keys()]

    def pushed_sources(self) -> set[str]:
        try:
            return {str(s.source) for s in self._store().shapes()}
        except (ImportError, PartslipError):
            return set()

    def categories(self) -> tuple[str, ...]:
        return tuple(sorted(set(_meta()) | set(self.project.categories)))

    def suggested_parts(self, category: str) -> tuple[str, ...]:
        return tuple(self.project.parts(category) or _meta().get(category, ()))

    def info(self, key: str) -> ScanInfo:
        with self._lock:
            if key in self._infos:
                return self._infos[key]
        path = self.project.scans_dir / key
        if not path.exists():
            raise ScanError(f"{path}: no such scan in the project; pick one from the list or upload it")
        scan = load_scan(path)
        info = ScanInfo(scan, point_spacing(scan.xyz))
        with self._lock:
            return self._infos.setdefault(key, info)

    def _make_session(self, key: str) -> EditSession:
        from pipeline.superpoints import compute_superpoints

        scan = self.info(key).scan
        parts = scan.parts or (self.project.parts(scan.category) if scan.category else None) or ()
        session = EditSession(
            scan,
            compute_superpoints(scan, reg=DEFAULT_REG),
            parts=parts,
            reg=DEFAULT_REG,
            autosave_path=self.project.autosave_dir / f"{key}.npz",
            labels=(scan.sem, scan.ins) if scan.labeled else None,
        )
        session.on_change(lambda s, key=key: self.session_changed(key))
        return session

    def session_changed(self, key: str) -> None:
        for view in list(self.views.values()):
            if view.key == key and view.session is not None:
                view.emit("edit")

    def scene_for(self, key: str):
        """pipeline.scene.prepare once per scan (views + superpoints), cached."""
        from pipeline.scene import prepare

        with self._lock:
            gate = self._scene_locks.setdefault(key, threading.Lock())
        with gate:
            if key not in self._scenes:
                self._scenes[key] = prepare(self.info(key).scan)
            return self._scenes[key]

    def detector(self):
        from pipeline.detectors import load_detector

        with self._lock:
            if self._detector is None or self._detector.spec != self.detector_spec:
                self._detector = load_detector(self.detector_spec)
            return self._detector

    def _store(self):
        """One Store per app (it serializes its own transactions), opened on first use."""
        from pipeline.store import Store

        with self._lock:
            if self._store_handle is None:
                self._store_handle = Store(self.project)
            return self._store_handle

    # ------------------------------------------------------------ actions: scans
    def set_status(self, view: ClientView, text: str) -> None:
        view.status = text
        view.emit("status")

    def load(self, view: ClientView, key: str) -> None:
        """Show the scan at once (its own labels or colors), then attach the shared session."""
        info = self.info(key)
        with view.lock:
            view.key, view.info, view.session, view.review, view.review_rows = key, info, None, None, []
            view.cache = None  # colors of the previous scan: its version number may equal this one's
            view.shown, view.focus = np.arange(info.scan.n), None
            view.active_instance, view.pending = None, []
            if info.scan.category:
                view.category = info.scan.category
        view.emit("scan")
        self.set_status(view, f"**{key}**: {info.scan.n:,} points; computing superpoints...")
        session = self.registry.get(key)
        with view.lock:
            if view.key != key:
                return
            view.session = session
        view.emit("session")
        notes = "; ".join(info.scan.notices)
        self.set_status(view, f"**{key}**: {info.scan.n:,} points, {session.superpoints.count} superpoints" + (f" ({notes})" if notes else ""))

    def upload(self, view: ClientView, name: str, content: bytes) -> str:
        """Save an uploaded scan into scans/ when it loads; a bad file changes nothing."""
        import tempfile

        from pipeline.atomic import atomic_write_bytes

        name = Path(name).name
        if not name or name.startswith("."):
            raise ScanError(f"upload {name!r}: the file needs a plain name such as chair.ply")
        if len(content) > self.upload_limit:
            raise ScanError(
                f"upload {name}: {len(content) / 2**20:.0f} MiB is above the {self.upload_limit / 2**20:.0f} MiB limit;"
                " copy it into the project's scans/ folder instead"
            )
        target = self.project.scans_dir / name
        if target.exists():
            raise ScanError(f"upload {name}: a scan of that name is already in the project; rename the file")
        with tempfile.TemporaryDirectory() as tmp:
            probe = Path(tmp) / name
            probe.write_bytes(content)
            scan = load_scan(probe)  # raises ScanError for unreadable files: nothing is saved
        atomic_write_bytes(target, content)
        with self._lock:
            self._infos[name] = ScanInfo(scan, point_spacing(scan.xyz))
        self.emit_all("scans")
        self.load(view, name)
        return name

    # ------------------------------------------------------------ actions: propose, store, export, review
    def propose(self, view: ClientView, progress: Callable[[float, str], None] = lambda f, s: None):
        """Run detection + lifting with the project's detector and the category's newest prompt."""
        from pipeline.scene import propose

        session, category = view.session, view.category
        if session is None:
            raise ScanError("no scan loaded: pick a scan first, then Propose")
        if not session.parts:
            raise ScanError(f"{view.key}: type the part names first, then Propose")
        progress(0.05, "rendering views and superpoints")
        scene = self.scene_for(view.key)
        progress(0.4, f"loading detector {self.detector_spec}")
        detector = self.detector()
        newest = self._store().newest_prompt(category, self.detector_spec) if category else None
        version, prompt = newest if newest else (None, None)
        progress(0.55, f"detecting and lifting (prompt {'v' + str(version) if version is not None else 'none'})")
        detections, segmentation = propose(scene, session.parts, detector, prompt)
        session.set_segmentation(segmentation)
        view.active_instance = None
        progress(1.0, f"{segmentation.instances} instances from {detections.m} boxes")
        return detections, segmentation, version

    def push(self, view: ClientView) -> object:
        session, category = view.session, view.category
        if session is None:
            raise ScanError("no scan loaded: pick a scan, label it, then Push")
        if not category:
            raise ScanError(f"{view.key}: choose a category before pushing, so the store knows what to tune")
        scan = replace(session.labeled_scan(), category=category)
        shape_id = self._store().push(scan, category, source=view.key)
        self.emit_all("scans")
        self.emit_all("store")
        return shape_id

    # ------------------------------------------------------------ actions: the review queue (pipeline.review_queue)
    def queue_rows(self, order: str = "confidence") -> list:
        from pipeline.review_queue import queue

        return queue(self.project.folder, order, store=self._store())

    def queue_next(self, view: ClientView, order: str = "confidence") -> str:
        """Open the next scan to review with its prediction as the proposal (one undo step)."""
        from pipeline.predictions import read_prediction, to_segmentation

        rows = [r for r in self.queue_rows(order) if r.status in ("predicted", "stale", "in review") and r.scan != view.key]
        rows = [r for r in rows if r.status != "in review"] or rows  # ones nobody opened yet first
        if not rows:
            raise ScanError("the review queue is empty: `partslip label --project DIR` proposes the project's scans")
        key = rows[0].scan
        prediction = read_prediction(self.project.folder, key)
        self.load(view, key)
        if prediction.category:
            view.category = prediction.category
        view.session.set_segmentation(to_segmentation(prediction), name="queue")
        self._store().set_prediction_status(key, "in review")
        view.emit("scans")  # the scan list shows the opened scan
        self.emit_all("queue")
        return key

    def accept(self, view: ClientView) -> object:
        """Push the scan as it is (the prediction, or what the user made of it)."""
        shape_id = self.push(view)
        self.emit_all("queue")
        return shape_id

    def export(self, out_dir: Path, keys: list[str]) -> list[Path]:
        """Write label.npy, PLY and label JSON (original coordinates) plus the COCO boxes of the
        rendered views, for each scan with its current working labels."""
        from pipeline.boxes import write_coco
        from pipeline.export import export_all

        written: list[Path] = []
        for key in keys:
            scan = self.registry.get(key).labeled_scan()
            stem = Path(key).stem
            written += export_all(scan, out_dir / stem)
            written.append(write_coco(scan, self.scene_for(key).views, out_dir, stem=stem))
        return written

    def review(self, view: ClientView, prediction: Path) -> list[tuple[str, float]]:
        """Compare a prediction file with the loaded scan's ground truth; color errors; per-part IoU."""
        info = view.info
        if info is None or not info.scan.labeled:
            raise ScanError("review needs a loaded scan with ground-truth labels")
        pred_sem = read_prediction(prediction, info.scan.n)
        rows = compare(info.scan, pred_sem)
        view.review, view.review_rows, view.mode = pred_sem != info.scan.sem, rows, "review"
        view.emit("colors")
        view.emit("review")
        return rows

    def jump_worst(self, view: ClientView) -> None:
        """Isolate the worst part's ground-truth points and aim the camera at them."""
        scan = view.info.scan if view.info else None
        if not view.review_rows or scan is None:
            return
        idx = np.flatnonzero(scan.sem == scan.parts.index(view.review_rows[0][0]))
        self.show(view, idx)
        view.focus = idx
        view.emit("frame")


def compare(scan: Scan, pred_sem: np.ndarray) -> list[tuple[str, float]]:
    """Per-part IoU (0-1) of predicted part labels against the scan's own, worst first."""
    gt, rows = scan.sem, []
    for j, name in enumerate(scan.parts):
        inter = int(((pred_sem == j) & (gt == j)).sum())
        union = int(((pred_sem == j) | (gt == j)).sum())
        if union:
            rows.append((name, inter / union))
    return sorted(rows, key=lambda r: r[1])


def read_prediction(path: Path, n: int) -> np.ndarray:
    """Per-point part labels from label.npy (dict with semantic_seg), .npz (sem) or a plain .npy.
    Nothing is unpickled but numpy arrays and plain containers (pipeline.formats.read_label_npy)."""
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"{path}: no such prediction file; give the path of a label.npy or .npz")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                sem = z["sem"] if "sem" in z else z["semantic_seg"]
        except (OSError, ValueError, KeyError) as exc:
            raise ScanError(f"{path}: cannot read per-point labels ({exc}); give label.npy or an .npz with 'sem'") from None
    else:
        sem = read_label_npy(path)["semantic_seg"]
    sem = np.asarray(sem).astype(np.int32).ravel()
    if sem.shape != (n,):
        raise ScanError(f"{path}: {sem.shape[0]} labels for a scan of {n} points; is it the prediction of this scan?")
    return sem


@functools.lru_cache(maxsize=1)
def _meta() -> dict[str, list[str]]:
    return json.loads((Path(__file__).resolve().parents[1] / "pipeline" / "data" / "partnete_meta.json").read_text())
