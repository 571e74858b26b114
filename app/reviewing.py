"""Review actions of one tab, mixed into app.controller.Controller: score a prediction (a file
of the project's predictions/ or exports/, an upload, or the labels being edited) against the
scan's own labels, color right / wrong, jump to the worst part, and leave the review again.
No GUI code; no path outside the project folder is ever read."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from app.state import ClientView
from pipeline.errors import ScanError
from pipeline.review import PREDICTION_SUFFIXES, read_prediction
from pipeline.scan import Scan

EDITED = "(labels being edited)"
FOLDERS = ("predictions", "exports")
SUFFIXES = PREDICTION_SUFFIXES  # label.npy, .npy, .npz, label JSON, labeled PLY


class ReviewActions:
    """Needs `self.project`, `self.show` and `self.fit_view` from the Controller."""

    def prediction_choices(self) -> tuple[str, ...]:
        """EDITED, then every label file under predictions/ and exports/ (relative paths)."""
        found = []
        for folder in FOLDERS:
            root = self.project.folder / folder
            if root.is_dir():
                found += [p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in SUFFIXES
                          and not p.name.endswith("_boxes.json")]
        return (EDITED,) + tuple(sorted(p.relative_to(self.project.folder).as_posix() for p in found))

    def review(self, view: ClientView, choice: str) -> list[tuple[str, float]]:
        """Review a choice of prediction_choices()."""
        scan = self._review_scan(view)
        if choice == EDITED:
            if view.session is None:
                raise ScanError(f"{view.key}: its session is still loading; review again in a moment")
            sem, ins = view.session.snapshot()[:2]
            return self._start_review(view, scan, sem, ins, "the labels being edited")
        path = (self.project.folder / choice).resolve()
        if not path.is_relative_to(self.project.folder.resolve()) or not path.is_file():
            raise ScanError(f"{choice}: no such file in the project's {' or '.join(FOLDERS)} folder; pick one from the list")
        return self._start_review(view, scan, *read_prediction(path, scan, display_name=choice), choice)

    def review_upload(self, view: ClientView, name: str, content: bytes) -> list[tuple[str, float]]:
        """Review a prediction file sent by the browser; it is read from a temporary copy that
        keeps the user's file name, and messages name that file."""
        scan = self._review_scan(view)
        name = Path(name).name
        if Path(name).suffix.lower() not in SUFFIXES:
            raise ScanError(f"upload {name}: a prediction is a {', '.join(SUFFIXES)} file of per-point part labels")
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            path.write_bytes(content)
            sem, ins = read_prediction(path, scan, display_name=f"upload {name}")
        return self._start_review(view, scan, sem, ins, f"upload {name}")

    def leave_review(self, view: ClientView) -> None:
        """Back to the coloring, shown points and camera from before the review."""
        if view.review is None:
            return
        mode, shown = view.review_saved or ("part", None)
        view.review, view.review_rows, view.review_of, view.mode = None, [], "", mode
        if shown is not None and view.info is not None and len(shown) != len(view.shown):
            self.show(view, shown)
        view.emit("colors")
        view.emit("review")  # the viewer puts the camera back, the panel clears its table
        view.review_saved = None

    def jump_worst(self, view: ClientView) -> None:
        """Isolate the worst part's ground-truth points and aim the camera at them."""
        scan = view.info.scan if view.info else None
        if not view.review_rows or scan is None:
            return
        idx = np.flatnonzero(scan.sem == scan.parts.index(view.review_rows[0][0]))
        self.show(view, idx)
        view.focus = idx
        view.emit("frame")

    def _review_scan(self, view: ClientView) -> Scan:
        info = view.info
        if info is None or not info.scan.labeled:
            raise ScanError(f"{view.key or 'no scan'}: review needs a loaded scan with its own (ground-truth) labels")
        return info.scan

    def _start_review(self, view: ClientView, scan: Scan, sem: np.ndarray, ins: np.ndarray | None, what: str) -> list:
        rows, view.review_miou = score(scan, sem, ins)
        if view.review is None:  # a second review keeps what to go back to
            view.review_saved = (view.mode, view.shown.copy())
        view.review, view.review_rows, view.review_of, view.mode = sem != scan.sem, rows, what, "review"
        view.emit("colors")
        view.emit("review")
        return rows


def score(scan: Scan, sem: np.ndarray, ins: np.ndarray | None = None) -> tuple[list[tuple[str, float, float | None]], float]:
    """pipeline.review.review as table rows: (part, IoU, AP50 or None) in percent, worst IoU
    first, and the mIoU."""
    from pipeline.review import review

    result = review(scan, sem, ins)
    ap50 = result.ap50 or {}
    rows = [(part, iou, ap50.get(part)) for part, iou in result.parts.items()]
    return sorted(rows, key=lambda r: r[1]), result.miou
