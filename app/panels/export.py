"""Export panel: label.npy, PLY, label JSON and COCO boxes of this scan or the whole project."""

from __future__ import annotations

from app.panels import bind


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Export", expand_by_default=False):
        g["export_scan"] = gui.add_button("Export this scan")
        g["export_project"] = gui.add_button("Export whole project")
        g["exported"] = gui.add_markdown("")

    def export(keys: list[str]) -> None:
        out = controller.project.folder / "exports"
        written = controller.export(out, keys)
        g["exported"].content = f"Wrote {len(written)} files under `{out}`."

    g["export_scan"].on_click(bind(view, lambda: export([view.key] if view.key else [])))
    g["export_project"].on_click(bind(view, lambda: export(controller.scan_keys())))
