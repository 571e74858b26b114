"""Region clicks from nothing with and without the store's instance sizes (pipeline.region.SIZE_TOL),
per category of the dev split, as app.annotator clicks (AGILE3D's protocol):

    OPENBLAS_NUM_THREADS=1 python -m tests.size_prior --data ../shared/data/fused --on pool
    OPENBLAS_NUM_THREADS=1 python -m tests.size_prior --data ../shared/data/fused --on test --no-sizes

`--on pool` labels each training-pool shape with the sizes of the pool's other shapes (leave one
out: the tuning set); `--on test` labels the test shapes with the sizes of the whole pool (judged
once). No proposal and no learned borders: only the size prior differs between the two runs, so
the numbers isolate it. A development tool like tests.robustness; prints clicks per category and
the mean over categories of clicks per part instance.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

CATEGORIES = ("Table", "StorageFurniture", "Refrigerator", "Oven", "Bottle")  # the acceptance run's five


def sizes_from(shapes, parts) -> dict[int, np.ndarray]:
    """The size prior a prompt tuned on `shapes` carries, read as Propose reads it."""
    from pipeline.instances import stored_shares

    return stored_shares([(s.sem, s.ins) for s in shapes], parts)


def label(scan, sizes: dict[int, np.ndarray] | None):
    """app.annotator's clicks on `scan` from nothing, with `sizes` as the session's size prior."""
    from app.annotator import annotate_regions
    from app.editing import EditSession, global_instances
    from pipeline.region import compute_levels
    from pipeline.scene import prepare
    from pipeline.superpoints import knn_edges

    scene = prepare(scan)
    session = EditSession(scan, scene.superpoints, parts=scan.parts)
    session.set_levels(compute_levels(scan, known={0.05: scene.superpoints}))
    session.set_sizes(sizes)
    gt_sem, gt_ins = global_instances(scan.sem, scan.ins)
    return annotate_regions(session, gt_sem, gt_ins, knn_edges(scan.xyz, 10))


def main(argv: list[str] | None = None) -> int:
    from pipeline.evaluate import load_labeled
    from pipeline.protocol import load_dev_split

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="../shared/data/fused")
    parser.add_argument("--on", choices=("pool", "test"), default="pool")
    parser.add_argument("--no-sizes", action="store_true", help="the same clicks without the size prior")
    parser.add_argument("--categories", nargs="+", default=list(CATEGORIES))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    split = load_dev_split()
    rows = {}
    for category in args.categories:
        pool = {i: load_labeled(args.data / f"{i}.npz") for i in split[category]["train"]}
        ids = list(pool) if args.on == "pool" else split[category]["test"]
        clicks = instances = capped = 0
        for shape_id in ids:
            scan = pool.get(shape_id) or load_labeled(args.data / f"{shape_id}.npz")
            others = [s for i, s in pool.items() if i != shape_id]
            out = label(scan, None if args.no_sizes else sizes_from(others, scan.parts))
            clicks, instances = clicks + out.clicks, instances + len(out.instance_clicks)
            capped += sum(c >= 20 for c in out.instance_clicks)
            print(f"  {shape_id}: {out.clicks} clicks for {len(out.instance_clicks)} instances", flush=True)
        rows[category] = {"clicks": clicks, "instances": instances, "capped": capped, "per_instance": round(clicks / max(instances, 1), 3)}
        print(f"{category}: {clicks} clicks, {instances} instances, {rows[category]['per_instance']:.2f} per instance, {capped} capped", flush=True)
    mean = float(np.mean([r["per_instance"] for r in rows.values()]))
    print(f"all: {sum(r['clicks'] for r in rows.values())} clicks, {mean:.3f} per instance (mean over categories)")
    if args.json:
        args.json.write_text(json.dumps({"on": args.on, "sizes": not args.no_sizes, "categories": rows, "mean_per_instance": mean}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
