"""PartNet-Ensembled evaluation protocol: semantic mIoU and instance mAP at IoU 0.5, per category.

`protocol="official"` (the default; what `partslip eval` reports) is the few-shot papers' own
evaluation code. The PartSLIP repository (Colin97/PartSLIP) ships none; its authors' PartSLIP++
(zyc00/PartSLIP2, `eval/semantic_eval.py`, `eval/eval_utils.py: eval_per_class_ap, compute_ap`)
and PartSTAD (`src/sp_utils.py: compute_iou, logging`), whose 8-shot figures issue 11 targets,
compute:
- Part IoU per shape, only on the shapes whose ground truth has the part (`if (gt_sem_label ==
  i).sum() == 0: continue`; PartSTAD: `if gt_i != 0`), averaged over those shapes; category mIoU
  is the mean over the parts that occur in some test shape's ground truth. A part predicted on a
  shape without it costs nothing there; a part in no test shape's ground truth is left out.
- AP per part over all shapes' predicted instances ranked by score (a prediction is a true positive
  when it has IoU > 0.5 with a same-part ground-truth instance of its shape not matched yet by a
  higher-scored one); parts with no ground-truth instance are left out (`ap_valids[i] = False`),
  parts with some but no prediction score 0; AP is PartNet's 101-point interpolation with
  precision 1 at recall 0 (`compute_ap`).

`protocol="pooled"` (this project's metric before issue 11's check, kept for comparisons and for a
single shape's review): part IoU accumulated over all shapes (intersections and unions summed);
a part predicted but never in the ground truth scores IoU 0 and AP 0; all-point interpolated AP.
Both: ground truth -1 ("other") is a real class (predicting part j there is a false positive for
j); a part neither in the ground truth nor predicted is left out; overall = mean over categories.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.segmentation import Segmentation

IOU_THRESHOLD = 0.5


@dataclass(frozen=True, eq=False)
class ShapeResult:
    """What one shape contributes to its category's metrics."""

    intersection: np.ndarray  # (J,) points labeled j in both
    union: np.ndarray  # (J,) points labeled j in either
    pred_part: np.ndarray  # (P,) part of each predicted instance
    pred_score: np.ndarray  # (P,) its confidence
    pred_tp: np.ndarray  # (P,) bool, matched a ground-truth instance at IoU > 0.5
    gt_count: np.ndarray  # (J,) ground-truth instances per part


def _instance_ids(sem: np.ndarray, ins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth instances as (sem, ins) pairs: per point an id (-1 for none) and each id's part."""
    labeled = sem >= 0
    keys = np.stack([sem[labeled], ins[labeled]], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    ids = np.full(sem.shape, -1, np.int64)
    ids[labeled] = inverse.ravel()
    return ids, uniq[:, 0].astype(np.int64) if uniq.size else np.zeros(0, np.int64)


def evaluate_shape(gt_sem: np.ndarray, gt_ins: np.ndarray, pred: Segmentation, n_parts: int) -> ShapeResult:
    """Per-part intersection/union and matched instances of one predicted segmentation."""
    gt_sem = np.asarray(gt_sem, np.int64)
    gt_ins = np.asarray(gt_ins, np.int64)
    sem = np.asarray(pred.sem, np.int64)
    if sem.shape != gt_sem.shape:
        raise ValueError(f"prediction has {sem.shape[0]} points, ground truth {gt_sem.shape[0]}")
    both = (sem >= 0) & (sem == gt_sem)
    inter = np.bincount(sem[both], minlength=n_parts)[:n_parts]
    union = np.bincount(sem[sem >= 0], minlength=n_parts)[:n_parts] + np.bincount(gt_sem[gt_sem >= 0], minlength=n_parts)[:n_parts] - inter

    gt_ids, gt_part = _instance_ids(gt_sem, gt_ins)
    pred_ids = np.asarray(pred.ins, np.int64)
    p_count, g_count = pred.instances, gt_part.size
    pred_part = np.asarray(pred.instance_part, np.int64)
    pred_score = np.asarray(pred.instance_score, np.float64)
    tp = np.zeros(p_count, bool)
    if p_count and g_count:
        pair = (pred_ids >= 0) & (gt_ids >= 0)
        overlap = np.bincount(pred_ids[pair] * g_count + gt_ids[pair], minlength=p_count * g_count).reshape(p_count, g_count)
        p_size = np.bincount(pred_ids[pred_ids >= 0], minlength=p_count)
        g_size = np.bincount(gt_ids[gt_ids >= 0], minlength=g_count)
        iou = overlap / np.maximum(p_size[:, None] + g_size[None, :] - overlap, 1)
        iou[pred_part[:, None] != gt_part[None, :]] = 0
        taken = np.zeros(g_count, bool)
        for p in np.argsort(-pred_score, kind="stable"):
            g = int(iou[p].argmax())
            if iou[p, g] > IOU_THRESHOLD and not taken[g]:
                taken[g] = tp[p] = True
    return ShapeResult(
        intersection=inter,
        union=union,
        pred_part=pred_part,
        pred_score=pred_score,
        pred_tp=tp,
        gt_count=np.bincount(gt_part, minlength=n_parts)[:n_parts],
    )


def partnet_ap(scores: np.ndarray, tp: np.ndarray, positives: int) -> float:
    """PartNet's AP (`eval_utils.compute_ap`, n_bins=100): the mean over recall 0, 0.01, .., 1 of
    the best precision at that recall or above, with precision 1 at recall 0; 0 without predictions."""
    if positives == 0 or len(tp) == 0:
        return 0.0
    hits = np.asarray(tp, bool)[np.argsort(-np.asarray(scores, np.float64), kind="stable")]
    ctp, cfp = np.cumsum(hits), np.cumsum(~hits)
    recall = np.r_[0.0, ctp / positives]
    precision = np.r_[1.0, ctp / (ctp + cfp)]
    best = np.maximum.accumulate(precision[::-1])[::-1]  # best precision at this recall or above
    at = np.searchsorted(recall, np.linspace(0.0, 1.0, 101) - 1e-12)  # first index with recall >= t
    return float(np.where(at < len(recall), best[np.minimum(at, len(recall) - 1)], 0.0).mean())


def average_precision(scores: np.ndarray, tp: np.ndarray, positives: int) -> float:
    """All-point interpolated AP (VOC 2010+): area under the monotone precision envelope."""
    if positives == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    hits = np.asarray(tp, bool)[order]
    ctp, cfp = np.cumsum(hits), np.cumsum(~hits)
    recall = np.concatenate([[0.0], ctp / positives, [1.0]])
    precision = np.concatenate([[0.0], ctp / np.maximum(ctp + cfp, 1), [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    step = np.flatnonzero(recall[1:] != recall[:-1])
    return float(((recall[step + 1] - recall[step]) * precision[step + 1]).sum())


@dataclass
class CategoryMetrics:
    """Accumulates shapes of one category; `summary()` gives per-part IoU/AP and the means (0-100)."""

    parts: tuple[str, ...]
    shapes: list[ShapeResult] = field(default_factory=list)
    protocol: str = "official"  # or "pooled" (see the module docstring)

    def add(self, result: ShapeResult) -> None:
        self.shapes.append(result)

    def summary(self) -> dict:
        """Per-part IoU/AP and their means under `protocol`, plus the other protocol's means
        (`miou_pooled`/`map50_pooled` or `miou_official`/`map50_official`)."""
        main = self._summary(self.protocol)
        other = "pooled" if self.protocol == "official" else "official"
        side = self._summary(other)
        main[f"miou_{other}"], main[f"map50_{other}"] = side["miou"], side["map50"]
        return main

    def _summary(self, protocol: str) -> dict:
        j = len(self.parts)
        inter = sum((s.intersection for s in self.shapes), np.zeros(j))
        union = sum((s.union for s in self.shapes), np.zeros(j))
        gt = sum((s.gt_count for s in self.shapes), np.zeros(j))
        part = np.concatenate([s.pred_part for s in self.shapes]) if self.shapes else np.zeros(0, np.int64)
        score = np.concatenate([s.pred_score for s in self.shapes]) if self.shapes else np.zeros(0)
        tp = np.concatenate([s.pred_tp for s in self.shapes]) if self.shapes else np.zeros(0, bool)
        per_part = {}
        for p, name in enumerate(self.parts):
            mine = part == p
            if protocol == "official":
                having = [s for s in self.shapes if s.gt_count[p] > 0]
                if not having:
                    continue  # in no shape's ground truth: left out
                per_part[name] = {
                    "iou": 100.0 * float(np.mean([s.intersection[p] / max(s.union[p], 1) for s in having])),
                    "ap50": 100.0 * partnet_ap(score[mine], tp[mine], int(gt[p])),
                }
                continue
            if union[p] == 0 and gt[p] == 0 and not mine.any():
                continue  # absent from ground truth and predictions: undefined, left out
            per_part[name] = {
                "iou": 100.0 * inter[p] / union[p] if union[p] else 0.0,
                "ap50": 100.0 * average_precision(score[mine], tp[mine], int(gt[p])),
            }
        ious = [v["iou"] for v in per_part.values()]
        aps = [v["ap50"] for v in per_part.values()]
        return {
            "miou": float(np.mean(ious)) if ious else 0.0,
            "map50": float(np.mean(aps)) if aps else 0.0,
            "shapes": len(self.shapes),
            "parts": per_part,
        }


def overall(summaries: dict[str, dict]) -> dict:
    """Mean over categories of mIoU and mAP50 (each counts once, whatever its size; ones with no scored part are left out)."""
    summaries = {k: v for k, v in summaries.items() if v["parts"]}
    if not summaries:
        return {"miou": 0.0, "map50": 0.0}
    return {
        "miou": float(np.mean([s["miou"] for s in summaries.values()])),
        "map50": float(np.mean([s["map50"] for s in summaries.values()])),
    }
