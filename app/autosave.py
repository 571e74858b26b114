"""Autosave of the editing model: the newest labels written in a background thread."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.atomic import atomic_save_npz
from pipeline.errors import ScanError
from pipeline.formats import read_arrays
from pipeline.superpoints import Superpoints


class Autosaver:
    """Writes the newest state in a background thread, coalescing bursts of edits."""

    def __init__(self, path: Path, delay: float = 0.5) -> None:
        self.path = path
        self.delay = delay  # quiet time before writing: a burst of clicks costs one compression
        self._cond = threading.Condition()
        self._pending: dict[str, np.ndarray] | Callable[[], dict[str, np.ndarray]] | None = None
        self._busy = False
        self._urgent = False
        self._thread: threading.Thread | None = None

    def schedule(self, arrays: dict[str, np.ndarray] | Callable[[], dict[str, np.ndarray]]) -> None:
        """Write `arrays` soon; a callable is called in the writer thread when the write starts,
        so an edit does not pay for copying the state (tens of MB at 2M points), and a burst of
        edits copies it once."""
        with self._cond:
            self._pending = arrays
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name=f"autosave {self.path.name}", daemon=True)
                self._thread.start()
            self._cond.notify_all()

    def flush(self) -> None:
        with self._cond:
            self._urgent = True
            self._cond.notify_all()
            while self._pending is not None or self._busy:
                self._cond.wait(timeout=0.1)
            self._urgent = False

    def _run(self) -> None:
        while True:
            with self._cond:
                if self._pending is None:
                    self._cond.wait(timeout=5.0)
                    if self._pending is None:
                        self._thread = None
                        return
                deadline = time.monotonic() + self.delay
                while not self._urgent and (left := deadline - time.monotonic()) > 0:
                    self._cond.wait(timeout=left)
                arrays, self._pending, self._busy = self._pending, None, True
            try:
                atomic_save_npz(self.path, **(arrays() if callable(arrays) else arrays))
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()


def state_arrays(session) -> dict[str, np.ndarray]:
    """What an autosave of an EditSession holds (copies, taken under its lock)."""
    return {
        "sem": session.sem.copy(),
        "ins": session.ins.copy(),
        "superpoints": session.superpoints.labels.copy(),
        "edges": session.superpoints.edges.copy(),
        "reg": np.float64(session.reg),
        "parts": np.array(json.dumps(list(session.parts))),
        "n": np.int64(session.scan.n),
        "confirmed": session.confirmed.copy(),
    }


def restore(session, path: Path) -> None:
    """Give an EditSession the autosaved labels when they belong to its scan (same point count)."""
    from app.labels import _members

    try:
        z = read_arrays(path)  # the one allow-list reader
        if int(z["n"]) != session.scan.n:
            return
        session.sem = z["sem"].astype(np.int32)
        session.ins = z["ins"].astype(np.int32)
        session.parts = tuple(json.loads(str(z["parts"])))
        session.superpoints = Superpoints(z["superpoints"].astype(np.int32), z["edges"].astype(np.int32))
        session.reg = float(z["reg"])
        if "confirmed" in z:
            session.confirmed = z["confirmed"].astype(bool)
    except ScanError as exc:
        raise ScanError(f"{path}: the autosave cannot be read ({str(exc).removeprefix(f'{path}: ')}); delete it to start over") from None
    except (OSError, KeyError, ValueError, TypeError, AttributeError) as exc:
        raise ScanError(f"{path}: the autosave cannot be read ({exc}); delete it to start over") from exc
    session._sp_index = _members(session.superpoints.labels)
