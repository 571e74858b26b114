"""Parts panel: category, part names (applied on Enter or Set parts), one button per part (the
active one filled in its part color, with a check), hotkeys 1-9, and the legend."""

from __future__ import annotations

import threading

import viser

from app.panels import bind, escape
from pipeline import palette

INACTIVE = "gray"


def _parse(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.replace(";", ",").split(",") if p.strip())


def build(controller, view) -> None:
    gui, g = view.client.gui, view.gui
    g["parts_folder"] = gui.add_folder("Parts")
    with g["parts_folder"]:
        g["category"] = gui.add_dropdown("Category", ("",) + controller.categories(), initial_value="")
        with gui.add_form(None) as form:  # Enter in the text applies the names
            g["parts"] = gui.add_text("Parts", "", hint="comma separated, e.g. arm, back, seat, leg, wheel; Enter applies")
        g["parts_form"] = form
        g["set_parts"] = gui.add_button("Set parts")
        g["parts_pending"] = gui.add_markdown("")
        g["legend"] = gui.add_html("")
        g["new_instance"] = gui.add_button("New instance", hint="the next click starts a new instance of the active part")
    g["part_buttons"] = []
    rebuilding = threading.Lock()  # the action thread and the panel thread may both rebuild

    def category_chosen() -> None:
        view.category = g["category"].value
        parts = controller.suggested_parts(view.category)
        if parts:
            g["parts"].value = ", ".join(parts)
        typed()
        view.emit("store")

    def apply_parts() -> None:
        controller.set_parts(view, g["parts"].value, g["category"].value)

    def typed() -> None:
        """Say so while the typed names differ from the session's (they apply on Enter)."""
        current = view.session.parts if view.session else ()
        pending = _parse(g["parts"].value) != tuple(current)
        g["parts_pending"].content = "_Press Enter or **Set parts** to use these names._" if pending else ""

    g["category"].on_update(bind(view, category_chosen))
    form.on_submit(bind(view, apply_parts))
    g["parts"].on_update(bind(view, typed))
    g["set_parts"].on_click(bind(view, apply_parts))
    g["new_instance"].on_click(bind(view, lambda: controller.new_instance(view)))
    for i in range(1, 10):
        cmd = gui.add_command(f"Active part {i}", hotkey=str(i))
        cmd.on_trigger(bind(view, lambda i=i: controller.choose_part(view, i - 1)))

    def buttons(parts: tuple[str, ...]) -> None:
        """One button per part, between Set parts and the legend (rebuilt when the names change)."""
        names = [f"{i + 1} {p}" for i, p in enumerate(parts)]
        with rebuilding:
            if [b.label for b in g["part_buttons"]] == names:
                return
            for b in g["part_buttons"]:
                b.remove()
            lo, hi = g["parts_pending"].order, g["legend"].order
            g["part_buttons"] = []
            with g["parts_folder"]:
                for i, name in enumerate(names):
                    b = gui.add_button(name, color=INACTIVE, order=lo + (hi - lo) * (i + 1) / (len(names) + 1))
                    b.on_click(bind(view, lambda i=i: controller.choose_part(view, i)))
                    g["part_buttons"].append(b)

    def rebuild(view) -> None:
        """The part list changed (new session or new names): buttons, text, category, legend."""
        parts = tuple(view.session.parts) if view.session else ()
        buttons(parts)
        if parts and _parse(g["parts"].value) != parts:
            g["parts"].value = ", ".join(parts)
        if view.category and g["category"].value != view.category and view.category in g["category"].options:
            g["category"].value = view.category
        typed()
        active(view)

    def active(view) -> None:
        for i, b in enumerate(list(g["part_buttons"])):
            on = i == view.active_part
            color = tuple(int(c) for c in palette.part_color(i)) if on else INACTIVE
            if b.color != color:
                b.color = color
            icon = viser.Icon.CHECK if on else None
            if b.icon != icon:
                b.icon = icon
        legend(view)

    def legend(view) -> None:
        session = view.session
        if session is None:
            g["legend"].content = ""
            return
        counts: dict[int, int] = {}
        for part in session.instances().values():
            counts[part] = counts.get(part, 0) + 1
        rows = []  # one wrapped line: a swatch, name and instance count per part (the color key)
        for i, name in enumerate(session.parts):
            color = palette.hex_color(palette.part_color(i))
            weight = "700" if i == view.active_part else "400"
            rows.append(
                f'<span style="white-space:nowrap;font-weight:{weight};margin-right:10px">'
                f'<span style="width:11px;height:11px;border-radius:2px;background:{color};display:inline-block;'
                f'vertical-align:-1px;margin-right:3px"></span>{escape(name)}&nbsp;<span style="color:#777">{counts.get(i, 0)}</span></span>'
            )
        nxt = "new instance"
        if view.session is not None:  # the id the next click really gets, also after an undo
            number = view.session.next_instance(view.active_instance)
            nxt = f"instance {number}" if number == view.active_instance else f"new instance {number}"
        rows = [f"<div style='font-size:12px;line-height:1.6'>Instances: {''.join(rows)}</div>"]
        rows.append(f"<div style='font-size:12px;color:#555;margin-top:2px'>Tool: {view.tool}; next click: {nxt}</div>")
        g["legend"].content = "".join(rows)

    view.on("session", rebuild)
    view.on("parts", rebuild)
    view.on("active", active)
    def labels(view) -> None:
        """After edits (also another tab's, or a proposal): new part names rebuild the buttons."""
        names = [f"{i + 1} {p}" for i, p in enumerate(view.session.parts)] if view.session else []
        if [b.label for b in g["part_buttons"]] != names:
            rebuild(view)
        else:
            legend(view)

    view.on("labels", labels)
