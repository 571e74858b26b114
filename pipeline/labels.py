"""Global instance ids of label arrays: shared by the pipeline (border labels of stored shapes) and
the app's editing model, so the pipeline never imports the app."""

from __future__ import annotations

import numpy as np


def global_instances(sem: np.ndarray, ins: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Files may number instances per part (leg 0..3, arm 0..1); the model needs ids unique over
    the scan, so every labeled (sem, ins) pair gets its own id. Unlabeled points get -1."""
    sem = np.asarray(sem, np.int32).copy()
    ins = np.zeros_like(sem) if ins is None else np.asarray(ins, np.int32)
    labeled = sem >= 0
    out = np.full(sem.shape, -1, np.int32)
    if labeled.any():
        # ids in (sem, ins) order, as np.unique(axis=0) of the pairs gave, from one int64 key per
        # point: the row-wise unique sorted 2M structured rows holding the GIL (~5 s server stall)
        key = sem[labeled].astype(np.int64) * 2**32 + (ins[labeled].astype(np.int64) + 2**31)
        _, ids = np.unique(key, return_inverse=True)
        out[labeled] = ids
    sem[~labeled] = -1
    return sem, out
