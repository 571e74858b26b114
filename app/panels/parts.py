"""Parts panel: category, part names, the active part (buttons + hotkeys 1-9), the legend."""

from __future__ import annotations

from app.panels import bind, escape
from pipeline import palette


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    with gui.add_folder("Parts"):
        g["category"] = gui.add_dropdown("Category", ("",) + controller.categories(), initial_value="")
        g["parts"] = gui.add_text("Parts", "", hint="comma separated, e.g. arm, back, seat, leg, wheel")
        g["set_parts"] = gui.add_button("Set parts")
        g["active"] = gui.add_button_group("Active part", ("(none)",))
        g["legend"] = gui.add_html("")
        g["new_instance"] = gui.add_button("New instance", hint="the next click starts a new instance of the active part")

    def category_chosen() -> None:
        view.category = g["category"].value
        parts = controller.suggested_parts(view.category)
        if parts:
            g["parts"].value = ", ".join(parts)
        view.emit("store")

    def part_clicked() -> None:
        label = g["active"].value
        if label and label[0].isdigit():
            controller.choose_part(view, int(label.split(" ", 1)[0]) - 1)

    g["category"].on_update(bind(view, category_chosen))
    g["set_parts"].on_click(bind(view, lambda: controller.set_parts(view, g["parts"].value, g["category"].value)))
    g["active"].on_click(bind(view, part_clicked))
    g["new_instance"].on_click(bind(view, lambda: controller.new_instance(view)))
    for i in range(1, 10):
        cmd = gui.add_command(f"Active part {i}", hotkey=str(i))
        cmd.on_trigger(bind(view, lambda i=i: controller.choose_part(view, i - 1)))

    def rebuild(view) -> None:
        """The part list changed (new session or new names): buttons, text, category, legend."""
        parts = view.session.parts if view.session else ()
        names = tuple(f"{i + 1} {p}" for i, p in enumerate(parts)) or ("(none)",)
        if tuple(g["active"].options) != names:
            g["active"].options = names
        if parts and g["parts"].value != ", ".join(parts):
            g["parts"].value = ", ".join(parts)
        if view.category and g["category"].value != view.category and view.category in g["category"].options:
            g["category"].value = view.category
        active(view)

    def active(view) -> None:
        parts = view.session.parts if view.session else ()
        if parts:
            g["active"].value = f"{view.active_part + 1} {parts[view.active_part]}"
        legend(view)

    def legend(view) -> None:
        session = view.session
        if session is None:
            return
        counts: dict[int, int] = {}
        for part in session.instances().values():
            counts[part] = counts.get(part, 0) + 1
        rows = []
        for i, name in enumerate(session.parts):
            color = palette.hex_color(palette.part_color(i))
            weight = "700" if i == view.active_part else "400"
            rows.append(
                f'<div style="display:flex;align-items:center;gap:6px;font-size:13px;font-weight:{weight};margin:2px 0">'
                f'<span style="width:14px;height:14px;border-radius:3px;background:{color};display:inline-block"></span>'
                f"{i + 1}. {escape(name)} <span style='color:#777'>({counts.get(i, 0)} inst.)</span></div>"
            )
        nxt = "new instance" if view.active_instance is None else f"instance {view.active_instance}"
        rows.append(f"<div style='font-size:12px;color:#555;margin-top:4px'>Tool: {view.tool}; next click: {nxt}</div>")
        g["legend"].content = "".join(rows)

    view.on("session", rebuild)
    view.on("parts", rebuild)
    view.on("active", active)
    view.on("labels", legend)
