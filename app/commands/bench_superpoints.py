"""Superpoint purity, counts and seconds per shape over a folder of labeled scans.

Purity = share of points whose superpoint's majority ground-truth instance (-1 its own class) is
their own: the ceiling superpoint voting can reach. Issue 3 asks for at least 0.97 on
../shared/data/fused.

`--dense N` reads a folder of PartNet-Mobility shapes (../shared/data/raw) instead and makes a
dense virtual scan of each at N points, as `partslip import --point-limit N` makes it (issue 14:
purity on 1M-point scans no lower than on the
same shapes at 50k, whose fused 50k scans are scored beside them when ../fused has them).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

DEFAULT_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "fused"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of labeled scans (default: %(default)s)")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers to this JSON file")
    parser.add_argument("--reg", type=float, default=0.05, help="cut-pursuit regularization (default: %(default)s)")
    parser.add_argument("--dense", type=int, default=0, metavar="N",
                        help="--data is a raw PartNet-Mobility folder: score dense virtual scans of N points of its shapes")
    parser.add_argument("--shapes", type=int, default=0, help="with --dense: at most this many shapes, one per category first (0 = all)")
    parser.add_argument("--cache", type=Path, default=None, help="with --dense: keep the dense scans here as NPZ (made once)")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.errors import PartslipError
    from pipeline.evaluate import load_labeled, scan_files
    from pipeline.superpoints import compute_superpoints, majority

    if args.dense:
        if args.dense < 100:
            raise PartslipError(f"--dense {args.dense}: too few points for a dense scan; use e.g. 1000000")
        items = [(f"{f.parent.name}_{f.name}", lambda f=f: dense_scan(f, args.dense, args.cache)) for f in raw_shapes(args.data, args.shapes)]
    else:
        items = [(p.stem, lambda p=p: load_labeled(p)) for p in scan_files(args.data)]
    if not items:
        raise PartslipError(f"{args.data}: no labeled scans found; point --data at a folder of labeled NPZ scans (or raw shapes with --dense)")
    fused = args.data.parent / "fused"
    rows, same = [], []
    for name, load in items:
        scan = load()
        start, start_cpu = time.perf_counter(), time.process_time()
        sp = compute_superpoints(scan, reg=args.reg)
        seconds, cpu = time.perf_counter() - start, time.process_time() - start_cpu
        best = majority(sp.labels, scan.ins, sp.count)
        pure = int((best[sp.labels] == scan.ins).sum())
        rows.append((scan.category or "", scan.n, pure, sp.count, seconds, cpu))
        line = f"{name:<32} {scan.n:>9,} pts {sp.count:>6} superpoints  purity {pure / scan.n:.4f}  {seconds:.2f} s ({cpu:.2f} s cpu)"
        if args.dense and (fused / f"{name}.npz").exists():
            small = load_labeled(fused / f"{name}.npz")
            sp50 = compute_superpoints(small, reg=args.reg)
            pure50 = int((majority(sp50.labels, small.ins, sp50.count)[sp50.labels] == small.ins).sum())
            same.append((small.n, pure50, sp50.count))
            line += f"   | fused {small.n:,} pts: {sp50.count} superpoints, purity {pure50 / small.n:.4f}"
        print(line, flush=True)
    categories = {}
    for cat in sorted({r[0] for r in rows}):
        sel = [r for r in rows if r[0] == cat]
        categories[cat] = {
            "shapes": len(sel),
            "purity": sum(r[2] for r in sel) / sum(r[1] for r in sel),
            "median_superpoints": float(np.median([r[3] for r in sel])),
        }
    result = {
        "reg": args.reg,
        "shapes": len(rows),
        "purity": sum(r[2] for r in rows) / sum(r[1] for r in rows),
        "median_superpoints": float(np.median([r[3] for r in rows])),
        "seconds_per_shape": float(np.mean([r[4] for r in rows])),
        "cpu_seconds_per_shape": float(np.mean([r[5] for r in rows])),
        "median_points": float(np.median([r[1] for r in rows])),
        "categories": categories,
    }
    if same:
        result["fused_same_shapes"] = {
            "shapes": len(same),
            "purity": sum(s[1] for s in same) / sum(s[0] for s in same),
            "median_superpoints": float(np.median([s[2] for s in same])),
        }
    print(f"\n{'category':<20} {'shapes':>6} {'purity':>8} {'median sp':>10}")
    for cat, c in categories.items():
        print(f"{cat:<20} {c['shapes']:>6} {c['purity']:>8.4f} {c['median_superpoints']:>10.0f}")
    print(
        f"\noverall purity {result['purity']:.4f} over {len(rows)} shapes (reg {args.reg}); "
        f"median superpoints {result['median_superpoints']:.0f}; {result['seconds_per_shape']:.2f} s per shape, "
        f"{result['cpu_seconds_per_shape']:.2f} s cpu ({result['median_points']:,.0f} points median)"
    )
    if same:
        s = result["fused_same_shapes"]
        print(f"the same {s['shapes']} shapes' fused 50k scans: purity {s['purity']:.4f}, median superpoints {s['median_superpoints']:.0f}")
    if args.json:
        from pipeline.atomic import atomic_write_bytes

        atomic_write_bytes(args.json, json.dumps(result, indent=1).encode())
    return 0


def raw_shapes(raw: Path, limit: int = 0) -> list[Path]:
    """Shape folders raw/<Category>/<id>/, round-robin over categories (sorted) so a limit spans them."""
    by_category = [sorted(p for p in c.iterdir() if (p / "result.json").exists()) for c in sorted(raw.iterdir()) if c.is_dir()]
    order = [shapes[i] for i in range(max(map(len, by_category), default=0)) for shapes in by_category if i < len(shapes)]
    return order[:limit] if limit > 0 else order


def dense_scan(folder: Path, points: int, cache: Path | None):
    """A labeled virtual scan of `points` points of a PartNet-Mobility shape (cached as NPZ):
    what `partslip import FOLDER --out F --point-limit POINTS` writes."""
    from pipeline.evaluate import load_labeled
    from pipeline.export import export_npz
    from pipeline.formats import load_scan

    path = cache / f"{folder.parent.name}_{folder.name}_{points}.npz" if cache else None
    if path is not None and path.exists():
        return load_labeled(path)
    scan = load_scan(folder, point_limit=points, dense_mesh=True)
    if path is not None:
        export_npz(scan, path)
    return scan
