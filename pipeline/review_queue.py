"""The review queue (`partslip queue`, the app's Queue panel): every scan with its status, in review order.

Status of a scan: `unlabeled` (no prediction), `predicted`, `in review` (opened from the queue),
`pushed` (a person's labels for it are in the store), `stale` (its category has a newer prompt
than the one its prediction was made with; imported predictions never go stale). Orders:
`confidence` (default: lowest first), `iou` (worst part mIoU against the scan's own ground truth
first, where it has one), `active` (pipeline.active: what labeling it should teach the detector).
Scans to review come first, then unlabeled ones, then pushed ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

ORDERS = ("confidence", "iou", "active")
STATUSES = ("unlabeled", "predicted", "in review", "pushed", "stale")


@dataclass(frozen=True)
class QueueRow:
    scan: str
    category: str | None
    confidence: float | None
    status: str
    iou: float | None = None

    def to_json(self) -> dict:
        conf = None if self.confidence is None else round(self.confidence, 6)
        return {"scan": self.scan, "category": self.category, "confidence": conf, "status": self.status}


def status_of(row, pushed: bool, newest_version: int | None) -> str:
    """One scan's status from its prediction row (or None), whether a person's labels for it are
    in the store, and the newest prompt version of its category."""
    if pushed:
        return "pushed"
    if row is None:
        return "unlabeled"
    if row.source != "import" and (newest_version or 0) > (row.prompt_version or 0):
        return "stale"
    return row.status


def queue(project_folder: str | Path, order: str = "confidence", store=None) -> list[QueueRow]:
    """Every scan of the project, in review order."""
    from pipeline.batch import pushed_scans, scan_category
    from pipeline.errors import PartslipError
    from pipeline.project import Project
    from pipeline.store import Store

    if order not in ORDERS:
        raise PartslipError(f"--order {order}: use one of {', '.join(ORDERS)}")
    project = Project.open(project_folder)
    own = store is None
    store = Store(project) if own else store
    try:
        rows = {r.scan: r for r in store.predictions()}
        pushed = pushed_scans(store, project)
        newest: dict[str, int | None] = {}
        for version in store.prompt_versions(detector=project.detector):
            newest[version.category] = max(newest.get(version.category) or 0, version.version)
        out = []
        for path in project.scan_paths():
            row = rows.get(path.name)
            if row is not None:
                category = row.category
            else:
                try:
                    category = scan_category(path, project, load=False)  # cheap: the app lists often
                except PartslipError:
                    category = None
            status = status_of(row, path.name in pushed, newest.get(category))
            out.append(QueueRow(path.name, category, None if row is None else row.confidence, status,
                                None if row is None else row.iou))
        if order == "active":
            return _active(project, store, out)
    finally:
        if own:
            store.close()
    return sorted(out, key=lambda r: _key(r, order))


_GROUP = {"predicted": 0, "stale": 0, "in review": 0, "unlabeled": 1, "pushed": 2}


def _key(row: QueueRow, order: str) -> tuple:
    conf = 2.0 if row.confidence is None else row.confidence
    if order == "iou":
        return (_GROUP[row.status], 0 if row.iou is not None else 1, row.iou if row.iou is not None else 0.0, conf, row.scan)
    return (_GROUP[row.status], conf, row.scan)


def _active(project, store, rows: list[QueueRow]) -> list[QueueRow]:
    """Not-yet-pushed scans with a prediction descriptor, by pipeline.active.pick_order against the
    store's shapes (their scans' descriptors); then the rest in confidence order."""
    from pipeline.active import pick_order
    from pipeline.errors import PartslipError
    from pipeline.predictions import read_prediction

    desc: dict[str, np.ndarray] = {}
    for row in rows:
        try:
            d = read_prediction(project.folder, row.scan).descriptor if row.confidence is not None else None
        except PartslipError:
            d = None
        if d is not None:
            desc[row.scan] = d
    candidates = [r for r in rows if r.status != "pushed" and r.scan in desc]
    stored = [desc[r.scan] for r in rows if r.status == "pushed" and r.scan in desc]
    stored += _stored_descriptors(store, {r.scan for r in rows})
    rest = sorted((r for r in rows if r not in candidates), key=lambda r: _key(r, "confidence"))
    if not candidates:
        return rest
    # cost: pipeline.active.expected_clicks needs the superpoints; the descriptor keeps their
    # log count, so the doubt is spread evenly over them here
    costs = [float(np.exp(desc[r.scan][-4])) * (1.0 - (r.confidence or 0.0)) + 1.0 for r in candidates]
    order = pick_order(np.stack([desc[r.scan] for r in candidates]), np.stack(stored) if stored else None,
                       [r.confidence for r in candidates], costs=costs)
    return [candidates[i] for i in order] + rest


def _stored_descriptors(store, project_scans: set[str]) -> list[np.ndarray]:
    """Descriptors of stored shapes that are not scans of this project (pushed from elsewhere)."""
    from pipeline.active import shape_descriptor
    from pipeline.errors import PartslipError
    from pipeline.superpoints import compute_superpoints

    out = []
    for shape in store.shapes():
        if str(shape.source) in project_scans:
            continue
        try:
            scan = store.load_shape(shape.id)
        except PartslipError:
            continue
        out.append(shape_descriptor(scan, compute_superpoints(scan)))
    return out
