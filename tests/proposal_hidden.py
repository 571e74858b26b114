"""The raw proposal's instances by detector score and their best IoU with a ground-truth
instance (issue 12, a dev tool; not a test module): are the instances pipeline.confidence hides
(score under SURE) worth showing?  python -m tests.proposal_hidden CAPDIR [MIN_STORED]"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str]) -> int:
    from app.editing import global_instances
    from pipeline.evaluate import load_labeled
    from pipeline.formats import read_arrays

    folder, least = Path(argv[0]), int(argv[1]) if len(argv) > 1 else 4
    bins = np.array([0.0, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 1.01])
    table = {}
    for m in sorted(folder.glob("*.json")):
        meta = json.loads(m.read_text())
        if meta["stored"] < least or not meta["proposal"]:
            continue
        a = read_arrays(m.with_suffix(".npz"))
        scan = load_labeled(Path(meta["path"]))
        gs, gi = global_instances(scan.sem, scan.ins)
        for k, score in enumerate(a["raw_score"]):
            mine = a["raw_ins"] == k
            if not mine.any():
                continue
            part = a["raw_part"][k]
            best = 0.0
            for g in np.unique(gi[mine & (gi >= 0)]):
                t = (gi == g) & (gs == part)
                best = max(best, float((t & mine).sum() / (t | mine).sum()))
            key = (int(np.digitize(score, bins)) - 1, int(np.digitize(best, bins)) - 1)
            table[key] = table.get(key, 0) + 1
    print("rows: detector score bin, columns: best IoU with a ground-truth instance of its part")
    print(f"{'score':<12}" + "".join(f"{f'{bins[j]:.1f}+':>7}" for j in range(len(bins) - 1)))
    for i in range(len(bins) - 1):
        print(f"{f'{bins[i]:.1f}-{bins[i + 1]:.1f}':<12}" + "".join(f"{table.get((i, j), 0):>7}" for j in range(len(bins) - 1)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
