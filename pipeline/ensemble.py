"""More members for the prototype's superpoint classifier: k nearest neighbours and gradient
boosting (LightGBM) on the same superpoint descriptors as the MLP (issue 11, item 3).

Each member gives class probabilities (S, 1 + parts); the prototype averages the members it has.
kNN keeps (a seeded sample of) the standardized training rows in the prompt; LightGBM's model is
kept as its own text format in the prompt's metadata (no pickle: the text is parsed by LightGBM,
never run).
"""

from __future__ import annotations

import hashlib
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

KNN_ROWS = 6000  # training rows kept for kNN
KNN_K = 10
GBM_ROUNDS = 60


def fit_knn(xs: np.ndarray, y: np.ndarray, w: np.ndarray, seed: int = 0) -> dict[str, np.ndarray]:
    """The kNN member: standardized rows (xs), their class and weight (a seeded sample)."""
    keep = np.sort(np.random.default_rng(seed).permutation(len(y))[:KNN_ROWS])
    return {"knn_x": xs[keep].astype(np.float32), "knn_y": y[keep].astype(np.int32), "knn_w": w[keep].astype(np.float32)}


def knn_probs(t: dict[str, np.ndarray], xs: np.ndarray, classes: int) -> np.ndarray:
    """Class shares among the KNN_K nearest training rows, weighted by row weight / distance."""
    ref = t["knn_x"].astype(np.float64)
    k = min(KNN_K, len(ref))
    d, nn = cKDTree(ref).query(xs, k=k)
    d, nn = d.reshape(len(xs), k), nn.reshape(len(xs), k)
    wt = t["knn_w"][nn] / (d + 1e-3)
    out = np.zeros((len(xs), classes))
    np.add.at(out, (np.repeat(np.arange(len(xs)), k), t["knn_y"][nn].ravel()), wt.ravel())
    return out / np.maximum(out.sum(axis=1, keepdims=True), 1e-12)


def fit_gbm(x: np.ndarray, y: np.ndarray, w: np.ndarray, classes: int, seed: int = 0) -> str | None:
    """A LightGBM multiclass model as text (None when the rows hold a single class)."""
    if np.unique(y).size < 2:
        return None
    import lightgbm as lgb

    params = {
        "objective": "multiclass", "num_class": classes, "learning_rate": 0.1, "num_leaves": 15,
        "min_data_in_leaf": 5, "feature_fraction": 0.8, "bagging_fraction": 0.8, "bagging_freq": 1,
        "lambda_l2": 1.0, "seed": seed, "deterministic": True, "num_threads": 1, "verbose": -1,
    }
    booster = lgb.train(params, lgb.Dataset(x, label=y, weight=w), num_boost_round=GBM_ROUNDS)
    return booster.model_to_string()


@lru_cache(maxsize=8)
def _booster(text: str, digest: str):
    import lightgbm as lgb

    return lgb.Booster(model_str=text)


def gbm_probs(text: str, x: np.ndarray) -> np.ndarray:
    booster = _booster(text, hashlib.sha1(text.encode()).hexdigest())
    return np.asarray(booster.predict(x, num_threads=1), np.float64)
