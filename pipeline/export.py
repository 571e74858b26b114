"""Labeled scans out: PartNet-Ensembled label.npy, PLY with label colors, label JSON, labeled NPZ.

Points are written in the file's own coordinates (`scan.original_xyz()`, which undoes the y-up
turn of pipeline.orientation), so labels line up with
the user's original scan; every write is atomic. Each format reads back through
`pipeline.formats` (load_scan, or apply_labels for the label-only files).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_save_npz, atomic_write_bytes
from pipeline.errors import ScanError
from pipeline.formats import PARTSLIP_COMMENT
from pipeline.palette import part_table
from pipeline.scan import Scan

FORMATS = ("label.npy", "ply", "json", "npz")


def label_colors(scan: Scan) -> np.ndarray:
    """Per-point colors by semantic label (unlabeled points gray)."""
    sem = scan.sem if scan.sem is not None else np.full(scan.n, -1, np.int32)
    count = max(len(scan.parts), int(sem.max(initial=-1)) + 1)
    return part_table(count)[np.where(sem >= 0, sem, count)]


def _labels(scan: Scan) -> tuple[np.ndarray, np.ndarray]:
    if scan.sem is None:
        return np.full(scan.n, -1, np.int32), np.full(scan.n, -1, np.int32)
    return scan.sem.astype(np.int32), scan.ins.astype(np.int32)


def label_dict(scan: Scan) -> dict:
    """The PartNet-Ensembled label dict (plus our category and parts, which its readers ignore)."""
    sem, ins = _labels(scan)
    return {"semantic_seg": sem, "instance_seg": ins, "category": scan.category, "parts": list(scan.parts)}


def export_label_npy(scan: Scan, path: str | Path) -> Path:
    """label.npy: np.save of a dict with semantic_seg and instance_seg (-1 = unlabeled)."""
    buf = io.BytesIO()
    np.save(buf, np.array(label_dict(scan), dtype=object), allow_pickle=True)
    return atomic_write_bytes(path, buf.getvalue())


def export_partnete(scan: Scan, folder: str | Path) -> list[Path]:
    """A PartNet-Ensembled shape folder: pc.ply (points and colors) + label.npy."""
    folder = Path(folder)
    return [export_ply(scan, folder / "pc.ply", label_colored=False), export_label_npy(scan, folder / "label.npy")]


def ply_bytes(scan: Scan, label_colored: bool = True) -> bytes:
    """Binary little-endian PLY: x y z (original coordinates), normals, red green blue (label
    colors when labeled, so any viewer shows the parts), the scan's own colors as scan_red/
    scan_green/scan_blue, sem/ins int properties, and category/parts as header comments."""
    labeled = scan.labeled
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if labeled and label_colored:
        fields += [("scan_red", "u1"), ("scan_green", "u1"), ("scan_blue", "u1")]
    if labeled:
        fields += [("sem", "<i4"), ("ins", "<i4")]
    table = np.empty(scan.n, np.dtype(fields))
    xyz, normal = scan.original_xyz(), scan.original_normal()
    for i, axis in enumerate("xyz"):
        table[axis] = xyz[:, i]
        table[f"n{axis}"] = normal[:, i]
    shown = label_colors(scan) if labeled and label_colored else scan.rgb
    for i, channel in enumerate(("red", "green", "blue")):
        table[channel] = shown[:, i]
        if labeled and label_colored:
            table[f"scan_{channel}"] = scan.rgb[:, i]
    if labeled:
        table["sem"], table["ins"] = _labels(scan)
    types = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    lines = ["ply", "format binary_little_endian 1.0", "comment written by PartSLIP Studio"]
    if scan.category:
        lines.append(f"comment {PARTSLIP_COMMENT} category {json.dumps(scan.category)}")
    if scan.parts:
        lines.append(f"comment {PARTSLIP_COMMENT} parts {json.dumps(list(scan.parts))}")
    lines.append(f"element vertex {scan.n}")
    lines += [f"property {types[t]} {name}" for name, t in fields]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii") + table.tobytes()


def export_ply(scan: Scan, path: str | Path, label_colored: bool = True) -> Path:
    return atomic_write_bytes(path, ply_bytes(scan, label_colored))


def label_json(scan: Scan) -> dict:
    """Per-point instance id (-1 = unlabeled) and an object table: one object per (part,
    instance) pair, numbered from 0, with its part name and point count."""
    sem, ins = _labels(scan)
    labeled = sem >= 0
    pairs, inverse = np.unique(np.stack([sem[labeled], ins[labeled]], axis=1), axis=0, return_inverse=True)
    instance = np.full(scan.n, -1, np.int64)
    instance[labeled] = inverse.reshape(-1)
    counts = np.bincount(inverse.reshape(-1), minlength=len(pairs))
    parts = list(scan.parts)
    if len(pairs) and int(pairs[:, 0].max()) >= len(parts):
        raise ScanError(f"{scan.source}: semantic label {int(pairs[:, 0].max())} has no part name; set the parts before exporting")
    objects = [{"id": i, "part": parts[int(s)], "sem": int(s), "source_instance": int(k), "points": int(c)}
               for i, ((s, k), c) in enumerate(zip(pairs, counts))]
    return {"source": scan.source, "category": scan.category, "parts": parts, "points": scan.n,
            "instance": instance.tolist(), "objects": objects}


def export_json(scan: Scan, path: str | Path) -> Path:
    return atomic_write_bytes(path, json.dumps(label_json(scan), separators=(",", ":")).encode())


def export_npz(scan: Scan, path: str | Path) -> list[Path]:
    """The labeled-scan NPZ (unit-sphere y-up xyz plus center/scale, and the rotation when the file
    was not y-up, back to the original) + its .json."""
    path = Path(path)
    arrays = {"xyz": scan.xyz, "rgb": scan.rgb, "normal": scan.normal,
              "center": np.asarray(scan.center, np.float64), "scale": np.float64(scan.scale)}
    if not np.array_equal(scan.rotation, np.eye(3)):
        arrays["rotation"] = np.asarray(scan.rotation, np.float64)
    if scan.labeled:
        arrays["sem"], arrays["ins"] = _labels(scan)
    meta = {"category": scan.category, "id": path.stem, "parts": list(scan.parts), "points": scan.n,
            "source": scan.source, "notices": list(scan.notices)}
    return [atomic_save_npz(path, **arrays),
            atomic_write_bytes(path.with_suffix(".json"), (json.dumps(meta, indent=1) + "\n").encode())]


def export_scan(scan: Scan, path: str | Path, fmt: str | None = None) -> list[Path]:
    """Write `scan` as `fmt` (label.npy, ply, json, npz), chosen by the suffix when fmt is None.
    label.npy to a path without a .npy suffix writes a PartNet-Ensembled folder (pc.ply + label.npy)."""
    path = Path(path)
    if fmt is None:
        fmt = {".npy": "label.npy", ".ply": "ply", ".json": "json", ".npz": "npz"}.get(path.suffix.lower())
        if fmt is None:
            raise ScanError(f"{path}: cannot tell the export format from the suffix; use .npy, .ply, .json or .npz, or give --format")
    if fmt not in FORMATS:
        raise ScanError(f"{path}: unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    if fmt == "label.npy":
        return [export_label_npy(scan, path)] if path.suffix.lower() == ".npy" else export_partnete(scan, path)
    if fmt == "ply":
        return [export_ply(scan, path)]
    if fmt == "json":
        return [export_json(scan, path)]
    return export_npz(scan, path)


def export_all(scan: Scan, stem: str | Path) -> list[Path]:
    """The app's "export": <stem>_label.npy, <stem>.ply and <stem>_labels.json side by side."""
    stem = Path(stem)
    return [export_label_npy(scan, stem.with_name(stem.name + "_label.npy")),
            export_ply(scan, stem.with_name(stem.name + ".ply")),
            export_json(scan, stem.with_name(stem.name + "_labels.json"))]
