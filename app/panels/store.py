"""Store panel: Push to store, and what the few-shot store holds (shapes, prompt, tuning jobs)."""

from __future__ import annotations

import viser

from app.panels import bind
from pipeline.errors import PartslipError


def store_text(controller, category: str) -> str:
    try:
        store = controller._store()
        per: dict[str, int] = {}
        for shape in store.shapes():
            per[shape.category] = per.get(shape.category, 0) + 1
        lines = ["Shapes: " + (", ".join(f"{c} {n}" for c, n in sorted(per.items())) or "none")]
        if category:
            versions = store.prompt_versions(category, controller.detector_spec)  # rows only: no prompt file read
            lines.append(f"{category} prompt: {'v' + str(versions[-1].version) if versions else 'none yet'}")
            for job in store.jobs(category, states=("queued", "running")):
                note = f" ({job.message})" if job.message and job.message != job.state else ""
                lines.append(f"Tuning job {job.id}: {job.state} {100 * job.progress:.0f}%{note}")
        return "  \n".join(lines)
    except (ImportError, PartslipError) as exc:
        return f"Store unavailable: {exc}"


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Store"):
        g["push"] = gui.add_button("Push to store", icon=viser.Icon.CLOUD_UPLOAD, color="green")
        g["store"] = gui.add_markdown("")

    def pushed() -> None:
        shape_id = controller.push(view)
        view.client.add_notification("Pushed", f"{view.key} is shape {shape_id} of the store", auto_close_seconds=5)

    def refresh(view) -> None:
        g["store"].content = store_text(controller, view.category)

    g["push"].on_click(bind(view, pushed))
    view.on("store", refresh)
    refresh(view)
