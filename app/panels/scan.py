"""Scan panel: the project's scans (with new / edited / pushed), Load, Upload, the status line."""

from __future__ import annotations

import viser

from app.panels import bind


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

    g["load"].on_click(bind(view, lambda: controller.load(view, key_of(g["scan"].value))))
    g["upload"].on_upload(bind(view, lambda: controller.upload(view, g["upload"].value.name, g["upload"].value.content)))

    def refresh_list(view) -> None:
        options = labels(controller)
        if options:
            g["scan"].options = options
            match = [o for o in options if key_of(o) == view.key]
            if match:
                g["scan"].value = match[0]

    def status(view) -> None:
        g["status"].content = view.status

    view.on("scans", refresh_list)
    view.on("status", status)
