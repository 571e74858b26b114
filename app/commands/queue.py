"""List a project's scans in review order (`partslip queue --project DIR`): lowest confidence first by default.

Each row: scan, category, confidence, status (unlabeled, predicted, in review, pushed, stale).
`--order iou` puts the worst prediction against a scan's own ground truth first; `--order active`
ranks scans by what labeling them should teach the detector (pipeline.active).
"""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--project", required=True, help="project folder")
    parser.add_argument("--order", choices=("confidence", "iou", "active"), default="confidence", help="review order (default: %(default)s)")
    parser.add_argument("--json", dest="json_path", default=None, help="write the list as JSON")


def run(args: argparse.Namespace) -> int:
    from pipeline.atomic import atomic_write_bytes
    from pipeline.review_queue import queue

    rows = queue(args.project, args.order)
    print(f"{'scan':<32}{'category':<20}{'confidence':>11}  status")
    for r in rows:
        conf = "-" if r.confidence is None else f"{r.confidence:.3f}"
        print(f"{r.scan:<32}{(r.category or '-'):<20}{conf:>11}  {r.status}")
    if args.json_path:
        atomic_write_bytes(args.json_path, (json.dumps([r.to_json() for r in rows], indent=1) + "\n").encode())
    return 0
