"""The prototype's ensemble: k nearest neighbours and gradient boosting (LightGBM) beside its MLP
on the same superpoint descriptors, label transfer from the stored shapes while few are stored
and, past that, on sparse scans and scans without normals where it is trusted
(`pipeline.transfer`), and a size prior on instance scores (issue 11, items 3-4). Every choice
below was measured on the dev split; the numbers sit beside its constant.

Each member gives class probabilities (S, 1 + parts); the prototype averages the members it has.
kNN keeps (a seeded sample of) the standardized training rows in the prompt; LightGBM's model is
kept as its own text format in the prompt's metadata (no pickle: the text is parsed by LightGBM,
never run).
"""

from __future__ import annotations

import hashlib
import threading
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


def part_factors(total: np.ndarray, power: float) -> np.ndarray:
    """(C,) per-class factors that even out the parts' (classes 1..) total weights `total`:
    (their mean / each one's) ** power, scaled so the parts' sum is kept; class 0 ("other") and
    absent parts keep 1, and so does everything when fewer than two parts are present."""
    total = np.asarray(total, np.float64)
    factor = np.ones(len(total))
    seen = total > 0
    seen[:1] = False
    if power <= 0 or seen.sum() < 2:
        return factor
    factor[seen] = (total[seen].mean() / total[seen]) ** power
    factor[seen] *= total[seen].sum() / (factor[seen] * total[seen]).sum()
    return factor


@lru_cache(maxsize=8)
def _booster(text: str, digest: str):
    import lightgbm as lgb

    return lgb.Booster(model_str=text)


def gbm_probs(text: str, x: np.ndarray) -> np.ndarray:
    booster = _booster(text, hashlib.sha1(text.encode()).hexdigest())
    return np.asarray(booster.predict(x, num_threads=1), np.float64)


# ---------------------------------------------------------------- how the prototype combines them

# Weights of the MLP, kNN and LightGBM. Dev split seed 0, smoothing 0.5, mIoU / mAP50: MLP alone
# K=1 41.4/37.7, K=4 54.6/51.1, K=8 52.4/50.3; + kNN 43.1/43.9, 55.7/51.5, 52.5/49.4; + LightGBM
# alone 43.1/37.3 (K=1); all three 43.8/42.6, 55.4/56.3, 53.7/49.9.
MEMBERS = (1.0, 1.0, 1.0)

# The label transfer's share (pipeline.transfer), used while the store holds at most
# TRANSFER_SHAPES shapes. Dev split seed 0 (with the three members and the size prior): 0.3 gave
# mIoU / mAP50 K=1 43.8/42.6 -> 45.8/44.6, but K=4 55.4/58.2 -> 55.7/52.2 and K=8 53.7/49.5 ->
# 54.3/47.7, and with 16 shapes its 32 alignments cost ~1 s CPU per proposal. Alone (MLP only,
# smoothing 1) 0.5 and 1.0 were worse than 0 at K=4 and K=8 (K=8: 51.9 -> 50.7 -> 45.2 mIoU).
TRANSFER = 0.3
TRANSFER_SHAPES = 2
# Past TRANSFER_SHAPES, scans under superpoints.DENSE_POINTS points and scans whose normals were
# estimated (superpoints.normals_estimated: the transfer reads no normals) still take the transfer
# (with DENSE_TRANSFER every other scan too) from up to SPARSE_TRANSFER_SHAPES stored shapes, at
# SPARSE_TRANSFER times the trust of the class the members pick (`trusted_share`;
# pipeline/features.py has the 10k and no-normals measurements, s11k10 / s12k10).
SPARSE_TRANSFER = 0.6
# True: dense scans with a file's normals take the same trusted transfer past TRANSFER_SHAPES.
# Off: it labels better but saves no clicks. Dev split, K=8, canonical test shapes (`python -m
# tests.robustness --kinds canonical`, mIoU / mAP50): 60.0 / 53.5 -> 60.9 / 54.1 on seed 0,
# 59.8 / 53.5 -> 61.1 / 53.1 on seeds 1 2 (mean 59.9 -> 61.0; StorageFurniture drawer 27 -> 30,
# handle 61 -> 65). K=4 (10 categories, 3 seeds) 59.5 / 54.1 -> 61.3 / 55.4; the val split
# (`partslip eval --split val --shots 4 --seeds 0 1 2`, no dev test shape) 55.9 / 47.5 -> 59.0 /
# 52.1; z-up and rotated copies (seed 0) 59.7 each. K=1 and K=2 stores never take this path, and
# the 10k and no-normals copies take it already, so their losses against canonical would grow to
# 4.0 and 2.8 (from 2.8 and 1.7). But `partslip simulate` (`python -m tests.acceptance run`, 5
# orders of five categories) gave 4.40 -> 4.47 clicks per part instance once 4+ shapes are stored
# (StorageFurniture 4.36 -> 4.44, Refrigerator 5.24 -> 5.84, Table 6.79 -> 6.71, Bottle 2.35 ->
# 2.13, Oven 3.26 -> 3.26): the instances the clicks fix are no better (mAP50 53.5 -> 53.4). Cost:
# a 50k-point scan's first proposal with a new prompt aligns it to 8 stored shapes and their
# mirrors, 0.2-0.3 s more on 2 threads (pipeline.transfer.ALIGN_THREADS); later ones reuse the
# votes (`_votes`).
DENSE_TRANSFER = False
SPARSE_TRANSFER_SHAPES = 8  # stored shapes kept as references for sparse scans (each costs 2 alignments a proposal)
SPARSE_FIT_POINTS = 2048  # voting points each of those alignments is fitted on (`transfer._align`)
# The trusted transfer's votes (past TRANSFER_SHAPES) with the parts balanced as the models' fits
# are (`prototype.BALANCE`, `part_factors`), by the reference points' class counts: the stored
# shapes' labels copied as they are had put most StorageFurniture drawers back to door on the
# scans the transfer serves. Dev split K=8, 3 seeds: copies without normals 57.5 -> 58.2 (58.2 /
# 58.6 / 57.9; -1.7 against canonical 59.9, was -2.4), 10k copies 56.7 -> 56.7 (56.7 / 56.8 / 56.6).
TRANSFER_BALANCE = 1.0

# The transfer's share on a scan shrinks with AGREEMENT_POWER of its agreement with the descriptor
# members there (the size-weighted share of superpoints where both pick the same class): a stored
# shape that aligns badly (a bottle with a small cap against one with a tall lid) votes "no lid"
# across the whole scan, and nothing but the members can tell. Dev split K=1, 3 seeds, 15
# categories (pooled mIoU / mAP50; official in brackets): 0 (a fixed 0.3) 49.0/48.3 (51.8/48.7);
# 4: 49.6/48.9 (52.2/49.2), Bottle 59.3 -> 62.2, Box 61.7 -> 64.8, StorageFurniture 23.9 -> 27.2,
# Dishwasher 68.0 -> 65.2; 2: 49.4. Soft agreement (cosine) and weighting every member by its
# agreement with the others measured 48.9-49.4.
AGREEMENT_POWER = 4.0

# An instance under this share of its part's smallest stored instance scores in proportion
# (pipeline.instances.size_factor). Dev split seed 0 with the ensemble: mAP50 K=1 44.6 -> 49.0
# (1.0: 47.6), K=4 56.3 -> 58.2, K=8 49.9 -> 49.5; mIoU unchanged (scores only rank instances).
SIZE_PRIOR = 0.5


def members(t: dict[str, np.ndarray], meta: dict, mlp: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The members' mean class probabilities: the MLP's (`mlp`), kNN's and LightGBM's when the
    prompt (tensors `t`, `meta`) has them; x the superpoint descriptors."""
    out, total = MEMBERS[0] * mlp, MEMBERS[0]
    if MEMBERS[1] > 0 and "knn_x" in t:
        out, total = out + MEMBERS[1] * knn_probs(t, (x - t["mean"]) / t["std"], mlp.shape[1]), total + MEMBERS[1]
    if MEMBERS[2] > 0 and meta.get("gbm"):
        out, total = out + MEMBERS[2] * gbm_probs(meta["gbm"], x), total + MEMBERS[2]
    return out / total


def blend(t: dict[str, np.ndarray], probs: np.ndarray, xyz: np.ndarray, hull: np.ndarray, sp, estimated: bool = False) -> np.ndarray:
    """`probs` averaged with the label transfer's votes when the prompt has references: weight
    TRANSFER while the store held at most TRANSFER_SHAPES shapes, and past that on sparse scans
    and scans whose normals were `estimated` (every scan with DENSE_TRANSFER), per superpoint
    (`trusted_share`); xyz and hull already in the stored shapes' frame."""
    from pipeline.superpoints import is_sparse
    from pipeline.transfer import from_tensors

    refs = from_tensors(t)
    if refs is None:
        return probs
    few = "transfer_sparse" not in t and len(refs.start) - 1 <= TRANSFER_SHAPES
    if (TRANSFER <= 0) if few else (SPARSE_TRANSFER <= 0 or not (DENSE_TRANSFER or estimated or is_sparse(len(sp.labels))) or "transfer_trust" not in t):
        return probs
    votes = _votes(refs, xyz, hull, sp, probs.shape[1], 0 if few else SPARSE_FIT_POINTS)
    if not few and TRANSFER_BALANCE > 0:  # the trusted transfer's votes, parts balanced by their reference points
        counts = np.bincount(refs.cls[refs.cls >= 0], minlength=votes.shape[1])[: votes.shape[1]].astype(np.float64)
        votes = votes * part_factors(counts, TRANSFER_BALANCE)
        votes = votes / np.maximum(votes.sum(axis=1, keepdims=True), 1e-12)
    known = votes.sum(axis=1, keepdims=True) > 0
    size = np.bincount(sp.labels, minlength=sp.count)
    if few:
        share = transfer_share(probs, votes, known[:, 0], size)
    else:
        share = trusted_share(probs, votes, known[:, 0], size, t["transfer_trust"])[:, None]
    return np.where(known, (1 - share) * probs + share * votes, probs)


_VOTES: dict[str, np.ndarray] = {}  # the last scans' transfer votes, by content
_VOTES_LOCK = threading.Lock()  # the app proposes from a thread pool


def _votes(refs, xyz: np.ndarray, hull: np.ndarray, sp, classes: int, fit: int = 0) -> np.ndarray:
    """The transfer's votes (`pipeline.transfer.transfer`), remembered for the last two inputs: a
    sparse scan is labeled by both models (`prototype.for_scan`), each blending the same votes,
    and their 16 alignments are most of what its proposal costs."""
    from pipeline.transfer import transfer

    h = hashlib.sha1()
    for a in (refs.xyz, refs.cls, refs.start, np.ascontiguousarray(xyz), np.ascontiguousarray(hull), sp.labels):
        h.update(np.ascontiguousarray(a).tobytes())
    key = f"{h.hexdigest()}:{sp.count}:{classes}:{fit}"
    with _VOTES_LOCK:
        votes = _VOTES.get(key)
    if votes is None:
        votes = transfer(refs, xyz, hull, sp.labels, sp.count, classes, fit=fit).votes
        with _VOTES_LOCK:
            while len(_VOTES) >= 2:
                _VOTES.pop(next(iter(_VOTES)))
            _VOTES[key] = votes
    return votes


def trusted_share(probs: np.ndarray, votes: np.ndarray, known: np.ndarray, size: np.ndarray, trust: np.ndarray) -> np.ndarray:
    """(S,) the transfer's share per superpoint on a sparse scan (or one without normals):
    SPARSE_TRANSFER times the trust of the class the members pick there
    (`pipeline.transfer.leave_one_out`) against the members' 1 - SPARSE_TRANSFER, weighed by the
    agreement as in `transfer_share`."""
    same = (votes.argmax(axis=1) == probs.argmax(axis=1)) | ~known
    agreement = float(size @ same) / max(float(size.sum()), 1e-12)
    w = SPARSE_TRANSFER * np.asarray(trust, np.float64)[probs.argmax(axis=1)] * agreement**AGREEMENT_POWER
    return w / np.maximum((1 - SPARSE_TRANSFER) + w, 1e-12)


def transfer_share(probs: np.ndarray, votes: np.ndarray, known: np.ndarray, size: np.ndarray) -> float:
    """The transfer's share of the vote on this scan: TRANSFER against the members' 1 - TRANSFER,
    the transfer's weighed by its agreement with them to the power AGREEMENT_POWER (superpoints
    weighted by size; those no stored point reaches agree)."""
    same = (votes.argmax(axis=1) == probs.argmax(axis=1)) | ~known
    agreement = float(size @ same) / max(float(size.sum()), 1e-12)
    w = TRANSFER * agreement**AGREEMENT_POWER
    return w / max((1 - TRANSFER) + w, 1e-12)


def size_prior(prompt, part: np.ndarray, share: np.ndarray, parts) -> np.ndarray:
    """(I,) factor on each instance's score (`pipeline.instances.size_factor`), parts by name."""
    from pipeline.instances import size_factor

    t = prompt.tensors
    if "size_min" not in t or SIZE_PRIOR <= 0:
        return np.ones(len(part))
    known = list(prompt.meta.get("parts", []))
    least = np.array([t["size_min"][known.index(p)] if p in known else 0.0 for p in parts])
    return size_factor(part, share, least, SIZE_PRIOR)
