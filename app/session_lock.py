"""The edit session's lock: re-entrant, and it runs the session's change listeners only once the
outermost holder has let go.

A tab redraws under its own lock and then reads the session under the session's lock. A listener
called with the session lock held (an edit announcing itself) that then takes a tab's lock is the
other order, and two such threads deadlocked (a queue "Next" proposing while the tab attached its
session). Deferring the listeners to the release keeps one order: session lock, never tab lock
inside it.
"""

from __future__ import annotations

import threading
from typing import Callable


class SessionLock:
    """`with lock:` like threading.RLock; `after_release(fn)` runs fn when this thread's outermost
    `with` exits (at once when the thread does not hold the lock)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._local = threading.local()
        self._pending: list[Callable[[], None]] = []  # touched only by the thread holding _lock

    def __enter__(self) -> SessionLock:
        self._lock.acquire()
        self._local.depth = getattr(self._local, "depth", 0) + 1
        return self

    def __exit__(self, *exc) -> None:
        self._local.depth -= 1
        run: list[Callable[[], None]] = []
        if self._local.depth == 0:
            run, self._pending = self._pending, []
        self._lock.release()
        for fn in run:
            fn()

    def after_release(self, fn: Callable[[], None]) -> None:
        if getattr(self._local, "depth", 0) > 0:
            self._pending.append(fn)
        else:
            fn()
