"""One captured state's clicks on one ground-truth instance, with what each Ctrl-click's own region
took and what the re-solve changed (issue 12 diagnosis, a dev tool; not a test module).

    python -m tests.proposal_probe CAPDIR STATE G [NAME=VALUE ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str]) -> int:
    from app import annotator as A
    from app.editing import global_instances
    import pipeline.region as region
    from tests.proposal_replay import _shape, session_of
    from pipeline.formats import read_arrays
    from tests.replay import apply_overrides

    folder, state, want = Path(argv[0]), argv[1], int(argv[2])
    apply_overrides(argv[3:])
    meta = json.loads((folder / f"{state}.json").read_text())
    arrays = read_arrays(folder / f"{state}.npz")
    scan, _, _, edges = _shape(meta["path"])
    gt_sem, gt_ins = global_instances(scan.sem, scan.ins)
    session = session_of(meta, arrays)
    seen = {}
    real_neg = region.negative_region

    def neg_hook(graph, levels, negative, positive, *rest):
        got = real_neg(graph, levels, negative, positive, *rest)
        seen["taken"] = got
        return got

    import app.editing as editing

    editing.negative_region = neg_hook
    sizes = np.bincount(gt_ins[gt_ins >= 0])
    claimed: set[int] = set()
    for g in np.argsort(-sizes, kind="stable"):
        truth = gt_ins == g
        part = int(gt_sem[truth][0])
        instance = A._best_instance(session, truth, part, claimed)
        ious = [A._iou(session.ins == instance, truth) if instance is not None else 0.0]
        if instance is not None and ious[0] < A.FRESH_BELOW:
            instance = None
        while ious[-1] < A.TARGET_IOU and len(ious) <= A.MAX_CLICKS:
            held = session.ins == instance if instance is not None else np.zeros(len(truth), bool)
            point = A.click_point(scan.xyz, edges, truth ^ held)
            neg = not truth[point]
            seen.clear()
            got = session.region_click(point, part, instance, negative=neg)
            instance = got if got >= 0 else instance
            now = session.ins == instance
            ious.append(A._iou(now, truth))
            if g == want:
                gone, new = held & ~now, now & ~held
                t = seen.get("taken")
                extra = f" own region {int(t.sum())} ({int((t & truth).sum())} of the instance, {int((t & held).sum())} held)" if t is not None else ""
                sd = session.seeds[instance]
                print(f"{'-' if neg else '+'} iou {ious[-2]:.3f} -> {ious[-1]:.3f}: removed {int(gone.sum())} ({int((gone & truth).sum())} right to keep), "
                      f"added {int(new.sum())} ({int((new & truth).sum())} right){extra}; wrong held left {int((now & ~truth).sum())}, missed {int((truth & ~now).sum())}; price {sd.price:.4g}")
        if instance is not None:
            claimed.add(int(instance))
        if g == want:
            break
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
