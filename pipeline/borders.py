"""A border affinity learned from the store: where part instances meet, per point-graph edge.

Why: the hand-made affinity of `pipeline.region_graph.point_graph` (normal bend, concave crease, color,
gap) sees the grooves of flush drawers and door edges, but measured on StorageFurniture 10-25% of
the edges that cross a ground-truth instance border keep an affinity above 0.5, and those join the
two sides: at the finest superpoint level half the instances could not reach IoU 0.9 at all. A
store holds what the hand-made terms lack: shapes of the category labeled per instance, i.e.
examples of where borders run. So per edge (u, v) a few cheap, orientation-free features (the hand
terms, plus multi-scale local shape around u and v: linearity / planarity / curvature, the normal's
deviation from its neighbourhood's, the point's offset from its neighbourhood's centroid along its
normal, v's height over u's tangent plane, all relative to the local spacing) and a small LightGBM
classifier of "u and v carry different instances" fit on a balanced sample of the stored shapes'
edges. A new scan's affinity is the hand affinity times P(same instance), its odds scaled by ODDS
(`combine`): the fit sees about balanced edges and stored labels are noisy (a simulated store's
border edges lay on a ground-truth border for only 9-50% of them, within one hop for 16-76%).

Measured (`partslip simulate --data ../shared/data/fused --orders 2`, clicks per instance with 4+
shapes stored, hand -> learned): StorageFurniture shapes 9-16 (`--skip 8 --limit 8`, not tuned on)
7.38 -> 5.15, Table shapes 1-8 7.56 -> 6.69. Fit on 8 stored shapes: ~7 s CPU; per scan: ~1.5 s
CPU at 50k points (features and predict, once, with the region graph).

The model is LightGBM's own text (`model_to_string`) in the prompt's meta: no file runs code.

Cleaner labels from the store were measured and not kept (h12b). On a simulated StorageFurniture store
(first 8 shapes, one order, stops at IoU 0.9), replays of the 4+ stored start states (39 instances):
store labels 239 clicks, the *same* 7 stored shapes with ground-truth labels 232, ground truth of the
next 7 shapes in file order 204. So the old "ground-truth-trained 200" came mostly from which shapes
it was trained on, not from clean labels: a perfect store of these shapes is worth 7 clicks here.
Offline (fit on the 8 stored shapes, scored on the 16 other SF shapes' ground truth: edge AUC /
instances whose best reachable IoU < 0.9): store labels 0.944 / 19 of 53, ground truth 0.958 / 16.
Stored border edges on a ground-truth border: 39% overall, 83% between two labeled instances (11% of
them), most of the rest 1-3 kNN hops off it. Trust weights tried, none better offline than store
labels (AUC / <0.9): same edges within 2 hops of a stored border dropped 0.942 / 19; border edges
weighted 1 - hand affinity 0.942 / 20, or kept below hand affinity 0.2 (57% on a true border)
0.930 / 21; part-to-part borders x3 0.945 / 19; a first 20-round fit re-weighing labels it finds
implausible 0.945 / 18, but in replays 276 clicks against 239. Moving stored borders onto the
nearest hand crease (points within 2-4 hops take the nearest interior label along -log affinity)
put fewer of them on a true border (39% -> 30-32%): the true ones the model needs run where the
geometry is weak.
Why Oven and Refrigerator do not gain (ground-truth-trained, leave-one-out on the 7 following of
the first 10 shapes; crossing edges with affinity > 0.5, hand -> learned): Oven 3.9% -> 2.7%,
Refrigerator 13.9% -> 12.6%, StorageFurniture 11.8% -> 4.1%. Oven's doors meet the body at sharp
concave creases the hand affinity already cuts (few joined borders to close); Refrigerator's joined
borders the model does not find. Inside edges cut below the crease: at one crease the learned
affinity adds few (Oven at 0.05: 4.4% -> 4.5%), LEARNED_CREASE 0.15 against CREASE 0.05 doubles them
(Oven 4.4% -> 8.1%: finer atoms). Replays (4+ stored start states, a model fit on 7 other shapes'
ground truth, LEARNED_CREASE 0.15 / 0.05; hand): Oven 162 / 155 (hand 154, 55 instances),
Refrigerator 160 / 164 (hand 168, 21), Table 594 / 627 (86), StorageFurniture with the store's model
239 / 238 (39). So Oven's loss is the finer atoms, which Table needs: the crease stays.
ODDS (how much the learned border counts). 10 -> 3 (s10h12s): Table's 8+ stored rows looked worse
mostly because of which shapes come late, not the store; replays of Table's 18 captured 4+ start
states by ODDS: 30 1634, 10 1579, 3 1425 clicks; `partslip simulate --orders 2`, clicks per
instance with 4+ stored: Table 7.82 -> 6.74, StorageFurniture 4.46 -> 4.36, Oven 3.07 -> 3.06,
Refrigerator 5.35 -> 5.81, Bottle 2.73 -> 2.85. ODDS 2, not kept (s11odds): replays (`python -m
tests.replay`) of every 1+ stored start state of `partslip simulate --orders 2` (order 0: the file
order, order 1: the first shuffle; StorageFurniture and Bottle their first 12 shapes), clicks:

| ODDS | Bottle | Oven | Refrigerator | StorageFurniture | Table | all five |
|---|---|---|---|---|---|---|
| order 0: 10 / 5 / 3 / 2 | 32 / 32 / 32 / 32 | 213 / 215 / 231 / 225 | 143 / 139 / 151 / 143 | 207 / 185 / 181 / 181 | 978 / 911 / 861 / 853 | 1573 / 1482 / 1456 / 1434 |
| order 1: 3 / 2 | 28 / 28 | 217 / 211 | 106 / 112 | 166 / 166 | 919 / 906 | 1436 / 1423 |

With 4+ stored, clicks per instance over both orders, 3 -> 2: Bottle 3.06 -> 3.06, Oven 3.03 -> 3.00,
Refrigerator 5.65 -> 5.77, StorageFurniture 4.25 -> 4.21, Table 6.81 -> 6.71; mean 4.56 -> 4.55.
The real run disagrees where it was checked: `partslip simulate --category Oven --orders 2`, ODDS
3 -> 2, total clicks 483 -> 502 (orders 250 -> 256, 233 -> 246), 4+ stored 3.03 -> 3.35 clicks per
instance, 1-3 stored 3.69 -> 3.51: once one labeling differs, the stores differ, and the replays'
1% is less than that spread. (Main's run equals the capture that the replays start from.)

Not kept: ODDS by the shapes a model was fit on. By that count (1 / 2-3 / 4-7 / 8+) order 0 favours
2 everywhere but at 2-3 (5: Oven 104 -> 91, one shape, _101924 93 -> 80); the best such schedule
(2-3 at 5, else 2) gives order 0 1423, but order 1 1436 against ODDS 2's 1423 (Oven 2-3 stored
26 at 2, 35 at 3, 38 at 5). Categories differ more than store sizes do (order 0: Oven is best at
10, Refrigerator at 5, Table at 2), but not as the model's held-out fit does: leave-one-shape-out
on the file order's 8-shape store (fit on 7, the held-out shape's sampled edges; 3 shapes each),
edge AUC Oven 0.964, Refrigerator 0.975, Table 0.924, StorageFurniture 0.929, Bottle 0.870: the
categories that want the border to count less are those it predicts best, so a weight that grows
with held-out AUC would go the wrong way (a weight from it is untried in replays).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from functools import lru_cache
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from pipeline.labels import global_instances
from pipeline.scan import Scan
from pipeline.superpoints import KNN_WORKERS, knn_edges

SCALES = (10, 30)  # neighbourhood sizes (kNN) of the local shape features
KNN = 10  # the point graph's neighbours (pipeline.region_graph.point_graph's k): the edges a model learns on
PER_SCALE = 6  # point_context's columns per scale
EDGE_ROWS = 300_000  # at most this many sampled edges over the stored shapes
SHAPE_CROSS = 20_000  # per stored shape: at most this many edges crossing an instance border
SHAPE_SAME = 2_000  # ... and as many inside one instance, at least this many
ROUNDS = 60  # boosting rounds (150 rounds of 31 leaves: best reachable IoU on Table 0.813 against 0.801 at 50 x 15, at 3x the predict time)
META_KEY = "borders"  # prompt.meta[META_KEY]: the model's text
MIN_SHAPES = 1  # stored shapes needed before a border model is learned
LEARN = True  # False: prompts carry no border model (region clicks keep the hand-made affinity)
_CACHE: OrderedDict = OrderedDict()  # per stored shape (by content): its sampled edge rows
CACHE_SHAPES = 64


def point_context(xyz: np.ndarray, normal: np.ndarray, scales: Sequence[int] = SCALES) -> tuple[np.ndarray, float]:
    """(N, F) per-point local shape at each kNN scale and the median neighbour spacing:
    linearity, planarity, curvature (covariance eigenvalues), 1 - |n . mean neighbour normal|,
    and the point's signed offset from its neighbourhood's centroid along its normal / spacing
    (negative in a groove)."""
    x = xyz.astype(np.float64)
    n = normal.astype(np.float64)
    kmax = min(max(scales), len(x) - 1)
    dist, nbr = cKDTree(x).query(x, k=kmax + 1, workers=KNN_WORKERS)
    spacing = float(np.median(dist[:, 1])) if len(x) > 1 else 1.0
    spacing = max(spacing, 1e-12)
    cols = []
    for k in scales:
        k = min(k, kmax)
        nb = nbr[:, 1 : k + 1]
        p = x[nb]  # (N, k, 3)
        c = p.mean(axis=1)
        q = p - c[:, None]
        cov = np.matmul(q.transpose(0, 2, 1), q) / k
        ev = np.linalg.eigvalsh(cov)[:, ::-1]  # descending
        ev = np.maximum(ev, 0.0)
        s = ev.sum(axis=1) + 1e-18
        l1 = ev[:, 0] + 1e-18
        mean_n = n[nb].mean(axis=1)
        mean_n /= np.linalg.norm(mean_n, axis=1, keepdims=True) + 1e-12
        cols += [
            (ev[:, 0] - ev[:, 1]) / l1,
            (ev[:, 1] - ev[:, 2]) / l1,
            ev[:, 2] / s,
            1.0 - np.abs(np.einsum("ij,ij->i", n, mean_n)),
            np.einsum("ij,ij->i", x - c, n) / spacing,
            dist[:, k] / spacing,
        ]
    return np.stack(cols, axis=1).astype(np.float32), spacing


def edge_features(scan: Scan, edges: np.ndarray, context: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """(E, F) float32 features of each edge (u, v), symmetric in u and v and free of the scan's
    orientation: the hand terms (1 - cos normals, concave flag, color difference, length over the
    median spacing), the heights of each point over the other's tangent plane, and per context
    feature the min, max and absolute difference of its values at u and v."""
    ctx, spacing = point_context(scan.xyz, scan.normal) if context is None else context
    u, v = edges[:, 0], edges[:, 1]
    x, n = scan.xyz.astype(np.float64), scan.normal.astype(np.float64)
    delta = x[v] - x[u]
    d = np.linalg.norm(delta, axis=1)
    cos = np.clip(np.einsum("ij,ij->i", n[u], n[v]), -1.0, 1.0)
    hu = np.einsum("ij,ij->i", delta, n[u]) / spacing  # v over u's tangent plane
    hv = -np.einsum("ij,ij->i", delta, n[v]) / spacing  # u over v's
    concave = (np.maximum(hu, hv) > 0).astype(np.float64)
    rgb = scan.rgb.astype(np.float64) / 255.0
    color = np.linalg.norm(rgb[u] - rgb[v], axis=1)
    along = np.abs(np.einsum("ij,ij->i", delta, n[u] + n[v])) / (d * np.linalg.norm(n[u] + n[v], axis=1) + 1e-12)
    cu, cv = ctx[u], ctx[v]
    cols = [1.0 - cos, concave, color, d / spacing, np.maximum(hu, hv), np.minimum(hu, hv), along]
    out = np.concatenate([np.stack(cols, axis=1), np.minimum(cu, cv), np.maximum(cu, cv), np.abs(cu - cv)], axis=1)
    return out.astype(np.float32)


def edge_labels(sem: np.ndarray, ins: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(E,) 1 where u and v carry different instances or parts, or one of them none."""
    _, g = global_instances(sem, ins)
    return (g[edges[:, 0]] != g[edges[:, 1]]).astype(np.int8)


def shape_rows(shape: Scan, edges: np.ndarray | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A labeled shape's (features, labels) on a sample of its edges: its crossing edges (at most
    SHAPE_CROSS) and as many others (at least SHAPE_SAME), about balanced, so P(same) is not
    swamped by the ~99.5% of edges inside instances. Every edge counts, confirmed or not: a pushed
    shape is labeled as its user left it, and learning only from edges between confirmed points
    (measured, not kept) kept no part-to-unlabeled border (a drawer and its frame), since a pushed
    shape's confirmed points are mostly its labeled parts (simulated StorageFurniture stores held
    21-48% confirmed points, 12-41% labeled)."""
    edges = (kept_edges(shape) if edges is None else edges)
    edges = knn_edges(shape.xyz, KNN) if edges is None else edges
    y = edge_labels(shape.sem, shape.ins, edges)
    rng = np.random.default_rng(seed)
    cross, same = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
    cross = rng.permutation(cross)[:SHAPE_CROSS]
    same = rng.permutation(same)[: max(len(cross), SHAPE_SAME)]
    pick = np.sort(np.r_[cross, same])
    return edge_features(shape, edges[pick], kept_context(shape)), y[pick]


def kept_context(shape: Scan) -> tuple[np.ndarray, float] | None:
    """The shape's per-point context as the store kept it (`StoredScan.variants`, written by
    `prototype.variant_arrays` at push time or by the worker's backfill), or None when absent or
    not of this shape (then `edge_features` computes it: about 1 s CPU per 50k-point shape)."""
    kept = getattr(shape, "variants", None) or {}
    context, spacing = kept.get("border_context"), kept.get("border_spacing")
    if context is None or spacing is None or context.shape != (shape.n, PER_SCALE * len(SCALES)) or context.dtype != np.float32:
        return None
    return context, float(spacing[0])


def edge_arrays(edges: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """`knn_edges`' output as the store keeps it: v per edge and the number of edges per u, u
    being sorted (about half the bytes of (E, 2) int32)."""
    return {"border_v": edges[:, 1].astype(np.int32), "border_per_u": np.bincount(edges[:, 0], minlength=n).astype(np.int32)}


def kept_edges(shape: Scan) -> np.ndarray | None:
    """The shape's kNN edges (`knn_edges(xyz, KNN)`) as the store kept them beside its border
    context (`prototype.variant_arrays`), or None when absent or not of this shape (then the fit
    queries them: about 0.23 s CPU of every stored shape's ~0.26 s of border rows at a cold tune)."""
    kept = getattr(shape, "variants", None) or {}
    v, per_u = kept.get("border_v"), kept.get("border_per_u")
    if v is None or per_u is None or per_u.shape != (shape.n,) or int(per_u.sum(dtype=np.int64)) != len(v):
        return None
    u = np.repeat(np.arange(shape.n, dtype=np.int64), per_u.astype(np.int64))
    v = v.astype(np.int64)
    if len(v) and (v.min() < 0 or v.max() >= shape.n or not (u < v).all()):
        return None
    return np.stack([u, v], axis=1)


def cached_rows(shape: Scan) -> tuple[np.ndarray, np.ndarray]:
    """`shape_rows`, remembered by content (each push re-tunes on the whole store)."""
    digest = hashlib.sha1(repr((SHAPE_CROSS, SHAPE_SAME, SCALES)).encode())
    for a in (shape.xyz, shape.normal, shape.rgb, shape.sem, shape.ins, getattr(shape, "confirmed", None)):
        digest.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    key = digest.hexdigest()
    if key not in _CACHE:
        _CACHE[key] = shape_rows(shape)
        while len(_CACHE) > CACHE_SHAPES:
            _CACHE.popitem(last=False)
    _CACHE.move_to_end(key)
    return _CACHE[key]


def fit(shapes: Sequence[Scan], rows: int = EDGE_ROWS, seed: int = 0, rounds: int = ROUNDS) -> str | None:
    """LightGBM's text of a border classifier over the labeled shapes' edges (None: no shape
    with both kinds of edges). Above `rows` sampled edges, a random `rows` of them."""
    labeled = [s for s in shapes if s.sem is not None]
    if not labeled:
        return None
    parts = [cached_rows(s) for s in labeled]
    x = np.concatenate([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    if len(np.unique(y)) < 2:
        return None
    if len(y) > rows:
        keep = np.sort(np.random.default_rng(seed).permutation(len(y))[:rows])
        x, y = x[keep], y[keep]
    import lightgbm as lgb

    params = {
        "objective": "binary", "learning_rate": 0.1, "num_leaves": 15, "min_data_in_leaf": 50,
        "feature_fraction": 0.8, "bagging_fraction": 0.8, "bagging_freq": 1, "lambda_l2": 1.0,
        "seed": seed, "deterministic": True, "num_threads": 1, "verbose": -1,
    }
    booster = lgb.train(params, lgb.Dataset(x, label=y), num_boost_round=rounds)
    return booster.model_to_string()


@lru_cache(maxsize=4)
def _booster(digest: str, text: str):
    import lightgbm as lgb

    return lgb.Booster(model_str=text)


def same_probability(text: str, scan: Scan, edges: np.ndarray) -> np.ndarray:
    """(E,) P(u and v belong to one instance) under the model `text`."""
    booster = _booster(hashlib.sha1(text.encode()).hexdigest(), text)
    p_cross = np.asarray(booster.predict(edge_features(scan, edges), num_threads=1), np.float64)
    return 1.0 - p_cross


ODDS = 3.0  # P(same)'s odds are scaled by this: the fit is on about balanced edges (~0.5% of a scan's cross a border), and stored labels are noisy (10 -> 3, and 2 not kept, are measured in the module docstring)


def combine(hand: np.ndarray, same: np.ndarray) -> np.ndarray:
    """The affinity a region click uses: the hand affinity times P(same instance), its odds
    scaled by ODDS."""
    return hand * (ODDS * same / (ODDS * same + 1.0 - same))


def prompt_meta(shapes: Sequence[Scan], seed: int = 0) -> dict:
    """{META_KEY: model text} for a prompt's meta, fit on the tuned shapes ({} when nothing to
    learn from): the one hook the prototype's tune calls."""
    labeled = [s for s in shapes if s.sem is not None]
    if not LEARN or len(labeled) < MIN_SHAPES:
        return {}
    text = fit(labeled, seed=seed)
    return {META_KEY: text} if text else {}


def model_of(prompt) -> str | None:
    """The learned border model a prompt carries (None: none, or not a text)."""
    meta = getattr(prompt, "meta", None) or {}
    text = meta.get(META_KEY)
    return text if isinstance(text, str) and text.startswith("tree") else None
