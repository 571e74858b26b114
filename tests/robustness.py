"""The robustness table of issue 11: the few-shot protocol on the dev split, canonical test shapes
against their z-up, rotated, no-normals and 10k-point copies (tests/copies.py), one process.

    OPENBLAS_NUM_THREADS=1 python -m tests.robustness --data ../shared/data/fused --shots 8 --seeds 0 1 2

gives the same numbers as writing each kind of copy with `python -m tests.copies ... --split dev`
and running `partslip eval --split dev --train ../shared/data/fused --data COPIES --detector
prototype --shots 8 --seeds 0 1 2` on it, in one process: the training shapes' superpoints are
computed once for every kind. `--cache DIR` keeps superpoints on disk by the scan's content (they
are deterministic for a scan), so a change to the detector re-measures in minutes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from tests.copies import KINDS, write_copy


def cache_superpoints(folder: Path) -> None:
    """Remember compute_superpoints' output on disk, keyed by the scan's points, normals and colors
    and the superpoint parameters (pipeline.store.superpoint_cut)."""
    import pipeline.detectors.prototype as prototype
    import pipeline.superpoints as superpoints
    from pipeline.store import superpoint_cut

    compute = superpoints.compute_superpoints
    cut = superpoint_cut().encode()  # before the patch below: it reads compute_superpoints' defaults
    folder.mkdir(parents=True, exist_ok=True)

    def cached(scan, *args, **kwargs):
        if args or set(kwargs) - {"estimated_normal_weight"}:
            return compute(scan, *args, **kwargs)
        options = json.dumps(kwargs, sort_keys=True).encode() if kwargs else b""  # the prototype's variants pass one
        digest = hashlib.sha1(cut + options + scan.xyz.tobytes() + scan.normal.tobytes() + scan.rgb.tobytes()).hexdigest()
        path = folder / f"{digest}.npz"
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                return superpoints.Superpoints(labels=z["labels"], edges=z["edges"])
        sp = compute(scan, **kwargs)
        np.savez(path, labels=sp.labels, edges=sp.edges)
        return sp

    superpoints.compute_superpoints = cached
    prototype.compute_superpoints = cached


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=Path, help="../shared/data/fused")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--shots", nargs="+", type=int, default=[8])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--detector", default="prototype")
    parser.add_argument("--categories", nargs="+", default=None, help="only these categories of the split")
    parser.add_argument("--cache", type=Path, default=None, help="keep superpoints here between runs")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    from pipeline.detectors import load_detector
    from pipeline.protocol import load_dev_split, pools, run_protocol

    if args.cache:
        cache_superpoints(args.cache)
    split = load_dev_split()
    if args.categories:
        split = {c: v for c, v in split.items() if c in args.categories}
    stems = {i for v in split.values() for i in v["test"]}
    detector = load_detector(args.detector)
    rows, out = [], {}
    with tempfile.TemporaryDirectory(prefix="partslip-copies-") as tmp:
        for kind in args.kinds:
            folder = Path(tmp) / kind
            folder.mkdir()
            for src in sorted(args.data.glob("*.npz")):
                if src.stem in stems:
                    write_copy(src, folder, kind)
            train, test = pools(args.data, folder, split)
            grid = run_protocol(train, test, detector, args.shots, args.seeds, progress=lambda line: print(f"{kind}: {line}", file=sys.stderr, flush=True))
            out[kind] = grid.to_json()
            for k in grid.shots():
                row = grid.row(k)
                rows.append((kind, k, row["overall"], {c: s["miou"] for c, s in row["categories"].items()}))
    base = {k: o["miou"] for kind, k, o, _ in rows if kind == "canonical"}
    print(f"{'input':<10} {'K':>2} {'mIoU':>6} {'mAP50':>6} {'loss':>6}   per category mIoU")
    for kind, k, o, cats in rows:
        loss = f"{o['miou'] - base[k]:+6.1f}" if k in base and kind != "canonical" else f"{'':>6}"
        print(f"{kind:<10} {k:>2} {o['miou']:>6.1f} {o['map50']:>6.1f} {loss}   " + "  ".join(f"{c} {v:.1f}" for c, v in cats.items()))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
