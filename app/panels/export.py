"""Export panel: download this scan's or the whole project's labels to the browser in a chosen
format, or write label.npy, PLY, label JSON and COCO boxes (+ view images) into exports/.
Each message sits under the buttons it answers and counts every file."""

from __future__ import annotations

from app.panels import bind
from pipeline.export import FORMATS


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Export", expand_by_default=False):
        g["format"] = gui.add_dropdown("Format", FORMATS, initial_value="label.npy",
                                       hint="label.npy: PartNet dict; ply: labels as properties and colors; json: instances + objects; npz: labeled scan")
        g["download_scan"] = gui.add_button("Download this scan")
        g["download_project"] = gui.add_button("Download whole project (zip)")
        g["downloaded"] = gui.add_markdown("")
        g["export_scan"] = gui.add_button("Export this scan", hint="into the project's exports/ folder, with COCO boxes")
        g["export_project"] = gui.add_button("Export whole project")
        g["exported"] = gui.add_markdown("")

    def download(keys: list[str], zip_name: str | None) -> None:
        name, content, count = controller.download(keys, g["format"].value, zip_name)
        view.client.send_file_download(name, content, save_immediately=True)
        inside = f" ({count} files inside)" if name.endswith(".zip") else ""
        g["downloaded"].content = f"Sent **{name}**{inside}, {len(content) / 1024:.0f} KiB."

    def export(keys: list[str]) -> None:
        out = controller.project.folder / "exports"
        written = controller.export(out, keys)
        g["exported"].content = f"Wrote {len(written)} files ({len(keys)} scan{'s' * (len(keys) != 1)}) under `exports/`."
        view.client.add_notification("Exported", f"{len(written)} files under {out}", auto_close_seconds=5)

    project_zip = lambda: f"{controller.project.folder.name}_{g['format'].value.replace('.', '_')}.zip"  # noqa: E731
    g["download_scan"].on_click(bind(view, lambda: download([view.key] if view.key else [], None)))
    g["download_project"].on_click(bind(view, lambda: download(controller.scan_keys(), project_zip())))
    g["export_scan"].on_click(bind(view, lambda: export([view.key] if view.key else [])))
    g["export_project"].on_click(bind(view, lambda: export(controller.scan_keys())))

    def new_scan(view) -> None:
        g["downloaded"].content = ""
        g["exported"].content = ""

    view.on("scan", new_scan)
