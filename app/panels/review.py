"""Review panel: pick a prediction from the project (predictions/, exports/), upload one, or
review the labels being edited, against the scan's own labels: errors in red, per-part IoU,
jump to the worst part, and Leave review (coloring, points and camera as before)."""

from __future__ import annotations

import viser

from app.panels import bind, escape
from app.reviewing import EDITED


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Review", expand_by_default=False):
        g["prediction"] = gui.add_dropdown("Prediction", controller.prediction_choices(), initial_value=EDITED,
                                           hint="a label file under the project's predictions/ or exports/, or the labels being edited")
        g["review"] = gui.add_button("Review against ground truth")
        g["upload_prediction"] = gui.add_upload_button("Upload a prediction", icon=viser.Icon.UPLOAD,
                                                       hint="label.npy, .npy, .npz, label JSON or labeled PLY of this scan")
        g["worst"] = gui.add_button("Jump to worst part", disabled=True)
        g["leave_review"] = gui.add_button("Leave review", disabled=True, icon=viser.Icon.ARROW_BACK_UP)
        g["iou"] = gui.add_markdown("")

    def choices(view) -> None:
        options = controller.prediction_choices()
        if tuple(g["prediction"].options) != options:
            value = g["prediction"].value
            g["prediction"].options = options
            g["prediction"].value = value if value in options else EDITED

    def table(view) -> None:
        rows = view.review_rows
        if view.review is None or not rows:
            g["iou"].content = ""
        else:
            ap = rows[0][2] is not None
            lines = [f"Reviewing **{escape(view.review_of)}**: mIoU {view.review_miou:.1f}", "",
                     "| part | IoU |" + (" AP50 |" if ap else ""), "|---|---|" + ("---|" if ap else "")]
            lines += [f"| {escape(n)} | {iou:.1f} |" + (f" {a:.1f} |" if ap else "") for n, iou, a in rows]
            g["iou"].content = "\n".join(lines)
        g["worst"].disabled = view.review is None or not rows
        g["leave_review"].disabled = view.review is None
        if view.review is None and "color" in g and g["color"].value != view.mode and view.mode in g["color"].options:
            g["color"].value = view.mode

    upload = g["upload_prediction"]
    g["review"].on_click(bind(view, lambda: controller.review(view, g["prediction"].value)))
    upload.on_upload(bind(view, lambda: controller.review_upload(view, upload.value.name, upload.value.content)))
    g["worst"].on_click(bind(view, lambda: controller.jump_worst(view)))
    g["leave_review"].on_click(bind(view, lambda: controller.leave_review(view)))
    view.on("review", table)
    view.on("scan", table)
    view.on("scan", choices)
    view.on("store", choices)  # the store status loop: new exports appear within seconds
