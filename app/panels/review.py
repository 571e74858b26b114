"""Review panel: compare a prediction file with the scan's ground truth (errors in red, per-part
IoU), and jump to the worst part."""

from __future__ import annotations

from pathlib import Path

from app.panels import bind, escape


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Review", expand_by_default=False):
        g["prediction"] = gui.add_text("Prediction file", "", hint="label.npy / .npz / .npy of per-point part labels")
        g["review"] = gui.add_button("Review against ground truth")
        g["worst"] = gui.add_button("Jump to worst part", disabled=True)
        g["iou"] = gui.add_markdown("")

    def review() -> None:
        controller.review(view, Path(g["prediction"].value.strip()).expanduser())
        if "color" in g:
            g["color"].value = "part"

    def table(view) -> None:
        rows = view.review_rows
        lines = ["| part | IoU |", "|---|---|"] + [f"| {escape(n)} | {iou:.3f} |" for n, iou in rows]
        g["iou"].content = "\n".join(lines) if rows else ""
        g["worst"].disabled = not rows

    g["review"].on_click(bind(view, review))
    g["worst"].on_click(bind(view, lambda: controller.jump_worst(view)))
    view.on("review", table)
    view.on("scan", table)
