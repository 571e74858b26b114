"""One module per panel of the app. Each has `build(controller, view)`: it adds its controls to
the tab's GUI (view.client.gui), keeps their handles in view.gui, binds them to controller
actions with `bind`, and subscribes to the controller's events with `view.on(event, fn)` to
redraw itself. PANELS is the order they appear in. See HACKING.md: how to add a panel.
"""

from __future__ import annotations

import logging
import traceback
from typing import Callable

from pipeline.errors import PartslipError

log = logging.getLogger("partslip.app")


def guard(view, fn: Callable, *args):
    """Run a UI action; a user error becomes a notification, a bug a logged traceback + notice."""
    try:
        return fn(*args)
    except PartslipError as exc:
        view.client.add_notification("Cannot do that", str(exc), color="red", auto_close_seconds=10)
    except Exception as exc:  # noqa: BLE001 - the app must survive a bug in one action
        log.error("internal error in %s:\n%s", getattr(fn, "__name__", fn), traceback.format_exc())
        view.client.add_notification("Internal error", f"{type(exc).__name__}: {exc}", color="red")
    return None


def bind(view, fn: Callable[[], object]) -> Callable:
    """A viser callback that runs `fn` guarded. Values the server sets itself call callbacks
    too (with client None): those are ignored, so refreshing a panel never loops."""

    def callback(event=None):
        if event is not None and hasattr(event, "client") and event.client is None:
            return
        guard(view, fn)

    return callback


def escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


PANELS = ("scan", "queue", "parts", "edit", "store", "export", "review")  # app/panels/<name>.py, top to bottom


def build_all(controller, view) -> None:
    import importlib

    for name in PANELS:
        importlib.import_module(f"app.panels.{name}").build(controller, view)
