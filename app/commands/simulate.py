"""A simulated annotator: clicks per shape as the store grows (`partslip simulate --data DIR --category C`).

For each labeled shape of the category, in order: propose with the newest prompt, then click like a
careful user, always fixing the superpoint with the most wrong points (and moving the granularity
slider finer when no superpoint is mostly wrong), until every ground-truth
part instance reaches IoU 0.9 (or 200 clicks), push to the store, run the tuning job to the end,
next shape. The clicks go through the app's editing model (app.editing), the same code the UI runs.
Each shape is also labeled from nothing (no proposal) on the same superpoints: shapes differ far
more than store sizes do, so what a proposal saved shows in clicks against that shape's own
from-nothing clicks.

Which shape comes when decides most of one run's curve (from-nothing clicks range 21-124 within
Bottle alone), so `--orders N` labels the category again in N-1 more seeded random orders, each
into an empty store, and prints the clicks averaged by store size: what a user can expect from
their k-th shape, whichever shapes they happen to label first. The JSON result and the printed
tables are built in app.commands.simulate_report.

An order's rows do not depend on what ran before it in the process (the shared `scenes` and
`scratch`, the detectors' caches): the file order and the first shuffle are orders 0 and 1 of
`--orders 2` and orders 1 and 2 of `--pick active --orders 3`, and gave the same rows, field for
field (lightgbm 4.7.0, numpy 2.4.6, scipy 1.17.1): Refrigerator (all 9 shapes) 167 and 141
clicks, Oven `--limit 5` 154 and 171, Table `--limit 5` 392 and 411; the same command run twice
wrote byte-identical JSON. Last session's 168 and 144 on Refrigerator came from another machine
and other package versions: compare totals only from one machine and one install.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from app.commands.simulate_report import print_tables, summary

TARGET_IOU = 0.9
MAX_CLICKS = 200
MIN_REG = 0.005  # finest granularity the annotator will ask for
MIN_FRAGMENT = 2  # superpoints of a proposed piece worth a merge (one is a plain click)
FRAGMENT_INSIDE = 0.8  # share of a piece's points inside one GT instance for the merge to be right


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="folder of labeled scans (e.g. ../shared/data/fused)")
    parser.add_argument("--category", required=True)
    parser.add_argument("--detector", default=None, help="detector spec (default: prototype)")
    parser.add_argument("--limit", type=int, default=None, help="label at most this many shapes")
    parser.add_argument("--skip", type=int, default=0, help="leave out the first N shapes (file order) before --limit: judge on shapes not tuned on")
    parser.add_argument("--project", default=None, help="project folder for the store (default: a temporary one)")
    parser.add_argument("--orders", type=int, default=1, help="label the shapes in this many orders (the file order, then seeded shuffles)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the shuffled orders")
    parser.add_argument("--pick", choices=("file", "random", "active"), default="file",
                        help="first order: the file order, a seeded shuffle, or pipeline.active's choice of what to label next"
                        " (then, with --orders N, the file order and N-2 shuffles)")
    parser.add_argument("--json", dest="json_path", default=None, help="write the per-shape table as JSON")
    parser.add_argument(
        "--annotator", choices=("region", "superpoint"), default="region",
        help="region: AGILE3D-style region clicks (app.annotator); superpoint: the plain one-superpoint click tool",
    )


def _bar_log(bar, prefix: str):
    """simulate()'s log printed above the tqdm bar; its one line per labeled shape moves the bar."""

    def log(line: str) -> None:
        bar.write(prefix + line, file=sys.stdout)
        if " from nothing (" in line:
            bar.update(1)

    return log


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.commands.simulate_region import simulate_regions
    from pipeline.atomic import atomic_write_bytes
    from pipeline.detectors import DEFAULT_SPEC
    from pipeline.errors import ScanError
    from pipeline.evaluate import load_labeled, scan_files

    spec = args.detector or DEFAULT_SPEC
    if args.orders < 1:
        raise ScanError(f"--orders {args.orders}: label the shapes in at least one order")
    files = [f for f in scan_files(Path(args.data)) if _category(f) == args.category]
    if not files:
        raise ScanError(f"{args.data}: holds no labeled scans of category {args.category!r}; check --category")
    files = files[args.skip :]
    files = files[: args.limit] if args.limit else files
    scans, ids = [load_labeled(f) for f in files], [f.stem for f in files]
    rng = np.random.default_rng(args.seed)
    first = rng.permutation(len(files)) if args.pick == "random" else np.arange(len(files))
    orders = [first] + [rng.permutation(len(files)) for _ in range(args.orders - 1)]
    if args.pick == "active" and args.orders > 1:  # compared in the same run: active, file order, shuffles
        orders = [first, np.arange(len(files))] + orders[1:-1]
    scenes: dict[str, object] = {}  # each shape's views and superpoints, shared by the orders
    scratch: dict[str, int] = {}  # each shape's from-nothing clicks, the same in every order
    rows = []
    bar = tqdm(total=len(files) * len(orders), desc="simulate", unit="shape", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.project) if args.project else Path(tmp)
        for k, order in enumerate(orders):
            folder = base / ("simulate" if args.orders == 1 else f"simulate-order{k}")
            log = _bar_log(bar, "" if args.orders == 1 else f"order {k}: ")
            picked = [int(i) for i in order]
            shapes = [scans[i] for i in picked]
            sim = simulate if args.annotator == "superpoint" else simulate_regions
            pick = _active if args.pick == "active" and k == 0 else None
            for row in sim(shapes, [ids[i] for i in picked], args.category, spec, folder, log, scenes, scratch, pick):
                rows.append({**row, "order": k})
    bar.close()
    result = summary(rows, args.category, spec, args.orders, args.pick, args.annotator)
    print_tables(result, rows)
    if args.json_path:
        atomic_write_bytes(args.json_path, (json.dumps(result, indent=1) + "\n").encode())
    return 0


def _active(scans, ids, store, category, spec, detector, scenes):
    """--pick active: pipeline.active chooses each next shape with the store as it is then."""
    from pipeline.active import active_sequence
    from pipeline.scene import prepare, propose

    return active_sequence(scans, ids, store, category, spec, detector, scenes, prepare, propose)


def open_labeling(folder: Path, spec: str, category: str, parts):
    """The simulated annotator's project at `folder`: detector and parts set, its store, the
    detector and a worker token (shared by both annotators)."""
    from pipeline.detectors import load_detector
    from pipeline.project import Project
    from pipeline.store import Store
    from pipeline.worker import worker_token

    project = Project.open(folder)
    project.set_detector(spec)
    project.set_parts(category, parts)
    return Store(project), load_detector(spec), worker_token()


def simulate(
    scans, ids, category: str, spec: str, folder: Path, log=print, scenes: dict | None = None, scratch: dict | None = None,
    pick=None,
) -> list[dict]:
    """Label `scans` one after another in a project at `folder`; one row per shape.

    `scenes` and `scratch` (by shape id) keep each shape's prepared scene and from-nothing clicks
    for another order of the same shapes: neither depends on the store."""
    from dataclasses import replace

    from app.editing import EditSession, global_instances
    from pipeline.confidence import presented
    from pipeline.errors import DetectorError
    from pipeline.scene import prepare
    from pipeline.worker import run_job

    parts = scans[0].parts
    store, detector, worker = open_labeling(folder, spec, category, parts)
    rows = []
    try:
        scenes = {} if scenes is None else scenes
        scratch = {} if scratch is None else scratch
        sequence = pick(scans, ids, store, category, spec, detector, scenes) if pick else range(len(scans))
        for stored, (scan, shape_id) in enumerate((scans[i], ids[i]) for i in sequence):
            gt_sem, gt_ins = global_instances(scan.sem, scan.ins)
            if shape_id not in scenes:
                scenes[shape_id] = prepare(scan)
            scene = scenes[shape_id]
            newest = store.newest_prompt(category, spec)
            session = EditSession(scan, scene.superpoints, parts=parts)
            try:
                _, seg, _ = presented(scene, parts, detector, newest[1] if newest else None)
                session.set_segmentation(seg)
            except DetectorError as exc:  # e.g. the prototype detector before the first push
                log(f"{shape_id}: no proposal ({exc}); labeling from scratch")
            start = part_miou(session.sem, gt_sem, len(parts))
            clicks = annotate(session, gt_sem, gt_ins)
            # the same shape labeled from nothing: what the proposal saved on this shape
            if shape_id not in scratch:
                scratch[shape_id] = annotate(EditSession(scan, scene.superpoints, parts=parts), gt_sem, gt_ins)
            store.push(replace(session.labeled_scan(), category=category), category, source=shape_id)
            job = store.claim_job(worker)
            if job is not None:
                run_job(store, job, worker, log=lambda line: None)
            rows.append(
                {
                    "id": shape_id,
                    "stored": stored,
                    "clicks": clicks,
                    "instances": int(gt_ins.max() + 1),
                    "start_miou": round(start, 4),
                    "scratch_clicks": scratch[shape_id],
                }
            )
            prompt = "v" + str(newest[0]) if newest else "none"
            log(f"{shape_id}: {clicks} clicks, {scratch[shape_id]} from nothing (start mIoU {start:.3f}, prompt {prompt})")
    finally:
        store.close()
    return rows


def annotate(session, gt_sem: np.ndarray, gt_ins: np.ndarray, target: float = TARGET_IOU, cap: int = MAX_CLICKS) -> int:
    """Click until every GT instance has IoU >= target; returns the clicks spent (at most `cap`).

    Like a sensible user it first looks at the proposal: one that would take more clicks to fix
    than labeling from nothing (more superpoints mostly wrong than superpoints mostly of a part)
    is undone (one click). A proposed instance that covers two GT
    instances is split once (undone, at the cost of both clicks, when that did not help); a
    proposed piece of several superpoints that lies inside another instance's GT instance is
    merged into it (one click), not reassigned superpoint by superpoint.
    """
    clicks = 0
    if session.can_undo and _cost(session, _wrong(session, gt_sem, gt_ins)) > _cost(session, gt_sem >= 0):
        session.undo()
        clicks += 1
    stuck: set[int] = set()  # superpoints whose fix changes nothing (their wrong points are a minority)
    tried_split: set[int] = set()
    while clicks < cap:
        match, ious = match_instances(gt_ins, session.ins, session.sem, gt_sem)
        if not len(ious) or ious.min() >= target:
            break
        merged = _merged_instance(session, gt_sem, gt_ins, match, ious, target, tried_split)
        if merged is not None and clicks + 2 <= cap:
            tried_split.add(merged)
            session.split(merged)
            clicks += 1
            if match_instances(gt_ins, session.ins, session.sem, gt_sem)[1].sum() <= ious.sum():
                session.undo()
                clicks += 1
            continue
        piece = _fragment(session, gt_sem, gt_ins, match, ious, target)
        if piece is not None:
            session.merge(*piece)
            clicks += 1
            continue
        sp = session.superpoints.labels
        wrong = _wrong(session, gt_sem, gt_ins, match)
        counts = np.bincount(sp[wrong], minlength=session.superpoints.count)
        counts[list(stuck)] = 0
        if counts.max() == 0:
            # Every wrong point sits in a superpoint that is mostly right: cut finer (one slider move).
            if session.reg / 2 < MIN_REG:
                break
            session.set_granularity(session.reg / 2)
            stuck.clear()
            clicks += 1
            continue
        s = int(counts.argmax())
        members = session.points_of([s])
        g = np.bincount(gt_ins[members] + 1).argmax() - 1  # majority GT instance (-1 = unlabeled)
        version = session.version
        if g < 0:
            session.erase([s])
        else:
            part = int(gt_sem[members][gt_ins[members] == g][0])
            instance = int(match[g]) if match[g] >= 0 else None
            session.assign([s], part, instance)
        if session.version == version:
            stuck.add(s)
            continue
        clicks += 1
    return clicks


def _cost(session, todo: np.ndarray) -> int:
    """Clicks a (N,) bool of points to fix would take: the superpoints mostly made of them."""
    sp = session.superpoints
    return int((np.bincount(sp.labels[todo], minlength=sp.count) * 2 > np.bincount(sp.labels, minlength=sp.count)).sum())


def _wrong(session, gt_sem: np.ndarray, gt_ins: np.ndarray, match: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: points with the wrong part, or not in the instance matched to their GT instance."""
    if match is None:
        match = match_instances(gt_ins, session.ins, session.sem, gt_sem)[0]
    wanted = np.where(gt_ins >= 0, match[np.maximum(gt_ins, 0)], -1) if len(match) else np.full(len(gt_ins), -1)
    return (session.sem != gt_sem) | ((gt_ins >= 0) & (session.ins != wanted)) | ((gt_ins < 0) & (session.ins >= 0))


def _fragment(session, gt_sem, gt_ins, match, ious, target: float) -> tuple[int, int] | None:
    """(keep, piece): an unmatched predicted instance of at least MIN_FRAGMENT superpoints, of the
    right part, with FRAGMENT_INSIDE of its points in an unfinished GT instance matched to `keep`;
    what a user merges rather than clicks superpoint by superpoint. None if there is none."""
    labeled = session.ins >= 0
    if not labeled.any():
        return None
    matched = set(match[match >= 0].tolist())
    for p in np.unique(session.ins[labeled]):
        if p in matched:
            continue
        at = session.ins == p
        g = int(np.bincount(gt_ins[at] + 1).argmax()) - 1
        if g < 0 or ious[g] >= target or match[g] < 0 or (gt_ins[at] == g).mean() < FRAGMENT_INSIDE:
            continue
        if session.sem[at][0] != gt_sem[gt_ins == g][0] or len(np.unique(session.superpoints.labels[at])) < MIN_FRAGMENT:
            continue
        return int(match[g]), int(p)
    return None


def _merged_instance(session, gt_sem, gt_ins, match, ious, target: float, tried: set[int]) -> int | None:
    """A predicted instance matched to one GT instance while most of another unfinished GT
    instance (of its part) also lies in it: what the user would split. None if there is none."""
    for g in np.flatnonzero(ious < target):
        at = gt_ins == g
        members = session.ins[at & (session.sem == gt_sem[at][0])]  # its part's instances there
        if not len(members):
            continue
        p = int(np.bincount(members).argmax())
        share = (members == p).sum() / at.sum()
        if p != match[g] and p in match and share > 0.5 and p not in tried:
            return p
    return None


def match_instances(gt_ins, pred_ins, pred_sem, gt_sem) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one greedy matching of GT to predicted instances of the same part, by overlap.

    Returns (match: (G,) predicted id or -1, iou: (G,) IoU of each GT instance with its match)."""
    count = int(gt_ins.max()) + 1 if gt_ins.size else 0
    match, ious = np.full(count, -1, np.int64), np.zeros(count)
    both = (gt_ins >= 0) & (pred_ins >= 0) & (gt_sem == pred_sem)
    if count == 0:
        return match, ious
    pairs, overlap = np.unique(np.stack([gt_ins[both], pred_ins[both]], 1), axis=0, return_counts=True)
    gt_size = np.bincount(gt_ins[gt_ins >= 0], minlength=count)
    pred_size = np.bincount(pred_ins[pred_ins >= 0]) if (pred_ins >= 0).any() else np.zeros(0, np.int64)
    used: set[int] = set()
    for k in np.argsort(-overlap, kind="stable"):
        g, p = int(pairs[k, 0]), int(pairs[k, 1])
        if match[g] >= 0 or p in used:
            continue
        match[g] = p
        used.add(p)
        ious[g] = overlap[k] / (gt_size[g] + pred_size[p] - overlap[k])
    return match, ious


def part_miou(pred_sem: np.ndarray, gt_sem: np.ndarray, n_parts: int) -> float:
    """Mean over the parts present in GT or prediction of the per-part point IoU."""
    values = []
    for j in range(n_parts):
        union = int(((pred_sem == j) | (gt_sem == j)).sum())
        if union:
            values.append(((pred_sem == j) & (gt_sem == j)).sum() / union)
    return float(np.mean(values)) if values else 1.0


def _category(path: Path) -> str | None:
    sidecar = path.with_suffix(".json")
    if sidecar.exists():
        try:
            return json.loads(sidecar.read_text()).get("category")
        except (OSError, json.JSONDecodeError):
            return None
    from pipeline.evaluate import load_labeled

    return load_labeled(path).category
