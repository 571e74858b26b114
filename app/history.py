"""The editing model's history: each change records the points it touched with their labels
before and after, so undo and redo swap them back; listeners and the autosave hear of each.

A mixin of app.editing.EditSession (its arrays, lock, tally and autosave are the session's):
the recording and replaying of changes is one piece, apart from what the commands compute.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.autosave import state_arrays
from app.labels import _members
from pipeline.superpoints import Superpoints

MAX_UNDO = 200


@dataclass(frozen=True, eq=False)
class Change:
    """One undoable edit: the points it touched with their labels before and after.

    Granularity and part-list edits also swap the superpoints or the part list.
    """

    name: str
    idx: np.ndarray  # (K,) int64 point indices
    before: tuple[np.ndarray, np.ndarray]  # sem, ins at idx
    after: tuple[np.ndarray, np.ndarray]
    parts: tuple[tuple[str, ...], tuple[str, ...]] | None = None  # before, after
    superpoints: tuple[Superpoints, Superpoints] | None = None
    reg: tuple[float, float] | None = None
    confirmed: tuple[np.ndarray, np.ndarray] | None = None  # confirmed at idx, before and after
    seeds: tuple[dict, dict] | None = None  # every instance's region-click seeds, before and after


class History:
    """Undo, redo and the recording of changes, for EditSession."""

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def undo(self) -> bool:
        return self._step(self._undo, self._redo, forward=False)

    def redo(self) -> bool:
        return self._step(self._redo, self._undo, forward=True)

    def _step(self, source: list, target: list, forward: bool) -> bool:
        """Move the newest change of `source` onto `target` and put its labels back (undo) or
        again (redo); False when there is none."""
        with self.lock:
            if not source:
                return False
            change = source.pop()
            target.append(change)
            self._put(change, forward=forward)
        self._changed()
        return True

    def _apply(self, name, idx, sem_new, ins_new, parts=None, superpoints=None, reg=None, seeds=None) -> None:
        """Record and make one change. A proposal leaves its labels unconfirmed, every other label
        edit confirms the points it covers; a plain edit forgets the seeds of the instances it touches."""
        idx = np.asarray(idx, dtype=np.int64)
        user = name not in ("propose", "granularity", "parts")
        if parts is None and superpoints is None:
            changed = (self.sem[idx] != sem_new) | (self.ins[idx] != ins_new)
            if name == "region":  # a region click confirms what it selected, changed or not
                changed |= ~self.confirmed[idx]
            idx, sem_new, ins_new = idx[changed], sem_new[changed], ins_new[changed]
            if not len(idx) and seeds is None:
                return
        if seeds is None and name != "granularity":
            touched = set(np.unique(self.ins[idx]).tolist()) | set(np.unique(ins_new).tolist())
            seeds = {k: v for k, v in self.seeds.items() if k not in touched} if name != "propose" else {}
        conf_before = self.confirmed[idx].copy()
        conf_after = np.full(len(idx), True) if user else (np.zeros(len(idx), bool) if name == "propose" else conf_before)
        change = Change(
            name, idx, (self.sem[idx].copy(), self.ins[idx].copy()), (sem_new, ins_new), parts, superpoints, reg,
            (conf_before, conf_after), None if seeds is None else (self.seeds, seeds),
        )
        self._undo.append(change)
        del self._undo[:-MAX_UNDO]
        self._redo.clear()
        self._put(change, forward=True)
        self._changed()

    def _put(self, change: Change, forward: bool) -> None:
        k = 1 if forward else 0
        sem, ins = change.after if forward else change.before
        old_ins = self.ins[change.idx]
        self.sem[change.idx] = sem
        self.ins[change.idx] = ins
        self._tally.update(change.idx, old_ins, self.sem, self.ins)
        if change.confirmed is not None:
            self.confirmed[change.idx] = change.confirmed[k]
        if change.seeds is not None:
            self.seeds = change.seeds[k]
        if change.parts is not None:
            self.parts = change.parts[k]
        if change.superpoints is not None:
            self.superpoints = change.superpoints[k]
            self._sp_index = _members(self.superpoints.labels)
        if change.reg is not None:
            self.reg = change.reg[k]
        self.version += 1
        self.last_change = change

    def _changed(self) -> None:
        if self._autosave is not None:
            self._autosave.schedule(self._locked_state)  # copied in the writer thread, once per burst
        listeners = list(self._listeners)
        self.lock.after_release(lambda: [listener(self) for listener in listeners])

    def _locked_state(self) -> dict[str, np.ndarray]:
        with self.lock:
            return state_arrays(self)
