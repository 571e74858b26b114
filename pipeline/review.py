"""Review a prediction against a scan's own labels: per-part IoU, and per-part AP50 when the
prediction has instances (PartNet protocol, `pipeline.metrics`, one shape).

`read_prediction` accepts every label file the project reads or writes: a label.npy dict, a plain
integer .npy, our label JSON, our labeled NPZ or PLY, or a prediction NPZ with sem (and ins).
Files go through `pipeline.formats` (the one safe .npy/.npz reader), so a prediction runs no code.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import ScanError
from pipeline.formats import read_arrays, read_label_json, read_label_npy, renamed_errors
from pipeline.metrics import CategoryMetrics, evaluate_shape
from pipeline.scan import Scan
from pipeline.segmentation import Segmentation

PREDICTION_SUFFIXES = (".npy", ".npz", ".json", ".ply")
SEM_KEYS = ("sem", "semantic_seg", "pred_sem")
INS_KEYS = ("ins", "instance_seg", "pred_ins")


@dataclass(frozen=True)
class Review:
    """Scores in percent (0-100). Parts absent from both the labels and the prediction are left out."""

    parts: dict[str, float]  # part -> IoU
    ap50: dict[str, float] | None  # part -> AP50, None when the prediction has no instances
    miou: float
    map50: float | None = None  # mean of ap50, None with it


def _labels_of(path: Path, name: str) -> tuple[object, object, list[str] | None]:
    """(sem, ins or None, the file's part names or None) as stored, not yet checked."""
    suffix = path.suffix.lower()
    if suffix == ".json":
        labels = read_label_json(path)
        return labels["semantic_seg"], labels["instance_seg"], labels.get("parts") or None
    if suffix == ".npy":
        labels = read_label_npy(path, display_name=name)
        return labels["semantic_seg"], labels.get("instance_seg"), labels.get("parts") or None
    if suffix == ".npz":
        arrays = read_arrays(path, display_name=name)
        sem_key = next((k for k in SEM_KEYS if k in arrays), None)
        if sem_key is None:
            raise ScanError(f"{name}: has no per-point labels (one of {', '.join(SEM_KEYS)}); found {', '.join(arrays) or 'nothing'}")
        ins_key = next((k for k in INS_KEYS if k in arrays), None)
        parts = [str(p) for p in np.asarray(arrays["parts"]).reshape(-1)] if "parts" in arrays else None
        sidecar = path.with_suffix(".json")
        if parts is None and sidecar.is_file():
            try:
                parts = json.loads(sidecar.read_text()).get("parts") or None
            except (UnicodeDecodeError, json.JSONDecodeError, AttributeError):
                raise ScanError(f"{sidecar}: is not a valid JSON object with 'parts'; fix or delete it") from None
        return arrays[sem_key], None if ins_key is None else arrays[ins_key], parts
    if suffix == ".ply":
        from pipeline.formats import load_ply

        scan = load_ply(path, point_limit=np.iinfo(np.int64).max)
        if scan.sem is None:
            raise ScanError(f"{name}: the PLY has no sem property, so no labels to review")
        return scan.sem, scan.ins, list(scan.parts) or None
    raise ScanError(f"{name}: unknown prediction format {suffix or '(none)'!r}; use {', '.join(PREDICTION_SUFFIXES)}")


def _per_point(values: object, n: int, name: str, what: str) -> np.ndarray:
    try:
        array = np.asarray(values)
        ok = array.dtype.kind in "iub" or (array.dtype.kind == "f" and np.isfinite(array).all() and (array == np.rint(array)).all())
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ScanError(f"{name}: the {what} are not whole numbers (one integer per point); is it a label file?")
    array = array.reshape(-1).astype(np.int64)
    if array.shape != (n,):
        raise ScanError(f"{name}: {array.shape[0]:,} {what} for a scan of {n:,} points; is it the prediction of this scan?")
    if array.min(initial=-1) < -1:
        raise ScanError(f"{name}: {what} below -1 (-1 marks unlabeled points)")
    return array


def read_prediction(path: str | Path, scan: Scan, display_name: str | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Per-point (sem, ins or None) of a prediction file, sem indexing `scan.parts` (a file that
    names its parts is mapped by name). Bad input raises a one-line ScanError naming the file."""
    path = Path(path)
    name = display_name or str(path)
    if not path.is_file():
        raise ScanError(f"{name}: no such prediction file; pick a label or prediction file of this scan")
    with renamed_errors(path, display_name):
        raw_sem, raw_ins, file_parts = _labels_of(path, name)
    sem = _per_point(raw_sem, scan.n, name, "labels")
    ins = None if raw_ins is None else _per_point(raw_ins, scan.n, name, "instance ids")
    if file_parts is not None and tuple(file_parts) != scan.parts:
        unknown = sorted({file_parts[j] for j in np.unique(sem[sem >= 0]) if j < len(file_parts)} - set(scan.parts))
        if unknown:
            raise ScanError(f"{name}: predicts parts {unknown} that the scan does not have (its parts: {list(scan.parts)})")
        lookup = np.array([scan.parts.index(p) if p in scan.parts else -1 for p in file_parts] + [-1], np.int64)
        sem = lookup[np.where((sem >= 0) & (sem < len(file_parts)), sem, len(file_parts))]
    if sem.max(initial=-1) >= len(scan.parts):
        raise ScanError(f"{name}: label {int(sem.max())} but the scan has only {len(scan.parts)} parts ({', '.join(scan.parts)})")
    if ins is not None and not (ins[sem >= 0] >= 0).any():
        ins = None  # no instances at all: semantic labels only
    return sem.astype(np.int32), None if ins is None else ins.astype(np.int32)


def _segmentation(sem: np.ndarray, ins: np.ndarray, parts: tuple[str, ...]) -> Segmentation:
    """Every labeled (part, instance id) pair is one predicted instance, score 1 (files carry no scores)."""
    labeled = (sem >= 0) & (ins >= 0)
    pairs, inverse = np.unique(np.stack([sem[labeled], ins[labeled]], axis=1), axis=0, return_inverse=True)
    ids = np.full(sem.shape, -1, np.int32)
    ids[labeled] = inverse.reshape(-1)
    part = pairs[:, 0].astype(np.int32) if len(pairs) else np.zeros(0, np.int32)
    return Segmentation(sem.astype(np.int32), ids, part, np.ones(len(part), np.float32), parts)


def review(scan: Scan, sem: np.ndarray, ins: np.ndarray | None = None) -> Review:
    """Per-part IoU (and AP50 when `ins` is given) of a prediction against the scan's own labels."""
    if scan.sem is None:
        raise ScanError(f"{scan.source or 'scan'}: has no labels of its own to review a prediction against; label it first")
    sem = np.asarray(sem, np.int32)
    if sem.shape != (scan.n,) or (ins is not None and np.shape(ins) != (scan.n,)):
        raise ScanError(f"{scan.source or 'scan'}: the prediction has {sem.shape[0]:,} labels for {scan.n:,} points")
    pred_ins = np.full(scan.n, -1, np.int32) if ins is None else np.asarray(ins, np.int32)
    gt_ins = scan.ins if scan.ins is not None else np.full(scan.n, -1, np.int32)
    metrics = CategoryMetrics(scan.parts, protocol="pooled")  # one shape: a part predicted but absent shows 0
    metrics.add(evaluate_shape(scan.sem, gt_ins, _segmentation(sem, pred_ins, scan.parts), len(scan.parts)))
    summary = metrics.summary()
    ap50 = None if ins is None else {p: float(v["ap50"]) for p, v in summary["parts"].items()}
    return Review(
        parts={p: float(v["iou"]) for p, v in summary["parts"].items()},
        ap50=ap50,
        miou=float(summary["miou"]),
        map50=None if ap50 is None else float(summary["map50"]),
    )
