"""Orientation actions of one tab, mixed into app.controller.Controller: the scan file's up axis
and quarter turns (pipeline.orientation), kept per scan in project.json (Project.set_scan_rotation).
No GUI code."""

from __future__ import annotations

import numpy as np

from app.state import ClientView, ScanInfo
from pipeline.errors import ScanError


class OrientActions:
    """Needs `self.project`, `self.info`, `self.registry`, `self.views`, `self._infos`,
    `self._preparations`, `self._lock` and `self.fit_view` from the Controller."""

    def up_of(self, key: str) -> str | None:
        """The up axis whose turn the scan has now, or None for another rotation (after 90° turns)."""
        from pipeline.orientation import UP_AXES, up_rotation

        r = self.project.scan_rotation(key)
        return next((up for up in UP_AXES if np.allclose(up_rotation(up), r)), None)

    def set_up(self, view: ClientView, up: str) -> None:
        """The scan's file is `up`-up: turn it so that axis points up (kept in project.json)."""
        from pipeline.orientation import up_rotation

        self._turn(view, up_rotation(up))

    def rotate(self, view: ClientView, axis: str) -> None:
        """A quarter turn about x, y or z on top of the scan's rotation (kept in project.json)."""
        from pipeline.orientation import rotate90

        if view.key is None:
            raise ScanError("no scan loaded: pick a scan first, then turn it")
        self._turn(view, rotate90(axis) @ self.project.scan_rotation(view.key))

    def _turn(self, view: ClientView, rotation: np.ndarray) -> None:
        """Give the scan `rotation` (file -> y-up) everywhere: project.json, the shared session
        (labels and superpoints stay, they are per point), every tab's cloud, and a fresh
        preparation for Propose (its views were rendered the old way up)."""
        from pipeline.orientation import reorient

        key = view.key
        if key is None or view.info is None:
            raise ScanError("no scan loaded: pick a scan first, then turn it")
        self.project.set_scan_rotation(key, rotation)
        old = self.info(key)
        scan = reorient(old.scan, np.asarray(rotation) @ np.asarray(old.scan.rotation, np.float64).T)
        info = ScanInfo(scan, old.spacing)
        with self._lock:
            self._infos[key] = info
            self._preparations.pop(key, None)  # its views were rendered the old way up: prepare anew
        session = self.registry.loaded().get(key)
        if session is not None:
            with session.lock:
                session.scan = scan  # exports follow the new turn back to the file's coordinates
        for other in list(self.views.values()):
            if other.key == key:
                with other.lock:
                    other.info, other.cache = info, None
                other.emit("shown")
                other.emit("orientation")
                self.fit_view(other)
