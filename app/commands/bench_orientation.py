"""`partslip bench orientation`: what the up axis is worth to a proposal. The prototype detector
is tuned on --train y-up demo chairs, then proposes a chair written z-up, once as read (lying on
its side, what the app showed before it had an Up axis) and once turned upright (Up axis z).
Prints the mIoU (pipeline.review, against the chair's own labels) and the instance count of each,
with wall and CPU seconds (the machine is shared)."""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--points", type=int, default=8000, help="points per chair (default: %(default)s)")
    parser.add_argument("--train", type=int, default=3, help="y-up chairs the detector is tuned on (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=5, help="the demo seed of the proposed chair (default: %(default)s)")
    parser.add_argument("--json", dest="json_path", default=None, help="write {lying: {miou, instances}, upright: {...}}")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.demo import generate
    from pipeline.detectors import load_detector
    from pipeline.orientation import reorient, up_rotation
    from pipeline.review import review
    from pipeline.scene import prepare, propose

    t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    train = [generate("Chair", seed=s, points=args.points) for s in range(args.train)]
    detector = load_detector("prototype")
    prompt = detector.tune(train, train[0].parts)
    upright = generate("Chair", seed=args.seed, points=args.points)
    lying = reorient(upright, up_rotation("z").T)  # a z-up file read as if it were y-up
    result = {}
    true = len(np.unique(upright.ins[upright.ins >= 0]))
    for name, scan in (("lying", lying), ("upright", upright)):
        _, seg = propose(prepare(scan), scan.parts, detector, prompt)
        r = review(scan, seg.sem, seg.ins)
        result[name] = {"miou": round(r.miou, 1), "instances": int(seg.instances), "parts": {p: round(v, 1) for p, v in r.parts.items()}}
        print(f"{name:8s} mIoU {r.miou:5.1f}  instances {seg.instances:3d} (true {true})  "
              + ", ".join(f"{p} {v:.0f}" for p, v in r.parts.items()))
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    print(f"wall {time.perf_counter() - t0:.0f} s, CPU {c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime:.0f} s")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(result, indent=1) + "\n")
    return 0
