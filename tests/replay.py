"""Capture and replay of the region annotator's labelings with a store (issue 12), a dev tool.

    OPENBLAS_NUM_THREADS=1 python -m tests.replay capture --data ../shared/data/fused --category Oven --orders 2 --out DIR
    OPENBLAS_NUM_THREADS=1 python -m tests.replay replay DIR [--category Oven] [--min-stored 4] [NAME=VALUE ...] [--refit] [--json F]

`capture` runs the loop of `partslip simulate --data D --category C --orders N` (the same shapes,
the same orders, `app.commands.simulate_region.simulate_regions` into an empty store per order)
and, by wrapping `app.annotator.annotate_regions` and `pipeline.borders.prompt_meta` (no product
code changes), writes every store session's start state under DIR/C: the proposal (sem, ins), the
detector's probabilities, the border model text, the store's instance sizes (region.SIZE_TOL),
the superpoint levels of each shape, the clicks the session took, and each border model's fit
inputs (the stored shapes as the tune saw them, so a model can be fitted again with other
`borders.*` constants). npz and json only. From-nothing labelings (`scratch_clicks`) are skipped
unless `--scratch`: they do not depend on the store.

`replay` rebuilds each session (the scan from the data file, its kNN edges recomputed; levels,
proposal, probabilities and model from the capture), runs `annotate_regions` again and prints
total clicks and instances per category and by store size. NAME=VALUE (or MODULE.NAME=VALUE)
sets a module constant first (pipeline.region, region_graph, click_rules, borders, app.editing,
app.annotator; VALUE a Python literal); a constant bound as a default argument at import does
not change that way. `--refit` fits every session's border model again from its captured store
shapes (after the overrides): without overrides it gives the captured text byte for byte.
A replay without overrides gives the captured clicks exactly (`mismatches` counts the sessions
that do not).
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.formats import read_arrays

MODULES = ("pipeline.region", "pipeline.region_graph", "pipeline.click_rules", "pipeline.borders", "pipeline.confidence", "app.editing", "app.annotator")
VARIANT_KEYS = ("border_context", "border_spacing", "border_v", "border_per_u")


def _digest(*arrays) -> str:
    h = hashlib.sha1()
    for a in arrays:
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _text_digest(text: str | None) -> str | None:
    return hashlib.sha1(text.encode()).hexdigest()[:16] if text else None


def _write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=1) + "\n")


# ----- capture -----
def capture(args: argparse.Namespace) -> int:
    import app.annotator as annotator
    import pipeline.borders as borders
    from app.commands.simulate import _category
    from app.commands.simulate_region import simulate_regions
    from pipeline.detectors import DEFAULT_SPEC
    from pipeline.evaluate import load_labeled, scan_files

    spec = args.detector or DEFAULT_SPEC
    files = [f for f in scan_files(Path(args.data)) if _category(f) == args.category]
    files = files[args.skip :]
    files = files[: args.limit] if args.limit else files
    scans, ids = [load_labeled(f) for f in files], [f.stem for f in files]
    path_of = {f.stem: str(f.resolve()) for f in files}
    rng = np.random.default_rng(args.seed)
    orders = [np.arange(len(files))] + [rng.permutation(len(files)) for _ in range(args.orders - 1)]
    out = Path(args.out) / args.category
    for sub in ("sessions", "shapes", "models", "fits", "fitshapes"):
        (out / sub).mkdir(parents=True, exist_ok=True)

    fits: dict[str, dict] = {}  # model digest -> its fit's inputs
    original_meta, original_annotate = borders.prompt_meta, annotator.annotate_regions

    def prompt_meta(shapes, seed: int = 0) -> dict:
        meta = original_meta(shapes, seed)
        text = meta.get(borders.META_KEY)
        if text:
            keys = []
            for s in (s for s in shapes if s.sem is not None):
                conf = getattr(s, "confirmed", None)
                key = _digest(s.xyz, s.normal, s.rgb, s.sem, s.ins, conf)
                keys.append(key)
                target = out / "fitshapes" / f"{key}.npz"
                if not target.exists():
                    arrays = {"xyz": s.xyz, "normal": s.normal, "rgb": s.rgb, "sem": s.sem, "ins": s.ins}
                    if conf is not None:
                        arrays["confirmed"] = conf
                    kept = getattr(s, "variants", None) or {}
                    arrays.update({k: kept[k] for k in VARIANT_KEYS if k in kept})
                    np.savez_compressed(target, **arrays)
            digest = _text_digest(text)
            (out / "models" / f"{digest}.txt").write_text(text)
            fits[digest] = {"shapes": keys, "seed": int(seed)}
            _write_json(out / "fits" / f"{digest}.json", fits[digest])
        return meta

    state = {"order": 0, "stored": 0, "first": True}
    scan_ids = {id(s): i for s, i in zip(scans, ids)}
    sessions = []

    def annotate(session, gt_sem, gt_ins, edges, *rest, **kw):
        store_session = state["first"]
        state["first"] = False
        if not store_session:
            return original_annotate(session, gt_sem, gt_ins, edges, *rest, **kw)
        shape_id = scan_ids[id(session.scan)]
        shape_file = out / "shapes" / f"{shape_id}.npz"
        if not shape_file.exists():
            arrays = {"xyz_digest": np.frombuffer(_digest(session.scan.xyz).encode(), np.uint8)}
            for k, lv in enumerate(session.levels):
                arrays[f"labels{k}"], arrays[f"edges{k}"] = lv.labels, lv.edges
            arrays["main"] = np.array([next((k for k, lv in enumerate(session.levels) if lv is session.superpoints), -1)])
            if arrays["main"][0] < 0:
                arrays["sp_labels"], arrays["sp_edges"] = session.superpoints.labels, session.superpoints.edges
            np.savez_compressed(shape_file, **arrays)
        text = session._regions._borders
        digest = _text_digest(text)
        name = f"o{state['order']}_s{state['stored']:02d}_{shape_id}"
        arrays = {"sem": session.sem, "ins": session.ins, "confirmed": session.confirmed}
        if session.probabilities is not None:
            arrays["probabilities"] = session.probabilities
        np.savez_compressed(out / "sessions" / f"{name}.npz", **arrays)
        sizes = dict(session.sizes)  # the store's instance shares Propose handed over (region.SIZE_TOL)
        t0 = time.process_time()
        result = original_annotate(session, gt_sem, gt_ins, edges, *rest, **kw)
        meta = {
            "name": name, "id": shape_id, "file": path_of[shape_id], "order": state["order"], "stored": state["stored"],
            "parts": list(session.parts), "model": digest,
            "proposed": bool(session._undo) or session.probabilities is not None or text is not None,
            "model_shapes": len(fits[digest]["shapes"]) if digest in fits else 0,
            "clicks": int(result.clicks), "instance_clicks": [int(c) for c in result.instance_clicks],
            "instances": int(gt_ins.max() + 1), "cpu_s": round(time.process_time() - t0, 2),
            "sizes": {str(k): [float(f) for f in v] for k, v in sizes.items()},
        }
        _write_json(out / "sessions" / f"{name}.json", meta)
        sessions.append(meta)
        return result

    def log(line: str) -> None:
        print(f"order {state['order']}: {line}", flush=True)
        if " from nothing (" in line:
            state["stored"] += 1
            state["first"] = True

    borders.prompt_meta, annotator.annotate_regions = prompt_meta, annotate
    scenes: dict = {}
    scratch: dict = {}
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for k, order in enumerate(orders):
                if k < args.first_order:
                    continue
                state.update(order=k, stored=0, first=True)
                if not args.scratch:  # from nothing does not depend on the store: skipped (an empty outcome)
                    scratch.update({i: annotator.Outcome() for i in ids})
                picked = [int(i) for i in order]
                got = simulate_regions([scans[i] for i in picked], [ids[i] for i in picked], args.category, spec, Path(tmp) / f"o{k}", log, scenes, scratch)
                rows += [{**r, "order": k} for r in got]
    finally:
        borders.prompt_meta, annotator.annotate_regions = original_meta, original_annotate
    _write_json(out / "rows.json", {"category": args.category, "orders": args.orders, "seed": args.seed, "skip": args.skip,
                                    "limit": args.limit, "rows": rows})
    print(f"{args.category}: captured {len(sessions)} sessions, {sum(s['clicks'] for s in sessions)} clicks, into {out}")
    return 0


# ----- replay -----
def apply_overrides(pairs: list[str]) -> dict[str, object]:
    """Set module constants from NAME=VALUE (or MODULE.NAME=VALUE); returns what was set."""
    mods = {m: importlib.import_module(m) for m in MODULES}
    done = {}
    for pair in pairs:
        name, _, raw = pair.partition("=")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        if "." in name:
            where, name = name.rsplit(".", 1)
            hits = [m for m in mods if m == where or m.endswith("." + where)]
        else:
            hits = [m for m, mod in mods.items() if hasattr(mod, name) and name.isupper()]
        if len(hits) != 1 or not hasattr(mods[hits[0]], name):
            raise SystemExit(f"{pair}: {'no' if not hits else 'ambiguous'} constant of that name in {hits or MODULES}")
        old = getattr(mods[hits[0]], name)
        if isinstance(old, np.ndarray):
            value = np.asarray(value, dtype=old.dtype)
        setattr(mods[hits[0]], name, value)
        done[f"{hits[0]}.{name}"] = value if not isinstance(value, np.ndarray) else value.tolist()
    return done


def load_fit_shapes(folder: Path, keys: list[str]) -> list:
    from pipeline.scan import Scan
    from pipeline.store import StoredScan

    shapes = []
    for key in keys:
        a = read_arrays(folder / "fitshapes" / f"{key}.npz")
        variants = {k: a[k] for k in VARIANT_KEYS if k in a} or None
        base = Scan(xyz=a["xyz"], rgb=a["rgb"], normal=a["normal"], sem=a["sem"], ins=a["ins"])
        shapes.append(StoredScan(**{f: getattr(base, f) for f in ("xyz", "rgb", "normal", "sem", "ins")},
                                 confirmed=a.get("confirmed"), variants=variants))
    return shapes


class Replayer:
    """Rebuilds captured sessions; keeps the current shape's scan and levels."""

    def __init__(self, folder: Path, refit=None) -> None:
        self.folder = folder
        self.refit = refit  # None, or fit(shapes, seed) -> model text
        self._shape = None
        self._models: dict[str, str | None] = {}

    def shape(self, meta: dict):
        from pipeline.evaluate import load_labeled
        from pipeline.labels import global_instances
        from pipeline.superpoints import Superpoints, knn_edges

        if self._shape is None or self._shape[0] != meta["id"]:
            scan = load_labeled(Path(meta["file"]))
            a = read_arrays(self.folder / "shapes" / f"{meta['id']}.npz")
            if bytes(a["xyz_digest"]).decode() != _digest(scan.xyz):
                raise SystemExit(f"{meta['file']}: not the scan that was captured")
            count = sum(1 for k in a if k.startswith("labels"))
            levels = [Superpoints(a[f"labels{k}"], a[f"edges{k}"]) for k in range(count)]
            main = int(a["main"][0])
            sp = levels[main] if main >= 0 else Superpoints(a["sp_labels"], a["sp_edges"])
            gt = global_instances(scan.sem, scan.ins)
            self._shape = (meta["id"], scan, levels, sp, gt, knn_edges(scan.xyz, 10))
        return self._shape[1:]

    def model(self, digest: str | None) -> str | None:
        if digest is None:
            return None
        if digest not in self._models:
            if self.refit is None:
                self._models[digest] = (self.folder / "models" / f"{digest}.txt").read_text()
            else:
                fit = json.loads((self.folder / "fits" / f"{digest}.json").read_text())
                self._models[digest] = self.refit(load_fit_shapes(self.folder, fit["shapes"]), fit["seed"], digest)
        return self._models[digest]

    def session(self, meta: dict):
        from app.editing import EditSession
        from pipeline.segmentation import Segmentation

        scan, levels, sp, gt, edges = self.shape(meta)
        a = read_arrays(self.folder / "sessions" / f"{meta['name']}.npz")
        session = EditSession(scan, sp, parts=tuple(meta["parts"]))
        session.set_levels(levels)
        if meta["proposed"]:
            ins = a["ins"]
            count = int(ins.max()) + 1 if (ins >= 0).any() else 0
            part = np.full(count, -1, np.int32)
            part[ins[ins >= 0]] = a["sem"][ins >= 0]
            session.set_segmentation(Segmentation(a["sem"], ins, part, np.ones(count, np.float32), tuple(meta["parts"])))
            session.set_probabilities(a.get("probabilities"))
            session.set_borders(self.model(meta["model"]))
            session.set_sizes({int(k): np.asarray(v, np.float64) for k, v in meta.get("sizes", {}).items()})
        if not (np.array_equal(session.sem, a["sem"]) and np.array_equal(session.ins, a["ins"]) and np.array_equal(session.confirmed, a["confirmed"])):
            raise SystemExit(f"{meta['name']}: the rebuilt session's labels differ from the capture")
        return session, gt, edges


def bucket_of(stored: int) -> str:
    """The name of `stored`'s by_store_size bucket (0, 1, 2-3, 4-7, ...; 16 or more: "16+")."""
    from app.commands.simulate_report import bucket_start

    lo = min(bucket_start(stored), 16)
    return str(lo) if lo < 2 else (f"{lo}+" if lo == 16 else f"{lo}-{2 * lo - 1}")


def replay(args: argparse.Namespace) -> int:
    from app.annotator import annotate_regions

    overrides = apply_overrides(args.overrides)
    print(f"overrides: {overrides or 'none'}", flush=True)
    import pipeline.borders as borders

    refit = None
    refits = {"same": 0, "differ": 0}
    if args.refit:
        fit = borders.fit

        def refit(shapes, seed, digest):
            borders._CACHE.clear()  # its key does not hold every constant the rows depend on
            borders.fit = lambda labeled, seed=0: fit(labeled, rows=borders.EDGE_ROWS, seed=seed, rounds=borders.ROUNDS)  # defaults bound at import
            try:
                text = (borders.prompt_meta(shapes, seed) or {}).get(borders.META_KEY)
            finally:
                borders.fit = fit
            refits["same" if _text_digest(text) == digest else "differ"] += 1
            return text

    folders = sorted(p.parent for p in Path(args.folder).glob("*/rows.json")) or [Path(args.folder)]
    if args.category:
        folders = [f for f in folders if f.name in args.category]
    result = {"overrides": overrides, "refit": bool(args.refit), "min_stored": args.min_stored, "categories": {}}
    total = {"clicks": 0, "captured": 0, "instances": 0}
    for folder in folders:
        metas = sorted((json.loads(p.read_text()) for p in (folder / "sessions").glob("*.json")), key=lambda m: (m["id"], m["order"]))
        metas = [m for m in metas if m["stored"] >= args.min_stored and (args.max_stored is None or m["stored"] <= args.max_stored)]
        if args.orders is not None:
            metas = [m for m in metas if m["order"] in args.orders]
        rep = Replayer(folder, refit)
        rows = []
        for meta in metas:
            session, (gt_sem, gt_ins), edges = rep.session(meta)
            out = annotate_regions(session, gt_sem, gt_ins, edges)
            rows.append({"name": meta["name"], "stored": meta["stored"], "model_shapes": meta.get("model_shapes", 0),
                         "instances": meta["instances"], "clicks": int(out.clicks), "captured": meta["clicks"]})
            if args.verbose:
                print(f"  {meta['name']}: {out.clicks} clicks (captured {meta['clicks']})", flush=True)
        by = {}
        for r in rows:
            b = by.setdefault(bucket_of(r["stored"]), {"sessions": 0, "instances": 0, "clicks": 0, "captured": 0})
            for k in ("instances", "clicks", "captured"):
                b[k] += r[k]
            b["sessions"] += 1
        cat = {"clicks": sum(r["clicks"] for r in rows), "captured": sum(r["captured"] for r in rows),
               "instances": sum(r["instances"] for r in rows), "sessions": len(rows),
               "mismatches": sum(r["clicks"] != r["captured"] for r in rows),
               "by_store_size": {k: by[k] for k in sorted(by, key=lambda s: int(s.rstrip("+").split("-")[0]))}, "rows": rows}
        result["categories"][folder.name] = cat
        for k in total:
            total[k] += cat[k]
        sizes = "  ".join(f"{k}: {v['clicks']}/{v['instances']}" for k, v in cat["by_store_size"].items())
        print(f"{folder.name:<18} clicks {cat['clicks']:>5} (captured {cat['captured']}, {cat['mismatches']} sessions differ)"
              f"  instances {cat['instances']:>4}  per instance {cat['clicks'] / max(cat['instances'], 1):.3f}   by stored {sizes}", flush=True)
    result["total"] = total
    if args.refit:
        result["refits"] = refits
        print(f"refit models: {refits['same']} identical to the captured text, {refits['differ']} differ")
    print(f"all: clicks {total['clicks']} (captured {total['captured']}), instances {total['instances']}")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.replay", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("capture", help="run simulate's loop and keep every store session's start state")
    c.add_argument("--data", required=True)
    c.add_argument("--category", required=True)
    c.add_argument("--detector", default=None)
    c.add_argument("--orders", type=int, default=1)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--skip", type=int, default=0)
    c.add_argument("--limit", type=int, default=None)
    c.add_argument("--first-order", type=int, default=0, help="capture only orders from this one on (the same shuffles as --orders N)")
    c.add_argument("--scratch", action="store_true", help="also label each shape from nothing (as simulate does)")
    c.add_argument("--out", required=True)
    r = sub.add_parser("replay", help="run annotate_regions again on captured sessions")
    r.add_argument("folder", help="a capture folder (its category folders) or one category's folder")
    r.add_argument("overrides", nargs="*", metavar="NAME=VALUE")
    r.add_argument("--category", nargs="*", default=None, help="(after the NAME=VALUE overrides)")
    r.add_argument("--orders", type=int, nargs="*", default=None)
    r.add_argument("--min-stored", type=int, default=1)
    r.add_argument("--max-stored", type=int, default=None)
    r.add_argument("--refit", action="store_true", help="fit each border model again from its captured store shapes")
    r.add_argument("--json", dest="json_path", default=None)
    r.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    return capture(args) if args.command == "capture" else replay(args)


if __name__ == "__main__":
    sys.exit(main())
