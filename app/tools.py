"""The editing actions of one tab (click, rectangle, tools, parts, undo, granularity, hide /
isolate), mixed into app.controller.Controller. No GUI: each changes the tab's state or its
shared session and announces it with view.emit (the session announces label changes itself)."""

from __future__ import annotations

import numpy as np

from app.colors import drawn
from app.picking import Camera, pick_ray, select_rect
from app.state import ClientView
from pipeline.errors import ScanError

TOOLS = ("region", "paint", "erase", "remove", "pick", "merge", "split")  # region: the default click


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
        if view.tool == "region":
            return self.region_click(view, point, negative=erase)
        tool = "erase" if erase else view.tool
        if tool == "erase":
            session.erase([sp])
        elif tool == "remove":  # the whole instance under the click (a wrong proposal) in one click
            instance = session.instance_at(point)
            if instance >= 0:
                session.remove(instance)
                if view.active_instance == instance:
                    view.active_instance = None
                    view.emit("active")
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

    def region_click(self, view: ClientView, point: int, negative: bool = False) -> int:
        """Region tool: a click selects the whole region of the active instance's part around it
        (a click on another instance of the active part continues that one); a Ctrl-click takes
        the region under it out of the active instance (or, with none, out of the one under it). One undo step each (EditSession.region_click)."""
        session = view.session
        if not session.parts:
            raise ScanError(f"{view.key}: type the part names first, then click to select a part")
        under = session.instance_at(point)
        part = view.active_part
        if under >= 0 and int(session.sem[point]) == part and not negative and not view.fresh:
            view.active_instance = under  # continue the instance under the click (unless "New instance" was pressed)
        if negative and under >= 0 and session.next_instance(view.active_instance) != view.active_instance:
            view.active_instance, part = under, int(session.sem[point])  # no active instance: the one under it
        got = session.region_click(point, part, view.active_instance, negative=negative)
        if got >= 0:
            view.active_instance, view.fresh = got, False
        view.emit("active")
        return point

    def label_copies(self, view: ClientView) -> list[int]:
        """"Label copies": the active instance's repeats in the scan become instances of its part
        (one undo step, EditSession.repeat); the status line says how many were found."""
        session, instance = view.session, view.active_instance
        if session is None or instance is None or instance < 0 or not (session.ins == instance).any():
            self.set_status(view, "Label copies: label one instance first (it becomes the active one), then press it")
            return []
        ids = session.repeat(instance)
        found = f"{len(ids)} cop{'y' if len(ids) == 1 else 'ies'}" if ids else "no copies"
        self.set_status(view, f"**{view.key}**: Label copies found {found} of instance {instance}")
        return ids

    def pick(self, view: ClientView, origin, direction) -> int | None:
        """The drawn point under the ray (what the user sees; of a large scan a subsample), as a
        scan index: its superpoint then acts on every point."""
        draw = drawn(view)
        for factor in (1.0, 3.0):
            point = pick_ray(draw.xyz, origin, direction, factor * view.point_size, None, draw.sq_norms)
            if point is not None:
                return int(draw.idx[point])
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
            if view.tool not in ("paint", "region"):
                self.set_tool(view, "region")
            view.emit("active")

    def new_instance(self, view: ClientView) -> None:
        view.active_instance, view.fresh = None, True
        view.emit("active")

    def set_tool(self, view: ClientView, tool: str) -> None:
        view.tool, view.pending = tool, []
        view.emit("active")

    def set_mode(self, view: ClientView, mode: str) -> None:
        """Another coloring; during a review, choosing one leaves the review into it."""
        if view.review is not None and view.review_saved is not None:
            view.review_saved = (mode, view.review_saved[1])
            self.leave_review(view)
            return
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
        """Every point again, and the camera back on the whole scan (after isolate / worst part)."""
        if view.info is not None:
            self.show(view, np.arange(view.info.scan.n))
            self.fit_view(view)

    def fit_view(self, view: ClientView) -> None:
        """Frame the shown points inside the canvas the panel leaves free."""
        view.focus = None
        view.emit("frame")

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
