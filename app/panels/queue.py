"""Queue panel: the project's scans in review order (as `partslip queue`); "Next" opens the next
scan with its batch prediction as the proposal (one undo step), "Accept" pushes it as it is."""

from __future__ import annotations

from app.panels import bind, escape
from pipeline.errors import PartslipError

SHOWN = 12  # rows listed; the rest are counted


def queue_text(rows) -> str:
    if not rows:
        return "No scans."
    todo = sum(r.status in ("predicted", "stale", "in review") for r in rows)
    lines = [f"{todo} to review of {len(rows)} scans", "", "| scan | confidence | status |", "|---|---|---|"]
    for r in rows[:SHOWN]:
        conf = "-" if r.confidence is None else f"{r.confidence:.2f}"
        lines.append(f"| {escape(r.scan)} | {conf} | {r.status} |")
    if len(rows) > SHOWN:
        lines.append(f"| ... {len(rows) - SHOWN} more | | |")
    return "\n".join(lines)


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Queue", expand_by_default=False):
        g["queue_order"] = gui.add_dropdown("Review order", ("confidence", "iou", "active"), initial_value="confidence")
        g["queue_next"] = gui.add_button("Next", hint="open the next scan with its batch prediction as the proposal")
        g["queue_accept"] = gui.add_button("Accept", hint="push this scan to the store as it is", color="green")
        g["queue_list"] = gui.add_markdown("")

    def refresh(view) -> None:
        try:
            g["queue_list"].content = queue_text(controller.queue_rows(g["queue_order"].value))
        except PartslipError as exc:
            g["queue_list"].content = f"Queue unavailable: {escape(str(exc))}"

    def opened() -> None:
        key = controller.queue_next(view, g["queue_order"].value)
        view.client.add_notification("Next in queue", f"{key}: its prediction is the proposal (Undo restores)", auto_close_seconds=4)

    def accepted() -> None:
        shape_id = controller.accept(view)
        view.client.add_notification("Accepted", f"{view.key} is shape {shape_id} of the store", auto_close_seconds=4)

    g["queue_next"].on_click(bind(view, opened))
    g["queue_accept"].on_click(bind(view, accepted))
    g["queue_order"].on_update(bind(view, lambda: refresh(view)))
    view.on("queue", refresh)
    view.on("scans", refresh)
    refresh(view)
