"""Proposal replays for issue 12: what a proposal costs to fix, instance by instance.

Not a test module (pytest collects only test_*.py). Two steps:

capture: `partslip simulate`'s own run (app.commands.simulate.run, unchanged) with two hooks
that only copy arrays: each shape's raw proposal (the detector's segmentation before
pipeline.confidence drops the unsure instances, with its scores), the probabilities and the
border model the session got, per order and store size. The run's JSON is the real one.

    PYTHONPATH=$PWD python -m tests.proposal_replay capture --out CAPDIR -- \
        --data ../shared/data/fused --category Oven --orders 2 --json F

replay: each captured state (stored >= --min-stored) labeled again by app.annotator's loop,
traced (a copy of annotate_regions that also records per ground-truth instance the proposal's
IoU at start, whether it was continued, and each click's sign and IoU); NAME=VALUE sets a module
constant first (module.NAME, e.g. region.PROPOSED=0.1, confidence.SURE=0.8, click_rules.ANCHOR=False).
The proposal shown is rebuilt from the raw one by pipeline.confidence (`shown`, or sure_instances
where the module has none), so its gating constants replay too. --scratch also labels each
shape from nothing. Prints totals and a table by the proposal's start IoU against the same
instance from nothing.

    PYTHONPATH=$PWD python -m tests.proposal_replay replay CAPDIR/Oven --scratch region.PROPOSED=0.1
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pipeline.formats import read_arrays
from tests.replay import apply_overrides

BINS = (-1.0, 0.0, 0.3, 0.5, 0.7, 0.8, 0.9, 1.01)  # start IoU bins (-1: no proposal overlapping it)


# ----- capture -----
def capture(out: Path, sim_args: list[str]) -> int:
    import app.annotator as annotator
    import app.commands.simulate as simulate
    import app.commands.simulate_region as simulate_region
    import pipeline.confidence as confidence

    out.mkdir(parents=True, exist_ok=True)
    real_annotate, real_sim, real_sure = annotator.annotate_regions, simulate_region.simulate_regions, confidence.sure_instances
    state = {"order": -1, "ids": {}, "seen": set(), "count": 0, "raw": None}

    def sure_hook(seg, *a, **k):
        state["raw"] = seg
        return real_sure(seg, *a, **k)

    def annotate_hook(session, gt_sem, gt_ins, edges, *a, **k):
        key = id(session.scan)
        if key not in state["seen"]:  # the first labeling of a shape in an order is the store's
            state["seen"].add(key)
            shape = state["ids"][key]
            stored = state["count"]
            state["count"] += 1
            raw = state["raw"]
            arrays = {"sem": session.sem.copy(), "ins": session.ins.copy()}
            if raw is not None:
                arrays.update(raw_sem=raw.sem, raw_ins=raw.ins, raw_part=raw.instance_part, raw_score=raw.instance_score)
            if session.probabilities is not None:
                arrays["probabilities"] = session.probabilities
            name = f"o{state['order']}_{stored:02d}_{shape}"
            np.savez_compressed(out / f"{name}.npz", **arrays)
            meta = {
                "shape": shape, "stored": stored, "order": state["order"], "path": str(state["paths"][shape]),
                "borders": session._regions._borders, "parts": list(session.parts), "proposal": raw is not None,
            }
            (out / f"{name}.json").write_text(json.dumps(meta))
        state["raw"] = None
        return real_annotate(session, gt_sem, gt_ins, edges, *a, **k)

    def sim_hook(scans, ids, *a, **k):
        state["order"] += 1
        state["ids"] = {id(s): i for s, i in zip(scans, ids)}
        state["seen"], state["count"], state["raw"] = set(), 0, None
        return real_sim(scans, ids, *a, **k)

    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    args = parser.parse_args(sim_args)
    from pipeline.evaluate import scan_files

    state["paths"] = {f.stem: f.resolve() for f in scan_files(Path(args.data))}
    annotator.annotate_regions, simulate_region.simulate_regions, confidence.sure_instances = annotate_hook, sim_hook, sure_hook
    try:
        return simulate.run(args)
    finally:
        annotator.annotate_regions, simulate_region.simulate_regions, confidence.sure_instances = real_annotate, real_sim, real_sure


# ----- replay -----
_SHAPES: dict[str, tuple] = {}


def _shape(path: str):
    """(scan, scene, levels, edges) as simulate_regions builds them (cached per process)."""
    if path not in _SHAPES:
        from pipeline.evaluate import load_labeled
        from pipeline.region import compute_levels
        from pipeline.scene import prepare
        from pipeline.superpoints import knn_edges

        scan = load_labeled(Path(path))
        scene = prepare(scan)
        levels = compute_levels(scan, known={0.05: scene.superpoints})
        _SHAPES[path] = (scan, scene, levels, knn_edges(scan.xyz, 10))
    return _SHAPES[path]


def session_of(meta: dict, arrays, fresh: bool = False):
    """The EditSession simulate_regions hands the annotator for this captured state (`fresh`: from nothing)."""
    from app.editing import EditSession
    from pipeline import confidence
    from pipeline.segmentation import Segmentation

    scan, scene, levels, _ = _shape(meta["path"])
    parts = tuple(meta["parts"])
    session = EditSession(scan, scene.superpoints, parts=parts)
    session.set_levels(levels)
    if fresh:
        return session
    if meta["proposal"]:
        raw = Segmentation(arrays["raw_sem"], arrays["raw_ins"], arrays["raw_part"], arrays["raw_score"], parts)
        shown = getattr(confidence, "shown", None)
        seg = shown(raw, scene, meta) if shown is not None else confidence.sure_instances(raw, confidence.SURE)
        session.set_segmentation(seg)
    session.set_probabilities(arrays["probabilities"] if "probabilities" in arrays else None)
    session.set_borders(meta["borders"])
    return session


def traced(session, gt_sem, gt_ins, edges, target: float | None = None) -> list[dict]:
    """app.annotator.annotate_regions's loop (COPIES off, JUNK_MODE remove), per ground-truth
    instance: its points, part, the proposal's IoU at start (-1: none overlaps it), whether it
    was continued, the clicks (sign, IoU after). The last row is the junk removals."""
    from app import annotator as A

    target = A.TARGET_IOU if target is None else target
    xyz = session.scan.xyz
    count = int(gt_ins.max()) + 1 if gt_ins.size else 0
    sizes = np.bincount(gt_ins[gt_ins >= 0], minlength=count)
    claimed: set[int] = set()
    rows = []
    for g in np.argsort(-sizes, kind="stable"):
        truth = gt_ins == g
        part = int(gt_sem[truth][0])
        instance = A._best_instance(session, truth, part, claimed)
        ious = [A._iou(session.ins == instance, truth) if instance is not None else 0.0]
        start = ious[0] if instance is not None else -1.0
        held0 = int((session.ins == instance).sum()) if instance is not None else 0
        if instance is not None and ious[0] < A.FRESH_BELOW:
            instance = None
        continued = instance is not None
        signs, sizes_after, prices = [], [], []
        while ious[-1] < target and len(ious) <= A.MAX_CLICKS:
            held = session.ins == instance if instance is not None else np.zeros(len(truth), bool)
            point = A.click_point(xyz, edges, truth ^ held)
            neg = not truth[point]
            got = session.region_click(point, part, instance, negative=neg)
            instance = got if got >= 0 else instance
            ious.append(A._iou(session.ins == instance, truth) if instance is not None else 0.0)
            signs.append("-" if neg else "+")
            sizes_after.append(int((session.ins == instance).sum()) if instance is not None else 0)
            seeds = session.seeds.get(instance) if instance is not None else None
            prices.append(None if seeds is None or seeds.price is None else round(float(seeds.price), 5))
        if instance is not None:
            claimed.add(int(instance))
        rows.append({
            "g": int(g), "points": int(sizes[g]), "part": part, "start": round(start, 4), "held": held0,
            "continued": continued, "clicks": len(ious) - 1, "ious": [round(v, 3) for v in ious], "signs": "".join(signs),
            "sizes": sizes_after, "prices": prices,
        })
    junk = 0
    for j in sorted(set(np.unique(session.ins[session.ins >= 0]).tolist()) - claimed):
        if (session.ins == j).mean() >= A.JUNK_MIN:
            session.remove(j)
            junk += 1
    rows.append({"junk": junk})
    return rows


def replay(folder: Path, min_stored: int, max_stored: int, scratch: bool, assignments: list[str], dump: Path | None, only: str | None) -> dict:
    from app.editing import global_instances

    apply_overrides(assignments)
    results = []
    metas = sorted(folder.glob("*.json"))
    for mpath in metas:
        meta = json.loads(mpath.read_text())
        if not min_stored <= meta["stored"] <= max_stored or (only and only not in mpath.stem):
            continue
        arrays = read_arrays(mpath.with_suffix(".npz"))
        scan, _, _, edges = _shape(meta["path"])
        gt_sem, gt_ins = global_instances(scan.sem, scan.ins)
        rows = traced(session_of(meta, arrays), gt_sem, gt_ins, edges)
        entry = {"state": mpath.stem, "shape": meta["shape"], "stored": meta["stored"], "rows": rows}
        if scratch:
            entry["scratch"] = traced(session_of(meta, arrays, fresh=True), gt_sem, gt_ins, edges)
        clicks = sum(r.get("clicks", 0) for r in rows) + rows[-1]["junk"]
        entry["clicks"] = clicks
        results.append(entry)
        extra = f", from nothing {sum(r.get('clicks', 0) for r in entry['scratch'])}" if scratch else ""
        print(f"{mpath.stem}: {clicks} clicks for {len(rows) - 1} instances{extra}", flush=True)
    total = sum(e["clicks"] for e in results)
    inst = sum(len(e["rows"]) - 1 for e in results)
    print(f"TOTAL {total} clicks, {inst} instances, {total / max(inst, 1):.3f} per instance  {' '.join(assignments)}")
    if scratch:
        print(by_start(results))
    if dump:
        dump.write_text(json.dumps(results))
    return {"total": total, "instances": inst, "results": results}


def replay_odds(folder: Path, min_stored: int, max_stored: int, scratch: bool, assignments: list[str], dump: Path | None, only: str | None) -> None:
    """`replay` on a tests.replay capture (its category folder): the sessions as tests.replay rebuilds them."""
    from tests.replay import Replayer

    apply_overrides(assignments)
    rep = Replayer(folder)
    metas = sorted((json.loads(p.read_text()) for p in (folder / "sessions").glob("*.json")), key=lambda m: (m["id"], m["order"]))
    results = []
    for meta in metas:
        if not min_stored <= meta["stored"] <= max_stored or (only and only not in meta["name"]):
            continue
        session, (gt_sem, gt_ins), edges = rep.session(meta)
        rows = traced(session, gt_sem, gt_ins, edges)
        entry = {"state": meta["name"], "shape": meta["id"], "stored": meta["stored"], "rows": rows, "captured": meta["clicks"]}
        if scratch:
            from app.editing import EditSession

            fresh = EditSession(session.scan, session.superpoints, parts=session.parts)
            fresh.set_levels(session.levels)
            entry["scratch"] = traced(fresh, gt_sem, gt_ins, edges)
        entry["clicks"] = sum(r.get("clicks", 0) for r in rows) + rows[-1]["junk"]
        results.append(entry)
        print(f"{meta['name']}: {entry['clicks']} clicks (captured {meta['clicks']}) for {len(rows) - 1} instances", flush=True)
    total = sum(e["clicks"] for e in results)
    print(f"TOTAL {total} clicks, {sum(len(e['rows']) - 1 for e in results)} instances  {' '.join(assignments)}")
    if scratch:
        print(by_start(results))
    if dump:
        dump.write_text(json.dumps(results))


def by_start(results: list[dict]) -> str:
    """Clicks per instance by the proposal's IoU at start, against the same instances from nothing."""
    lines = [f"{'start IoU':<12}{'inst':>6}{'clicks':>8}{'scratch':>9}{'per inst':>10}{'scratch':>9}"]
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        got = [(r, s) for e in results for r, s in zip(e["rows"][:-1], e["scratch"][:-1]) if lo <= r["start"] < hi]
        if not got:
            continue
        c, s = sum(r["clicks"] for r, _ in got), sum(s["clicks"] for _, s in got)
        lines.append(f"{f'[{lo}, {hi})':<12}{len(got):>6}{c:>8}{s:>9}{c / len(got):>10.2f}{s / len(got):>9.2f}")
    junk = sum(e["rows"][-1]["junk"] for e in results)
    lines.append(f"junk removals {junk}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if argv and argv[0] == "capture":
        p = argparse.ArgumentParser(prog="proposal_replay capture")
        p.add_argument("--out", required=True, type=Path)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        a = p.parse_args(argv[1:])
        rest = a.rest[1:] if a.rest[:1] == ["--"] else a.rest
        return capture(a.out, rest)
    p = argparse.ArgumentParser(prog="proposal_replay replay")
    p.add_argument("cmd")
    p.add_argument("folder", type=Path)
    p.add_argument("--min-stored", type=int, default=4)
    p.add_argument("--max-stored", type=int, default=10**6)
    p.add_argument("--scratch", action="store_true")
    p.add_argument("--dump", type=Path, default=None)
    p.add_argument("--only", default=None, help="only states whose name holds this")
    p.add_argument("set", nargs="*")
    a = p.parse_intermixed_args(argv)
    (replay_odds if a.cmd == "odds" else replay)(a.folder, a.min_stored, a.max_stored, a.scratch, a.set, a.dump, a.only)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
