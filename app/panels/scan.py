"""Scan panel: the project's scans (with new / edited / pushed), Load, Upload, the status line,
and the scan's orientation (its file's up axis, quarter turns), and a progress bar while the
loaded scan is prepared in the background (superpoints, views)."""

from __future__ import annotations

import viser

from app.panels import bind
from pipeline.orientation import UP_AXES

TURNED = "turned"  # the Up axis choice after 90° turns that match no single axis


def labels(controller) -> tuple[str, ...]:
    return tuple(f"{k} ({status})" for k, status in controller.scan_statuses())


def key_of(label: str) -> str:
    return label.rsplit(" (", 1)[0]


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Scan"):
        g["scan"] = gui.add_dropdown("Scan", labels(controller) or ("(no scans)",))
        g["load"] = gui.add_button("Load scan", icon=viser.Icon.FOLDER_OPEN)
        g["upload"] = gui.add_upload_button("Upload scan", icon=viser.Icon.UPLOAD, hint="PLY, PCD, XYZ, NPZ, OBJ, GLB, STL")
        g["status"] = gui.add_markdown(view.status)
        g["up"] = gui.add_dropdown("Up axis", UP_AXES + (TURNED,), initial_value="y",
                                   hint="the axis that points up in the scan's file (z for most scanners and CAD tools)")
        g["rotate"] = gui.add_button_group("Turn 90°", ("X", "Y", "Z"), hint="a quarter turn about the x, y or z axis")
        g["prepare"] = gui.add_progress_bar(0.0, visible=False, animated=True)
        g["prepare_stage"] = gui.add_markdown("", visible=False)

    def up_chosen() -> None:
        if g["up"].value in UP_AXES:
            controller.set_up(view, g["up"].value)

    g["up"].on_update(bind(view, up_chosen))
    g["rotate"].on_click(bind(view, lambda: controller.rotate(view, g["rotate"].value.lower())))
    g["load"].on_click(bind(view, lambda: controller.load(view, key_of(g["scan"].value))))
    g["upload"].on_upload(bind(view, lambda: controller.upload(view, g["upload"].value.name, g["upload"].value.content)))

    def refresh_list(view) -> None:
        options = labels(controller)
        if options:
            g["scan"].options = options
            match = [o for o in options if key_of(o) == view.key]
            if match:
                g["scan"].value = match[0]

    def orientation(view) -> None:
        up = controller.up_of(view.key) if view.key else "y"
        if g["up"].value != (up or TURNED):
            g["up"].value = up or TURNED

    def status(view) -> None:
        g["status"].content = view.status

    def edited(view) -> None:
        """The first edit of a new or pushed scan changes what the list says about it."""
        if g["scan"].value.endswith(("(new)", "(pushed)")) and key_of(g["scan"].value) == view.key:
            if not g["scan"].value.endswith(f"({controller.scan_status(view.key)})"):
                refresh_list(view)

    def progress(view) -> None:
        fraction, text = view.progress
        busy = fraction < 1.0
        g["prepare"].value = 100.0 * fraction
        g["prepare"].visible = g["prepare_stage"].visible = busy
        g["prepare_stage"].content = f"Preparing: {text} ({100 * fraction:.0f}%)" if busy else ""

    view.on("scans", refresh_list)
    view.on("scan", refresh_list)  # the dropdown names the scan on screen (also after an upload)
    view.on("labels", edited)
    view.on("status", status)
    view.on("scan", orientation)
    view.on("orientation", orientation)
    view.on("progress", progress)
