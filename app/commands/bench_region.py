"""`partslip bench region`: region-click quality and CPU on demo scans, the full point graph vs the
voxel-sample graph that scans over pipeline.region_graph.SAMPLE_ABOVE points use (issue 14).

From nothing, app.annotator clicks each ground-truth instance AGILE3D's way through
EditSession.region_click (the UI's code); reported per graph: clicks per instance, mean IoU after
the first click, mean final IoU, median CPU ms of a region click (the editing model's, no server).
At or under SAMPLE_ABOVE points both graphs are the same code path, so the rows must agree.
"""

from __future__ import annotations

import argparse
import json
import time

SHAPES = (("Chair", 0), ("Table", 0), ("StorageFurniture", 0), ("Kettle", 0), ("Chair", 1), ("Table", 1))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--points", type=int, default=300_000, help="points per demo scan (default: %(default)s)")
    parser.add_argument("--graphs", default="full,sampled", help="full, sampled or both (default: %(default)s)")
    parser.add_argument("--shapes", type=int, default=len(SHAPES), help=f"the first this many of {len(SHAPES)} demo shapes")
    parser.add_argument("--borders", action="store_true", help="a learned border model (pipeline.borders) fit on two other demo shapes of the category")
    parser.add_argument("--json", dest="json_path", default=None, help="also write the rows and totals to this file")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    import pipeline.region_graph as rg
    from app.annotator import annotate_regions
    from app.editing import EditSession, global_instances
    from pipeline.atomic import atomic_write_bytes
    from pipeline.demo import generate
    from pipeline.superpoints import compute_superpoints, knn_edges

    graphs = [g.strip() for g in args.graphs.split(",") if g.strip()]
    rows, default = [], rg.SAMPLE_ABOVE
    try:
        for category, seed in SHAPES[: args.shapes]:
            scan = generate(category, seed=seed, points=args.points)
            sp, edges = compute_superpoints(scan), knn_edges(scan.xyz, 10)
            gt_sem, gt_ins = global_instances(scan.sem, scan.ins)
            for graph in graphs:
                rg.SAMPLE_ABOVE = 10**12 if graph == "full" else default
                levels = rg.compute_levels(scan, known={0.05: sp})
                session = EditSession(scan, sp, parts=scan.parts)
                session.set_levels(levels)
                if args.borders:
                    from pipeline.borders import fit

                    session.set_borders(fit([generate(category, seed=seed + s, points=50_000) for s in (10, 11)]))
                built = time.process_time()
                session._regions.get(scan, levels)  # the graph is built before the clicks are timed
                built = time.process_time() - built
                cpu, click = [], session.region_click

                def timed(*a, **kw):
                    c = time.process_time()
                    out = click(*a, **kw)
                    cpu.append(1000 * (time.process_time() - c))
                    return out

                session.region_click = timed
                out = annotate_regions(session, gt_sem, gt_ins, edges)
                row = {"shape": f"{category}_{seed}", "graph": graph, "clicks": out.clicks, "instances": int(gt_ins.max() + 1),
                       "iou1": round(float(np.mean(out.iou1)), 4), "final_iou": round(float(np.mean(out.final_iou)), 4),
                       "click_cpu_ms": round(float(np.median(cpu)), 2), "graph_cpu_s": round(built, 2)}
                rows.append(row)
                print(f"{row['shape']:20s} {graph:8s} {row['clicks']:4d} clicks / {row['instances']:3d} instances  IoU@1 {row['iou1']:.3f}"
                      f"  final {row['final_iou']:.3f}  {row['click_cpu_ms']:.1f} ms cpu a click, graph+levels {built:.2f} s cpu", flush=True)
    finally:
        rg.SAMPLE_ABOVE = default
    totals = {}
    for graph in graphs:
        mine = [r for r in rows if r["graph"] == graph]
        totals[graph] = {
            "clicks_per_instance": round(sum(r["clicks"] for r in mine) / max(sum(r["instances"] for r in mine), 1), 3),
            "iou1": round(float(np.mean([r["iou1"] for r in mine])), 4),
            "final_iou": round(float(np.mean([r["final_iou"] for r in mine])), 4),
            "click_cpu_ms": round(float(np.median([r["click_cpu_ms"] for r in mine])), 2),
        }
        t = totals[graph]
        print(f"{graph:8s} {args.points:,} points: {t['clicks_per_instance']:.2f} clicks per instance, IoU@1 {t['iou1']:.3f},"
              f" final IoU {t['final_iou']:.3f}, median {t['click_cpu_ms']:.1f} ms cpu a region click")
    if args.json_path:
        atomic_write_bytes(args.json_path, (json.dumps({"points": args.points, "rows": rows, "totals": totals}, indent=1) + "\n").encode())
    return 0
