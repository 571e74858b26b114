"""Issue 12 and 13's acceptance run and its tables, as the closing notes report them.

A development tool like tests.robustness, kept in the repo so the run and its tables do not
depend on scripts that vanish with a machine:

    python -m tests.acceptance run --data ../shared/data/fused --out DIR [--streams 4]
    python -m tests.acceptance report DIR [--before DIR]

`run` calls `partslip simulate --data D --category C --pick active --orders 5 --json DIR/sim_C.json`
for the five largest categories, in parallel streams (one process each, niced, one BLAS thread).
Order 0 is the active choice (issue 13); orders 1-4 are the file order and the three seeded
shuffles that `--orders 4` gives, and issue 12's numbers read those four.

`report` prints, per category and as the mean of the five: clicks per part instance once 4+
shapes are stored, NoC@90, IoU after one click, from nothing (each shape once), the share of
instances that ended at the click cap, the same on the shapes after the first 8 files (not tuned
on), clicks per instance by store size, and issue 13's total clicks per order: the active
choice against the random orders' mean, and the bound (each shape at the fewest clicks it took
in any order).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

CATEGORIES = ("StorageFurniture", "Bottle", "Table", "Oven", "Refrigerator")
STREAMS = (("StorageFurniture",), ("Table",), ("Bottle", "Refrigerator"), ("Oven",))  # about equal CPU time each
COLUMNS = (0, 1, 2, 4, 8, 16)  # by_store_size buckets 0, 1, 2-3, 4-7, 8-15, and 16 or more together
CAP = 20  # app.annotator's clicks per instance at most
TUNED = 8  # the first files of each category, which earlier rounds tuned on


def run(data: Path, out: Path, streams: int) -> int:
    """Every category's simulate, `streams` at a time; returns the worst exit status."""
    out.mkdir(parents=True, exist_ok=True)
    groups = STREAMS if streams == len(STREAMS) else tuple((c,) for c in CATEGORIES)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    running: list[tuple[subprocess.Popen, list[str]]] = []
    pending = [list(g) for g in groups]
    worst = 0
    started = time.time()

    def start(group: list[str]) -> None:
        category = group.pop(0)
        command = [
            "nice", "-n", "5", sys.executable, "-m", "app.cli", "simulate", "--data", str(data), "--category", category,
            "--pick", "active", "--orders", "5", "--json", str(out / f"sim_{category}.json"),
        ]
        log = open(out / f"sim_{category}.log", "w")
        running.append((subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), group))
        print(f"{time.strftime('%H:%M:%S')} started {category}", flush=True)

    while pending and len(running) < streams:
        start(pending.pop(0))
    while running:
        time.sleep(5)
        for proc, group in list(running):
            if proc.poll() is None:
                continue
            running.remove((proc, group))
            worst = max(worst, proc.returncode)
            if group:
                start(group)
            elif pending:
                start(pending.pop(0))
    print(f"done in {time.time() - started:.0f} s, worst exit status {worst}")
    return worst


def _load(folder: Path) -> dict[str, dict]:
    return {c: json.loads((folder / f"sim_{c}.json").read_text()) for c in CATEGORIES if (folder / f"sim_{c}.json").exists()}


def category_numbers(result: dict) -> dict:
    """Issue 12's and 13's numbers of one category's `simulate --pick active --orders 5` JSON."""
    from app.commands.simulate_report import bucket_start

    rows = result["shapes"]
    rest = [r for r in rows if r["order"] >= 1]
    file_ids = [r["id"] for r in rows if r["order"] == 1]
    tuned = set(file_ids[:TUNED])

    def per_instance(got: list[dict], key: str = "clicks") -> float | None:
        inst = sum(r["instances"] for r in got)
        return sum(r[key] for r in got) / inst if inst else None

    def mean(values: list[float]) -> float | None:
        return sum(values) / len(values) if values else None

    four = [r for r in rest if r["stored"] >= 4]
    once = {r["id"]: r for r in rows}.values()
    totals = [sum(r["clicks"] for r in rows if r["order"] == k) for k in range(result["orders"])]
    cheapest: dict[str, int] = {}
    for r in rows:
        cheapest[r["id"]] = min(cheapest.get(r["id"], 10**9), r["clicks"])
    return {
        "four": per_instance(four),
        "four_instances": sum(r["instances"] for r in four),
        "noc90": mean([v for r in four for v in r["instance_noc90"]]),
        "iou1": mean([v for r in four for v in r["instance_iou1"]]),
        "nothing": per_instance(list(once), "scratch_clicks"),
        "capped": mean([float(v >= CAP) for r in four for v in r["instance_clicks"]]),
        "untuned": per_instance([r for r in four if r["id"] not in tuned]),
        "untuned_labelings": sum(1 for r in four if r["id"] not in tuned),
        "buckets": [per_instance([r for r in rest if min(bucket_start(r["stored"]), COLUMNS[-1]) == lo]) for lo in COLUMNS],
        "totals": totals,
        "bound": sum(cheapest.values()),
    }


def _f(value: float | None, digits: int = 2) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def report(folder: Path, before: Path | None) -> None:
    now = {c: category_numbers(r) for c, r in _load(folder).items()}
    old = {c: category_numbers(r) for c, r in _load(before).items()} if before else {}

    def moved(c: str, key: str, digits: int = 2) -> str:
        value = _f(now[c][key], digits)
        return f"{_f(old[c][key], digits)} -> {value}" if c in old else value

    print("| category | 4+ stored: clicks / instance | NoC@90 | IoU@1 | from nothing | capped at 20 (4+) | 4+ after the first 8 files |")
    print("|---|---|---|---|---|---|---|")
    for c, n in now.items():
        capped = f"{n['capped']:.1%}" if n["capped"] is not None else ""
        print(f"| {c} | {moved(c, 'four')} | {_f(n['noc90'])} | {_f(n['iou1'])} | {_f(n['nothing'])} | {capped}"
              f" | {moved(c, 'untuned')} ({n['untuned_labelings']}) |")
    if len(now) == len(CATEGORIES):
        mean = sum(n["four"] for n in now.values()) / len(now)
        nothing = sum(n["nothing"] for n in now.values()) / len(now)
        was = f"{sum(n['four'] for n in old.values()) / len(old):.2f} -> " if len(old) == len(CATEGORIES) else ""
        print(f"| **mean** | {was}**{mean:.2f}** (target <= 3.5) | | | {nothing:.2f} (target <= 8) | | |")
    print()
    print("| category | " + " | ".join(f"{lo}+" if lo == COLUMNS[-1] else (f"{lo}" if lo < 2 else f"{lo}-{2 * lo - 1}") for lo in COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for c, n in now.items():
        cells = [_f(v) + (f" ({_f(o)})" if o is not None and _f(o) != _f(v) else "")
                 for v, o in zip(n["buckets"], old[c]["buckets"] if c in old else [None] * len(COLUMNS))]
        print(f"| {c} | " + " | ".join(cells) + " |")
    print()
    print("| category | active | file order | random orders | random mean | active against random mean | bound | bound against random mean |")
    print("|---|---|---|---|---|---|---|---|")
    sums = [0.0, 0.0, 0.0]
    for c, n in now.items():
        t = n["totals"]
        random = t[2:]
        rmean = sum(random) / len(random)
        sums[0] += t[0]
        sums[1] += rmean
        sums[2] += n["bound"]
        print(f"| {c} | {t[0]} | {t[1]} | {', '.join(map(str, random))} | {rmean:.1f} | {t[0] / rmean - 1:+.1%}"
              f" | {n['bound']} | {n['bound'] / rmean - 1:+.1%} |")
    if sums[1]:
        print(f"| **all** | **{sums[0]:.0f}** | | | {sums[1]:.1f} | **{sums[0] / sums[1] - 1:+.1%}** (target <= -15%)"
              f" | {sums[2]:.0f} | {sums[2] / sums[1] - 1:+.1%} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run")
    r.add_argument("--data", type=Path, required=True)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--streams", type=int, default=len(STREAMS))
    p = sub.add_parser("report")
    p.add_argument("folder", type=Path)
    p.add_argument("--before", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.command == "run":
        return run(args.data, args.out, args.streams)
    report(args.folder, args.before)
    return 0


if __name__ == "__main__":
    sys.exit(main())
