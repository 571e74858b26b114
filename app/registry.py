"""One editing session per scan, shared by every browser tab that opens it."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from app.editing import EditSession


class SessionRegistry:
    """One EditSession per scan key, shared by every browser tab that opens that scan."""

    def __init__(self, factory: Callable[[str], EditSession]) -> None:
        self._factory = factory
        self._sessions: dict[str, EditSession] = {}
        self._lock = threading.Lock()
        self._creating: dict[str, threading.Lock] = {}

    def get(self, key: str) -> EditSession:
        with self._lock:
            if key in self._sessions:
                return self._sessions[key]
            gate = self._creating.setdefault(key, threading.Lock())
        with gate:  # build outside the registry lock: loading a scan takes a while
            with self._lock:
                if key in self._sessions:
                    return self._sessions[key]
            session = self._factory(key)
            with self._lock:
                self._sessions[key] = session
                self._creating.pop(key, None)
            return session

    def loaded(self) -> dict[str, EditSession]:
        with self._lock:
            return dict(self._sessions)

    def flush(self) -> None:
        for session in self.loaded().values():
            session.flush()
