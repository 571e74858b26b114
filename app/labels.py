"""Label-array helpers of the editing model: global instance ids, majority labels, superpoint members."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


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


def majority_labels(superpoints: np.ndarray, sem: np.ndarray, ins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the most common (sem, ins) pair of its superpoint (unlabeled counts as a label)."""
    pair_ids, pair_of_point = np.unique(np.stack([sem, ins], axis=1), axis=0, return_inverse=True)
    pair_of_point = pair_of_point.ravel()
    counts = coo_matrix(
        (np.ones(len(sem), np.int32), (superpoints, pair_of_point)), shape=(int(superpoints.max()) + 1, len(pair_ids))
    ).toarray()
    best = counts.argmax(axis=1)
    chosen = pair_ids[best[superpoints]]
    return chosen[:, 0].astype(np.int32), chosen[:, 1].astype(np.int32)


def _members(labels: np.ndarray) -> list[np.ndarray]:
    """Point indices of every superpoint (one argsort instead of N masks)."""
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(int(labels.max(initial=-1)) + 2))
    return [order[bounds[i] : bounds[i + 1]] for i in range(len(bounds) - 1)]


def _components(sps: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Connected-component index of each superpoint in `sps` over the adjacency restricted to them."""
    pos = {int(s): i for i, s in enumerate(sps)}
    keep = [(pos[u], pos[v]) for u, v in edges.tolist() if u in pos and v in pos]
    if not keep:
        return np.arange(len(sps)) if len(sps) > 1 else np.zeros(1, np.int64)
    a = np.array(keep)
    graph = coo_matrix((np.ones(len(a)), (a[:, 0], a[:, 1])), shape=(len(sps), len(sps)))
    return connected_components(graph, directed=False)[1]
