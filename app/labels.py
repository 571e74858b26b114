"""Label-array helpers of the editing model: global instance ids, majority labels, superpoint members."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.labels import global_instances  # noqa: F401 (re-exported: the editing model's helpers live here)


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
