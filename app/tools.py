"""The editing actions of one tab (click, rectangle, tools, parts, undo, granularity, hide /
isolate), mixed into app.controller.Controller. No GUI: each changes the tab's state or its
shared session and announces it with view.emit (the session announces label changes itself)."""

from __future__ import annotations

import numpy as np

from app.picking import Camera, pick_ray, select_rect
from app.state import ClientView
from pipeline.errors import ScanError

TOOLS = ("paint", "erase", "pick", "merge", "split")


class ToolActions:
    """Needs `self.project` (for set_parts) and `self.set_status` from the Controller."""

    def click(self, view: ClientView, origin, direction, erase: bool = False) -> int | None:
        """Apply the active tool to the superpoint under a click ray; returns the picked point."""
        session, info = view.session, view.info
        if session is None or info is None:
            return None
        point = self.pick(view, origin, direction)
        if point is None:
            return None
        sp = session.superpoint_at(point)
        tool = "erase" if erase else view.tool
        if tool == "erase":
            session.erase([sp])
        elif tool == "pick":
            instance = session.instance_at(point)
            if instance >= 0:
                view.active_part, view.active_instance = int(session.sem[point]), instance
                view.emit("active")
        elif tool == "merge":
            instance = session.instance_at(point)
            if instance >= 0 and instance not in view.pending:
                view.pending.append(instance)
            if len(view.pending) == 2:
                session.merge(*view.pending)
                view.active_instance, view.pending = view.pending[0], []
                self.set_tool(view, "paint")
        elif tool == "split":
            instance = session.instance_at(point)
            if instance >= 0:
                session.split(instance)
                self.set_tool(view, "paint")
        else:
            if not session.parts:
                raise ScanError(f"{view.key}: type the part names first, then click to assign")
            view.active_instance = session.assign([sp], view.active_part, view.active_instance)
        return point

    def pick(self, view: ClientView, origin, direction) -> int | None:
        info = view.info
        shown = None
        if len(view.shown) < info.scan.n:
            shown = np.zeros(info.scan.n, bool)
            shown[view.shown] = True
        for factor in (1.0, 3.0):
            point = pick_ray(info.scan.xyz, origin, direction, factor * info.point_size, shown, info.sq_norms)
            if point is not None:
                return point
        return None

    def rectangle(self, view: ClientView, camera: Camera, screen_min, screen_max, erase: bool = False) -> int:
        """Assign (or erase) every superpoint with a visible point in the rectangle; returns their count."""
        session, info = view.session, view.info
        if session is None or info is None:
            return 0
        shown = np.zeros(info.scan.n, bool)
        shown[view.shown] = True
        points = select_rect(info.scan.xyz, camera, screen_min, screen_max, shown)
        sps = np.unique(session.superpoints.labels[points])
        if not len(sps):
            return 0
        if erase or view.tool == "erase":
            session.erase(sps)
        else:
            if not session.parts:
                raise ScanError(f"{view.key}: type the part names first, then select to assign")
            view.active_instance = session.assign(sps, view.active_part, view.active_instance)
        return int(len(sps))

    def set_parts(self, view: ClientView, text: str, category: str) -> tuple[str, ...]:
        parts = tuple(p.strip() for p in text.replace(";", ",").split(",") if p.strip())
        if category:
            parts = self.project.set_parts(category, parts)
        if view.session is not None:
            view.session.set_parts(parts)
        view.active_part = min(view.active_part, max(len(parts) - 1, 0))
        view.active_instance = None
        view.emit("parts")
        return parts

    def choose_part(self, view: ClientView, index: int) -> None:
        if view.session is not None and 0 <= index < len(view.session.parts):
            view.active_part, view.active_instance = index, None
            if view.tool != "paint":
                self.set_tool(view, "paint")
            view.emit("active")

    def new_instance(self, view: ClientView) -> None:
        view.active_instance = None
        view.emit("active")

    def set_tool(self, view: ClientView, tool: str) -> None:
        view.tool, view.pending = tool, []
        view.emit("active")

    def set_mode(self, view: ClientView, mode: str) -> None:
        view.mode = mode
        view.emit("colors")

    def undo(self, view: ClientView) -> None:
        if view.session is not None:
            view.session.undo()

    def redo(self, view: ClientView) -> None:
        if view.session is not None:
            view.session.redo()

    def granularity(self, view: ClientView, reg: float) -> bool:
        """Re-cut the superpoints; False when nothing changes."""
        session = view.session
        if session is None or abs(session.reg - reg) < 1e-9:
            return False
        session.set_granularity(reg)
        self.set_status(view, f"**{view.key}**: {session.superpoints.count} superpoints at granularity {reg:.2f}")
        return True

    def show(self, view: ClientView, shown: np.ndarray) -> None:
        """Hide / isolate / show all: the subset of points on screen."""
        with view.lock:
            view.shown = np.asarray(shown, dtype=np.int64)
        view.emit("shown")

    def show_all(self, view: ClientView) -> None:
        if view.info is not None:
            self.show(view, np.arange(view.info.scan.n))

    def hide(self, view: ClientView, part: str, isolate: bool) -> None:
        session = view.session
        if session is None or part not in session.parts:
            return
        j = session.parts.index(part)
        sem = session.snapshot()[0]
        mask = np.zeros(len(sem), bool)
        mask[view.shown] = True
        mask &= (sem == j) if isolate else (sem != j)
        self.show(view, np.flatnonzero(mask))
