"""Per-stage seconds of the PartSLIP engine on one demo scan: views, superpoints, lifting.

Boxes come from the simulated detector (an evaluation instrument spoiling the demo scan's own
ground truth), so no model is needed and only the engine is timed. Issue 3 targets on the 2-core
reference machine for 100k points, 10 views at 800x800, about 100 boxes: views 0.5 s,
superpoints 1.5 s, lifting 0.3 s. Issue 14 targets for 1M points: views 1.5 s, superpoints 5 s
on one core (superpoints run on one thread: compare their CPU seconds on a loaded machine).
Also prints the process's peak memory (the scan, 10 views and their uv arrays dominate it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TARGETS = {"views": 0.5, "superpoints": 1.5, "lifting": 0.3}
TARGETS_1M = {"views": 1.5, "superpoints": 5.0}  # issue 14, for scans of 1M points or more


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--points", type=int, default=100_000, help="points of the demo scan (default: %(default)s)")
    parser.add_argument("--category", default="Chair", help="demo category (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="demo shape seed (default: %(default)s)")
    parser.add_argument("--size", type=int, default=800, help="view size in pixels (default: %(default)s)")
    parser.add_argument("--detector", default="simulated:mild", help="simulated detector spec (default: %(default)s)")
    parser.add_argument("--repeat", type=int, default=3, help="runs per stage; the best is reported (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's own choice)")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")


def run(args: argparse.Namespace) -> int:
    import resource

    import torch

    from pipeline.atomic import atomic_write_bytes
    from pipeline.demo import generate
    from pipeline.detectors import load_detector
    from pipeline.errors import PartslipError
    from pipeline.lifting import lift
    from pipeline.scene import Scene
    from pipeline.superpoints import compute_superpoints
    from pipeline.timing import best_time
    from pipeline.views import CPU_THREADS, render_views

    if args.points < 100:
        raise PartslipError(f"--points {args.points}: too few for a benchmark; use at least 100")
    if not args.detector.startswith("simulated"):
        raise PartslipError(f"--detector {args.detector}: bench pipeline times the engine only; use a simulated:... spec")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    scan = generate(args.category, seed=args.seed, points=args.points)
    render_views(scan, size=64)  # warm-up: imports and allocator, not counted
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}
    seconds["views"], cpu["views"], views = best_time(lambda: render_views(scan, size=args.size), args.repeat)
    seconds["superpoints"], cpu["superpoints"], superpoints = best_time(lambda: compute_superpoints(scan), args.repeat)
    scene = Scene(scan, views, superpoints)
    detections = load_detector(args.detector).detect(scene, scan.parts)
    seconds["lifting"], cpu["lifting"], _ = best_time(lambda: lift(scene, detections), args.repeat)

    print(f"{scan.n:,} points ({args.category} seed {args.seed}), {views.k} views at {args.size}x{args.size}, "
          f"{superpoints.count} superpoints, {detections.m} boxes ({args.detector}); best of {args.repeat}, "
          f"{torch.get_num_threads()} torch threads (views on the CPU: {CPU_THREADS or 'the same'})")
    targets = {**TARGETS, **TARGETS_1M} if scan.n >= 1_000_000 else TARGETS
    for stage, value in seconds.items():
        verdict = "ok" if value <= targets[stage] else "over"
        print(f"  {stage:<12} {value:7.3f} s wall  {cpu[stage]:7.3f} s cpu   (target {targets[stage]} s, {verdict})")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak memory  {peak_mb:7.0f} MB")
    if args.json is not None:
        report = {"points": scan.n, "superpoints": superpoints.count, "boxes": detections.m,
                  "stages": {k: round(v, 4) for k, v in seconds.items()},
                  "cpu": {k: round(v, 4) for k, v in cpu.items()}, "peak_rss_mb": round(peak_mb)}
        atomic_write_bytes(args.json, json.dumps(report, indent=1).encode())
    return 0
