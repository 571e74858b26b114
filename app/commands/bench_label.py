"""Batch labeling throughput: scans per minute of `partslip label` on 50k-point scans, local 1
worker, local 2 workers and Ray 2 workers, the scaling ratio (2 workers / 1) and peak memory per worker.

The scans are demo shapes (pipeline.demo, all four categories) at --points; one shape per
category is pushed and tuned first (not timed). Each engine labels a fresh copy of the project;
scans per minute count the whole run (pool or Ray start included, as a user waits for it), and
the per-scan wall and CPU seconds in the workers are given beside it: on a shared machine the
CPU seconds are what a scan costs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

RUNS = (("local", 1), ("local", 2), ("ray", 2))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scans", type=int, default=8, help="scans to label per run (default: %(default)s)")
    parser.add_argument("--points", type=int, default=50_000, help="points per scan (default: %(default)s)")
    parser.add_argument("--json", type=Path, default=None, help="write the table as JSON")


def make_project(folder: Path, scans: int, points: int) -> None:
    """A project of `scans` demo scans plus one pushed, tuned shape per category."""
    from pipeline.atomic import atomic_write_bytes
    from pipeline.demo import CATEGORIES, category_parts, generate, npz_bytes
    from pipeline.store import Store
    from pipeline.worker import run_job, worker_token

    settings = {"name": "bench-label", "detector": "prototype", "categories": {c: list(category_parts(c)) for c in CATEGORIES}}
    atomic_write_bytes(folder / "project.json", json.dumps(settings).encode())
    for k in range(scans):
        category = CATEGORIES[k % len(CATEGORIES)]
        scan = generate(category, seed=100 + k, points=points)
        path = folder / "scans" / f"{category}_{k}.npz"
        atomic_write_bytes(path, npz_bytes(xyz=scan.xyz, rgb=scan.rgb, normal=scan.normal))
        atomic_write_bytes(path.with_suffix(".json"), json.dumps({"category": category, "parts": list(scan.parts)}).encode())
    with Store(folder) as store:
        for category in CATEGORIES:
            store.push(generate(category, seed=0, points=points), category, source=f"bench:{category}")
        worker = worker_token()
        while (job := store.claim_job(worker)) is not None:
            run_job(store, job, worker, log=lambda line: None)


def run(args: argparse.Namespace) -> int:
    from pipeline.atomic import atomic_write_bytes
    from pipeline.batch import label_project
    from pipeline.errors import PartslipError
    from pipeline.predictions import read_prediction

    if args.scans < 2 or args.points < 1000:
        raise PartslipError("bench label: use --scans 2 or more and --points 1000 or more")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        make_project(base, args.scans, args.points)
        for engine, workers in RUNS:
            folder = Path(tmp) / f"{engine}-{workers}"
            shutil.copytree(base, folder)
            summary = label_project(folder, engine=engine, workers=workers, progress=False)
            if summary.failed or summary.labeled != args.scans:
                raise PartslipError(f"bench label: {engine} x{workers} labeled {summary.labeled} of {args.scans} scans "
                                    f"({'; '.join(f.reason for f in summary.failures[:2])})")
            preds = [read_prediction(folder, p.name) for p in sorted((folder / "scans").glob("*.npz"))]
            report = summary.to_json()
            rows.append({
                "engine": engine, "workers": workers, "scans": summary.labeled, "seconds": report["seconds"],
                "scans_per_minute": report["scans_per_minute"],
                "scan_wall_s": round(sum(p.seconds for p in preds) / len(preds), 3),
                "scan_cpu_s": round(sum(p.cpu_seconds for p in preds) / len(preds), 3),
                "peak_mb_per_worker": round(max(p.peak_mb for p in preds), 1),
            })
            print(f"{engine:<6} {workers} workers: {summary.labeled} scans in {summary.seconds:6.1f} s = "
                  f"{report['scans_per_minute']:6.2f} scans/min; per scan {rows[-1]['scan_wall_s']:.2f} s wall "
                  f"{rows[-1]['scan_cpu_s']:.2f} s cpu in the worker; peak {rows[-1]['peak_mb_per_worker']:.0f} MB per worker", flush=True)
    one, two = rows[0]["scans_per_minute"], rows[1]["scans_per_minute"]
    result = {"points": args.points, "runs": rows, "scaling_local_2_over_1": round(two / one, 3) if one else None,
              "scaling_ray_2_over_local_1": round(rows[2]["scans_per_minute"] / one, 3) if one else None}
    print(f"scaling 2 workers / 1: local {result['scaling_local_2_over_1']}, ray {result['scaling_ray_2_over_local_1']}"
          f" ({args.scans} scans of {args.points:,} points)")
    if args.json:
        atomic_write_bytes(args.json, (json.dumps(result, indent=1) + "\n").encode())
    return 0
