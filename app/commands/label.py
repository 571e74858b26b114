"""Propose every scan of a project in batch (`partslip label --project DIR`), or import predictions made elsewhere (`--from DIR`).

Each scan with a category is proposed with its category's newest prompt and recorded under
predictions/ (NPZ + JSON, atomic) with a store row; scans whose prediction is current (same
content, same prompt version) and scans already pushed are skipped unless --force. `--engine ray`
runs one Ray task per scan, on the cluster at --ray-address or on a local Ray instance.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--project", required=True, help="project folder (project.json, scans/)")
    parser.add_argument("--scans", default=None, help="only scans whose file name matches this glob (e.g. 'Chair_*')")
    parser.add_argument("--engine", choices=("local", "ray"), default="local", help="local process pool (default) or Ray tasks")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (local) or CPUs of the local Ray instance (default: cores)")
    parser.add_argument("--ray-address", default=None, help="join a running Ray cluster (e.g. 10.0.0.1:6379 or auto)")
    parser.add_argument("--force", action="store_true", help="redo scans whose prediction is current (and pushed ones)")
    parser.add_argument("--from", dest="source", default=None, help="import per-point predictions from this folder instead (label.npy, .npz, .json by scan stem)")
    parser.add_argument("--json", dest="json_path", default=None, help="write the summary as JSON")


def run(args: argparse.Namespace) -> int:
    from pipeline.atomic import atomic_write_bytes
    from pipeline.batch import import_predictions, label_project

    if args.source:
        summary = import_predictions(args.project, args.source)
    else:
        summary = label_project(args.project, scans=args.scans, engine=args.engine, workers=args.workers,
                                ray_address=args.ray_address, force=args.force)
    for failure in summary.failures:
        print(f"failed: {failure.reason}", file=sys.stderr)
    report = summary.to_json()
    verb = "imported" if args.source else "labeled"
    print(f"{report['scans']} scans: {report['labeled']} {verb}, {report['skipped']} skipped, {report['failed']} failed"
          f" in {report['seconds']:.1f} s ({report['scans_per_minute']:.1f} scans/min, {report['engine']}, {report['workers']} workers)")
    if args.json_path:
        atomic_write_bytes(args.json_path, (json.dumps(report, indent=1) + "\n").encode())
    return 0
