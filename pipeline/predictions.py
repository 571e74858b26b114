"""Per-scan predictions on disk: predictions/<scan stem>.npz (+ .json), written atomically.

The NPZ holds `sem`, `ins` (int32 per point) and `instance_score` (float32 per instance); the JSON
beside it says where it came from (detector spec, prompt version, confidence, seconds, the scan's
content hash). The NPZ is written first and the JSON second, and the store row last, so a prediction
whose JSON is readable is complete, and a kill at any moment leaves the previous files or the new
ones. Predictions made by other models (label.npy, NPZ or our label JSON, matched to scans by file
stem) are imported into the same files.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_save_npz, atomic_write_bytes
from pipeline.errors import ScanError

FOLDER = "predictions"
HASH_CHUNK = 1 << 20


@dataclass(frozen=True, eq=False)
class Prediction:
    """One scan's proposal, as a worker returns it (arrays + provenance) or as read back from disk."""

    scan: str  # file name under scans/
    category: str | None
    parts: tuple[str, ...]
    sem: np.ndarray  # (N,) int32, -1 = none
    ins: np.ndarray  # (N,) int32, -1 = none
    instance_score: np.ndarray  # (I,) float32
    detector: str
    prompt_version: int | None
    confidence: float
    seconds: float  # wall seconds of load + prepare + propose in the worker
    cpu_seconds: float
    content_hash: str
    descriptor: np.ndarray | None = None  # pipeline.active.shape_descriptor, for --order active
    iou: float | None = None  # part mIoU against the scan's own labels, where it has them
    source: str = "label"
    peak_mb: float = 0.0  # peak resident memory of the worker process that made it


def content_hash(path: Path) -> str:
    """sha1 of what a scan is made of: its file (or a folder's files) and its sidecar .json."""
    digest = hashlib.sha1()
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    sidecar = path.with_suffix(".json")
    if not path.is_dir() and path.suffix.lower() != ".json" and sidecar.is_file():
        files.append(sidecar)
    for f in files:
        digest.update(str(f.relative_to(path) if path.is_dir() else f.name).encode() + b"\0")
        with open(f, "rb") as stream:
            while chunk := stream.read(HASH_CHUNK):
                digest.update(chunk)
    return digest.hexdigest()


def stem_of(scan: str) -> str:
    return Path(scan).stem if Path(scan).suffix else Path(scan).name


def prediction_stem(project_folder: Path, scan: str) -> Path:
    return Path(project_folder) / FOLDER / stem_of(scan)


def write_prediction(project_folder: Path, prediction: Prediction) -> str:
    """Write the NPZ, then the JSON (both atomic); returns the stem relative to the project."""
    stem = prediction_stem(project_folder, prediction.scan)
    arrays = {
        "sem": np.asarray(prediction.sem, np.int32),
        "ins": np.asarray(prediction.ins, np.int32),
        "instance_score": np.asarray(prediction.instance_score, np.float32),
    }
    if prediction.descriptor is not None:
        arrays["descriptor"] = np.asarray(prediction.descriptor, np.float32)
    atomic_save_npz(stem.with_suffix(".npz"), **arrays)
    meta = {
        "scan": prediction.scan,
        "category": prediction.category,
        "parts": list(prediction.parts),
        "detector": prediction.detector,
        "prompt_version": prediction.prompt_version,
        "confidence": round(float(prediction.confidence), 6),
        "seconds": round(float(prediction.seconds), 4),
        "cpu_seconds": round(float(prediction.cpu_seconds), 4),
        "peak_mb": round(float(prediction.peak_mb), 1),
        "content_hash": prediction.content_hash,
        "iou": None if prediction.iou is None else round(float(prediction.iou), 6),
        "source": prediction.source,
        "points": int(len(arrays["sem"])),
        "instances": int(len(arrays["instance_score"])),
    }
    atomic_write_bytes(stem.with_suffix(".json"), (json.dumps(meta, indent=1) + "\n").encode())
    return f"{FOLDER}/{stem.name}"


def read_prediction(project_folder: Path, scan: str) -> Prediction:
    """The prediction of `scan` as written by `write_prediction`; ScanError (one line) when a file
    is missing, truncated or does not belong with the other."""
    stem = prediction_stem(project_folder, scan)
    hint = f"run `partslip label --project {project_folder} --force` to redo it"
    npz, meta_path = stem.with_suffix(".npz"), stem.with_suffix(".json")
    from pipeline.formats import read_arrays

    try:
        meta = json.loads(meta_path.read_text())
        arrays = read_arrays(npz)
    except FileNotFoundError as exc:
        raise ScanError(f"{exc.filename}: prediction file is missing; {hint}") from None
    except ScanError as exc:
        raise ScanError(f"{exc}; {hint}") from None
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as exc:
        raise ScanError(f"{meta_path}: prediction file is damaged ({type(exc).__name__}); {hint}") from None
    missing = [k for k in ("sem", "ins", "instance_score") if k not in arrays]
    if missing or not isinstance(meta, dict):
        raise ScanError(f"{npz}: prediction lacks {', '.join(missing) or 'its metadata'}; {hint}")
    if len(arrays["sem"]) != meta.get("points") or len(arrays["ins"]) != len(arrays["sem"]):
        raise ScanError(f"{npz}: prediction has {len(arrays['sem'])} labels but its JSON says {meta.get('points')}; {hint}")
    return Prediction(
        scan=meta.get("scan", scan), category=meta.get("category"), parts=tuple(meta.get("parts", ())),
        sem=arrays["sem"].astype(np.int32), ins=arrays["ins"].astype(np.int32),
        instance_score=arrays["instance_score"].astype(np.float32), detector=meta.get("detector", ""),
        prompt_version=meta.get("prompt_version"), confidence=float(meta.get("confidence", 0.0)),
        seconds=float(meta.get("seconds", 0.0)), cpu_seconds=float(meta.get("cpu_seconds", 0.0)),
        content_hash=meta.get("content_hash", ""), descriptor=arrays.get("descriptor"), iou=meta.get("iou"),
        source=meta.get("source", "label"), peak_mb=float(meta.get("peak_mb", 0.0)),
    )


def to_segmentation(prediction: Prediction):
    """The prediction as a pipeline Segmentation (each instance's part is its points' part)."""
    from pipeline.segmentation import Segmentation

    count = len(prediction.instance_score)
    part = np.zeros(count, np.int32)
    labeled = prediction.ins >= 0
    part[prediction.ins[labeled]] = prediction.sem[labeled]
    return Segmentation(prediction.sem, prediction.ins, part, prediction.instance_score, tuple(prediction.parts))


def clean_partial(project_folder: Path) -> int:
    """Remove temp files a killed run left in predictions/ (atomic writes' hidden .tmp files)."""
    folder = Path(project_folder) / FOLDER
    removed = 0
    if folder.is_dir():
        for path in folder.glob(".*.tmp"):
            path.unlink(missing_ok=True)
            removed += 1
    return removed


# ------------------------------------------------------------------ predictions made elsewhere

OUTSIDE_SUFFIXES = (".npy", ".npz", ".json")


def read_outside(path: Path, n_points: int, parts: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    """(sem, ins, instance_score, parts) of another model's per-point prediction for a scan of
    `n_points` points: a label.npy (dict or plain semantic array), an NPZ with sem/ins (and
    optionally instance_score, or semantic_seg/instance_seg), or our label JSON. Semantic labels
    index the file's own part list when it has one (JSON), else the category's `parts`."""
    from pipeline.formats import read_label_json, read_label_npy

    path = Path(path)
    suffix = path.suffix.lower()
    score = None
    own_parts: tuple[str, ...] = ()
    if suffix == ".json":
        labels = read_label_json(path)
        own_parts = tuple(labels.get("parts") or ())
        sem, ins = labels["semantic_seg"], labels["instance_seg"]
    elif suffix == ".npy":
        labels = read_label_npy(path)
        sem, ins = labels["semantic_seg"], labels.get("instance_seg")
    elif suffix == ".npz":
        from pipeline.formats import read_arrays

        z = read_arrays(path)
        sem_key = "sem" if "sem" in z else "semantic_seg" if "semantic_seg" in z else None
        if sem_key is None:
            raise ScanError(f"{path}: holds no 'sem' (or 'semantic_seg') array; an outside prediction NPZ needs per-point sem and ins")
        sem = z[sem_key]
        ins_key = "ins" if "ins" in z else "instance_seg" if "instance_seg" in z else None
        ins = z[ins_key] if ins_key else None
        score = z.get("instance_score")
    else:
        raise ScanError(f"{path}: unknown prediction format {suffix!r}; use label.npy, .npz (sem, ins) or our label .json")
    try:
        sem = np.asarray(sem).reshape(-1).astype(np.int64)
        ins = np.full(sem.shape, -1, np.int64) if ins is None else np.asarray(ins).reshape(-1).astype(np.int64)
    except (TypeError, ValueError) as exc:
        raise ScanError(f"{path}: labels are not integer arrays ({exc}); write one integer per point") from None
    if len(sem) != n_points or len(ins) != n_points:
        raise ScanError(f"{path}: {len(sem):,} labels for a scan of {n_points:,} points; the prediction belongs to another scan")
    parts_used = own_parts or parts
    if sem.min(initial=-1) < -1 or sem.max(initial=-1) >= len(parts_used):
        raise ScanError(f"{path}: semantic labels must lie in -1..{len(parts_used) - 1} (the parts {list(parts_used)})")
    if own_parts and tuple(own_parts) != tuple(parts):
        lookup = np.array([parts.index(p) if p in parts else -1 for p in own_parts] + [-1], np.int64)
        sem = lookup[np.where(sem >= 0, sem, len(own_parts))]
    ins = np.where(sem >= 0, ins, -1)
    # instances are renumbered 0..I-1 over (part, id) pairs, as our own predictions are
    keys = np.where(sem >= 0, sem * (int(ins.max(initial=0)) + 2) + ins + 1, -1)
    uniq, inverse = np.unique(keys[keys >= 0], return_inverse=True)
    dense = np.full(n_points, -1, np.int64)
    dense[keys >= 0] = inverse.ravel()
    count = len(uniq)
    if score is None or len(np.asarray(score).reshape(-1)) != count:
        score = np.ones(count, np.float32)  # no scores given: every instance fully trusted
    return sem.astype(np.int32), dense.astype(np.int32), np.asarray(score, np.float32).reshape(-1), tuple(parts)


def outside_files(folder: Path) -> dict[str, Path]:
    """Prediction files of `folder` by the scan stem they belong to: <stem>.npy/.npz/.json, or a
    PartNet-Ensembled <stem>/label.npy folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ScanError(f"{folder}: no such folder; pass --from a folder of predictions (label.npy, .npz or .json per scan)")
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.is_dir() and (path / "label.npy").is_file():
            found[path.name] = path / "label.npy"
        elif path.is_file() and path.suffix.lower() in OUTSIDE_SUFFIXES and not path.name.startswith("."):
            known = found.get(path.stem)  # an NPZ's sidecar .json is not a second prediction
            if known is None or OUTSIDE_SUFFIXES.index(path.suffix.lower()) < OUTSIDE_SUFFIXES.index(known.suffix.lower()):
                found[path.stem] = path
    return found
