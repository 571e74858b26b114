"""Points and part per instance id, kept up to date edit by edit.

The legend (instances and their parts) and "which id does the next click get" were full passes
over the label arrays on every click and panel refresh: tens of ms at 2M points, with the
session lock held, so the next click waited (issue 14: a click recolors within 30 ms). Updating
the counts from each change's own points makes them O(points changed + instances).
"""

from __future__ import annotations

import numpy as np

FULL_SHARE = 0.25  # a change touching more of the scan than this recounts from the arrays


class InstanceTally:
    def __init__(self, sem: np.ndarray, ins: np.ndarray) -> None:
        self.reset(sem, ins)

    def reset(self, sem: np.ndarray, ins: np.ndarray) -> None:
        labeled = ins >= 0
        size = int(ins.max(initial=-1)) + 1
        self.count = np.bincount(ins[labeled], minlength=size).astype(np.int64)
        self.part = np.full(size, -1, np.int64)
        self.part[ins[labeled]] = sem[labeled]

    def update(self, idx: np.ndarray, old_ins: np.ndarray, sem: np.ndarray, ins: np.ndarray) -> None:
        """After `ins[idx]` went from `old_ins`; `sem`, `ins` are the whole arrays, already written."""
        if len(idx) > FULL_SHARE * len(ins):
            self.reset(sem, ins)
            return
        idx, first = np.unique(idx, return_index=True)
        old, new = old_ins[first], ins[idx]
        size = max(len(self.count), int(new.max(initial=-1)) + 1)
        if size > len(self.count):
            self.count = np.r_[self.count, np.zeros(size - len(self.count), np.int64)]
            self.part = np.r_[self.part, np.full(size - len(self.part), -1, np.int64)]
        self.count -= np.bincount(old[old >= 0], minlength=size)
        on = new >= 0
        self.count += np.bincount(new[on], minlength=size)
        self.part[new[on]] = sem[idx[on]]

    def has(self, instance: int) -> bool:
        return 0 <= instance < len(self.count) and self.count[instance] > 0

    def next_id(self) -> int:
        """The id a new instance gets: one above the highest id in use."""
        used = np.flatnonzero(self.count)
        return int(used[-1]) + 1 if used.size else 0

    def instances(self) -> dict[int, int]:
        """instance id -> part index, for every instance with points."""
        return {int(i): int(self.part[i]) for i in np.flatnonzero(self.count)}
