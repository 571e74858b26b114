"""Propose and Edit panels: Propose (progress, stage), color mode, tools, undo / redo,
granularity, hide / isolate / show all."""

from __future__ import annotations

import threading

import viser

from app.controller import DEFAULT_REG
from app.tools import TOOLS
from app.panels import bind, escape
from pipeline.errors import PartslipError
from pipeline import palette

GRANULARITY = (0.01, 0.3)  # cut-pursuit regularization range of the slider


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Propose"):
        g["propose"] = gui.add_button("Propose", icon=viser.Icon.WAND, color="blue")
        g["progress"] = gui.add_progress_bar(0.0, visible=False)
        g["stage"] = gui.add_markdown("")
        g["color"] = gui.add_dropdown("Color by", palette.COLOR_MODES, initial_value="part")
    with gui.add_folder("Edit"):
        g["tool"] = gui.add_button_group("Tool", TOOLS)
        g["help"] = gui.add_markdown(
            "**Region** (default): click = the whole instance of the active part under the click; more clicks add to it;"
            " Ctrl+click = take the region under the click out of it. *New instance* starts the next one."
            " **Paint**: click = one superpoint, Ctrl+click = erase it. **Remove**: click = unlabel the whole instance"
            " under it (a wrong proposal). Shift+drag: a rectangle."
        )
        g["copies"] = gui.add_button("Label copies", icon=viser.Icon.COPY,
                                     hint="label the places where the active instance's shape repeats (legs, mirrored doors, knobs) as new instances of its part")
        g["undo"] = gui.add_button("Undo", icon=viser.Icon.ARROW_BACK_UP, disabled=True)
        g["redo"] = gui.add_button("Redo", icon=viser.Icon.ARROW_FORWARD_UP, disabled=True)
        g["granularity"] = gui.add_slider("Granularity", GRANULARITY[0], GRANULARITY[1], 0.01, DEFAULT_REG,
                                          hint="cut-pursuit regularization: larger = coarser superpoints")
        g["hide_part"] = gui.add_dropdown("Part", ("(none)",))
        g["hide"] = gui.add_button("Hide part")
        g["isolate"] = gui.add_button("Isolate part")
        g["show_all"] = gui.add_button("Show all")
        g["fit"] = gui.add_button("Fit view", icon=viser.Icon.FOCUS_CENTERED, hint="frame the shown points (key F)")

    def propose() -> None:
        bar, stage = g["progress"], g["stage"]
        bar.visible, bar.value, bar.animated = True, 0.0, True

        def progress(fraction: float, what: str) -> None:
            bar.value = 100.0 * fraction
            stage.content = f"Propose: {what}"

        try:
            _, segmentation, version = controller.propose(view, progress)
            stage.content = (
                f"Proposed {segmentation.instances} instances with {controller.detector_spec}"
                f" (prompt {'v' + str(version) if version is not None else 'untuned'})."
            )
        except PartslipError as e:  # the panel says it stopped, not the stage it stopped in; the notification says why
            stage.content = f"Propose stopped: {escape(str(e))}"
            raise
        finally:
            bar.animated, bar.visible = False, False

    recutting = threading.Lock()  # one re-cut at a time per tab
    wanted: dict[str, float | None] = {"reg": None}  # the newest slider value not yet cut
    shown = {"reg": DEFAULT_REG}  # the granularity the slider shows: a refresh moves it only when the session's changed

    def granularity() -> None:
        """Re-cut in a thread of its own (seconds on a 2M-point scan): the tab's clicks and
        controls go on meanwhile, and slider moves during a cut collapse to the last one."""
        reg = g["granularity"].value
        if view.session is None or (wanted["reg"] is None and abs(view.session.reg - reg) < 1e-9):
            return
        wanted["reg"] = reg
        threading.Thread(target=bind(view, recut), name="granularity", daemon=True).start()

    def recut() -> None:
        with recutting:
            reg = wanted["reg"]
            if reg is None:  # an earlier thread has cut the newest value
                return
            note = view.client.add_notification("Re-cutting superpoints", f"regularization {reg:.2f}; clicks go on meanwhile",
                                                loading=True, with_close_button=False)
            try:
                shown["reg"] = reg
                controller.granularity(view, reg)
            finally:
                note.remove()
                if wanted["reg"] == reg:
                    wanted["reg"] = None

    g["propose"].on_click(bind(view, propose))
    g["color"].on_update(bind(view, lambda: controller.set_mode(view, g["color"].value)))
    g["tool"].on_click(bind(view, lambda: controller.set_tool(view, g["tool"].value)))
    g["copies"].on_click(bind(view, lambda: controller.label_copies(view)))
    g["undo"].on_click(bind(view, lambda: controller.undo(view)))
    g["redo"].on_click(bind(view, lambda: controller.redo(view)))
    g["granularity"].on_update(bind(view, granularity))
    g["hide"].on_click(bind(view, lambda: controller.hide(view, g["hide_part"].value, isolate=False)))
    g["isolate"].on_click(bind(view, lambda: controller.hide(view, g["hide_part"].value, isolate=True)))
    g["show_all"].on_click(bind(view, lambda: controller.show_all(view)))
    g["fit"].on_click(bind(view, lambda: controller.fit_view(view)))
    gui.add_command("Fit view", hotkey="F").on_trigger(bind(view, lambda: controller.fit_view(view)))
    gui.add_command("Undo", hotkey="z", modifier="cmd/ctrl").on_trigger(bind(view, lambda: controller.undo(view)))
    gui.add_command("Redo", hotkey="y", modifier="cmd/ctrl").on_trigger(bind(view, lambda: controller.redo(view)))

    def history(view) -> None:
        session = view.session
        if session is None:
            return
        g["undo"].disabled = not session.can_undo
        g["redo"].disabled = not session.can_redo
        # an undo, another tab or a loaded scan moved the granularity; never a slider move still being handled
        if wanted["reg"] is None and abs(shown["reg"] - session.reg) > 1e-9:
            shown["reg"] = session.reg
            g["granularity"].value = round(session.reg, 3)

    def parts(view) -> None:
        names = tuple(view.session.parts) if view.session else ()
        if tuple(g["hide_part"].options) != (names or ("(none)",)):
            g["hide_part"].options = names or ("(none)",)
        history(view)

    def tool(view) -> None:
        if g["tool"].value != view.tool:
            g["tool"].value = view.tool

    def new_scan(view) -> None:
        """Lines about the previous scan go: its proposal, its re-cut."""
        g["stage"].content = ""
        g["progress"].visible = False

    view.on("scan", new_scan)
    view.on("session", parts)
    view.on("parts", parts)
    view.on("labels", history)
    view.on("active", tool)
