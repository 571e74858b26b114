"""Review-queue actions of one tab, mixed into app.controller.Controller: list the project's
predictions in review order (pipeline.review_queue), open the next one as the proposal, accept
it as it is. No GUI code."""

from __future__ import annotations

from app.state import ClientView
from pipeline.errors import ScanError


class QueueActions:
    """Needs `self.project`, `self.registry`, `self._store`, `self.load`, `self.push` and
    `self.emit_all` from the Controller."""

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
        session = self.registry.get(key)  # the shared session (waits for the scan's superpoints)
        session.set_segmentation(to_segmentation(prediction), name="queue")
        self._store().set_prediction_status(key, "in review")
        view.emit("scans")  # the scan list shows the opened scan
        self.emit_all("queue")
        return key

    def accept(self, view: ClientView) -> object:
        """Push the scan as it is (the prediction, or what the user made of it)."""
        shape_id = self.push(view)
        self.emit_all("queue")
        return shape_id
