"""Run the pipeline over labeled scans and report mIoU / mAP50 per category (PartNet protocol).

Every labeled scan in --data is rendered, split into superpoints, detected and lifted; scores are
accumulated per category and averaged over categories. `--shots K` tunes the detector on the first
K shapes of each category (seeded shuffle; the same as pushing them into a project's few-shot
store) and evaluates the rest. `--detector simulated:mild|harsh` is an evaluation instrument (boxes
made from the ground truth with controlled errors) for measuring the lifting, not a real detector.
"""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="folder of labeled scans (labeled-scan NPZ + .json, or other labeled formats)")
    parser.add_argument("--detector", required=True, metavar="SPEC", help="detector spec: prototype, owlv2:<folder>, simulated:mild, ...")
    parser.add_argument("--lifting", choices=("voting", "naive", "official"), default="voting", help="superpoint voting (default), the naive baseline, or the official release's rules (LiftOptions.official())")
    parser.add_argument(
        "--grouping", choices=("boxes", "components"), default="boxes", help="instances from box coverage (default) or connected components"
    )
    parser.add_argument(
        "--shots", type=_non_negative, nargs="+", default=[0], metavar="K", help="few-shot shapes per category given to the detector's tuning (several: one row each)"
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the per-category shuffle behind --shots")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S", help="the protocol: average every K over these draws")
    parser.add_argument("--train", default=None, metavar="DIR", help="the protocol: draw the few-shot shapes from DIR, test on every shape of --data")
    parser.add_argument("--split", choices=("dev", "val"), default=None, help="the protocol on the fixed dev split (pipeline/data/dev_split.json) of --data; val: its training pools only, split again, for choosing settings without the dev test shapes")
    parser.add_argument("--limit", type=_positive, default=None, metavar="N", help="evaluate at most N shapes per category (quick runs)")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the scores as JSON")


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} is negative")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not a positive count")
    return value


def _progress_bar():
    """A tqdm bar on stderr over the shapes, fed by evaluate's "[done/total] shape: ..." lines."""
    import re
    import sys

    from tqdm import tqdm

    bar = tqdm(desc="eval", unit="shape", file=sys.stderr)

    def progress(line: str) -> None:
        counted = re.match(r"\[(\d+)/(\d+)\]", line)
        if counted:
            bar.total = int(counted[2])
            bar.update(int(counted[1]) - bar.n)
        bar.write(line, file=sys.stderr)

    return bar, progress


def run(args: argparse.Namespace) -> int:
    from pipeline.atomic import atomic_write_bytes
    from pipeline.detectors import load_detector
    from pipeline.evaluate import evaluate, format_report
    from pipeline.lifting import LiftOptions

    detector = load_detector(args.detector)
    options = LiftOptions.official() if args.lifting == "official" else LiftOptions(method=args.lifting, grouping=args.grouping)
    if args.train or args.split or args.seeds or len(args.shots) > 1:
        return _protocol(args, detector, options)
    (shots,) = args.shots
    bar, progress = _progress_bar()
    (report,) = evaluate(args.data, detector, [options], shots=shots, seed=args.seed, limit=args.limit, progress=progress)
    bar.close()
    print(f"shots {shots}" + (f" (seed {args.seed})" if shots else ""))
    print(format_report(report))
    if args.json:
        atomic_write_bytes(args.json, json.dumps(report.to_json(), indent=1).encode())
    return 0


def _protocol(args: argparse.Namespace, detector, options) -> int:
    """Few-shot from --train (or the dev split's training pool), every test shape of --data."""
    from pathlib import Path

    from pipeline.atomic import atomic_write_bytes
    from pipeline.errors import ScanError
    from pipeline.protocol import format_grid, load_dev_split, pools, run_protocol, val_split

    if 0 in args.shots:
        raise ScanError("--shots 0 has nothing to draw for the protocol; give K >= 1 (or drop --train/--split/--seeds)")
    if not args.train and not args.split:
        raise ScanError("the protocol needs --train DIR (shapes to draw from) or --split dev; without them --shots takes one K")
    data = Path(args.data)
    train, test = pools(Path(args.train) if args.train else data, data, (val_split(load_dev_split()) if args.split == "val" else load_dev_split()) if args.split else None)
    import sys

    from tqdm import tqdm

    seeds = args.seeds or [args.seed]
    bar = tqdm(total=len(args.shots) * len(seeds), desc="eval (K, seed)", unit="run", file=sys.stderr)

    def progress(line: str) -> None:  # one line per finished (K, seed)
        bar.write(line, file=sys.stderr)
        bar.update(1)

    grid = run_protocol(train, test, detector, args.shots, seeds, options, limit=args.limit, progress=progress)
    bar.close()
    print(format_grid(grid))
    if args.json:
        atomic_write_bytes(args.json, json.dumps(grid.to_json(), indent=1).encode())
    return 0
