"""Review a prediction against a scan's own labels: per-part IoU, and AP50 when it has instances.

The prediction may be a label.npy, a plain integer .npy, a label JSON, a labeled NPZ or PLY, or a
prediction NPZ with sem (and ins); its labels index the scan's parts (or are mapped by the part
names the file carries). `--json` writes {"parts": {part: {"iou", "ap50"?}}, "miou", "map50"?} (0-100).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scan", type=Path, required=True, help="the labeled scan (any format load_scan reads)")
    parser.add_argument("--prediction", type=Path, required=True, help="per-point labels of the same scan (.npy, .npz, .json, .ply)")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the scores as JSON (atomically)")


def review_json(result) -> dict:
    """The --json document of a pipeline.review.Review."""
    parts = {p: {"iou": iou} for p, iou in result.parts.items()}
    if result.ap50 is not None:
        for p, ap in result.ap50.items():
            parts[p]["ap50"] = ap
    doc = {"parts": parts, "miou": result.miou}
    if result.map50 is not None:
        doc["map50"] = result.map50
    return doc


def run(args: argparse.Namespace) -> int:
    from pipeline.atomic import atomic_write_bytes
    from pipeline.errors import ScanError
    from pipeline.formats import load_scan
    from pipeline.review import read_prediction, review

    scan = load_scan(args.scan)
    if not scan.labeled:
        raise ScanError(f"{args.scan}: has no part labels of its own; review compares a prediction with the scan's labels")
    sem, ins = read_prediction(args.prediction, scan)
    result = review(scan, sem, ins)
    width = max([len(p) for p in result.parts] + [4])
    print(f"{'part':<{width}}  {'IoU':>6}" + ("  AP50" if result.ap50 is not None else ""))
    for part, iou in sorted(result.parts.items(), key=lambda kv: kv[1]):
        ap = "" if result.ap50 is None else f"  {result.ap50[part]:5.1f}"
        print(f"{part:<{width}}  {iou:6.1f}{ap}")
    print(f"{'mIoU':<{width}}  {result.miou:6.1f}" + ("" if result.map50 is None else f"  {result.map50:5.1f} (mAP50)"))
    if args.json is not None:
        atomic_write_bytes(args.json, (json.dumps(review_json(result), indent=1) + "\n").encode())
    return 0
