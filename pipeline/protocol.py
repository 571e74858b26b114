"""The paper's few-shot protocol (what `partslip eval --shots K K ... --seeds S S ...` prints).

Tune on K shapes of a category drawn (seeded) from one set of shapes, test on every shape of that
category in another, unseen set; one row per K, averaged over seeds, plus the like-for-like row
over the categories present at every K (the plain rows mix categories: a K only has the
categories with at least K training shapes). Each test shape is prepared once (superpoints, and
views only for detectors that label in 2D) and reused by every K and seed, so the whole grid
costs about one preparation per shape plus the tunings.

The dev split (pipeline/data/dev_split.json, ids only) fixes the training pool and the test shapes
of each category of ../shared/data/fused once, so every change is judged on the same unseen shapes.
"""

from __future__ import annotations

import json
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pipeline.errors import ScanError
from pipeline.evaluate import Report, _category_of, _same_parts, load_labeled, scan_files
from pipeline.lifting import LiftOptions
from pipeline.metrics import CategoryMetrics, evaluate_shape, overall
from pipeline.scene import Scene, segmentation
from pipeline.views import OFFICIAL_VIEWS

DEV_SPLIT = Path(__file__).resolve().parent / "data" / "dev_split.json"
MAX_TRAIN = 8  # the largest K of the protocol; a category's training pool holds at most this many


def by_category(files: Sequence[Path]) -> dict[str, list[Path]]:
    out: dict[str, list[Path]] = {}
    for path in files:
        out.setdefault(_category_of(path), []).append(path)
    return {c: sorted(p) for c, p in sorted(out.items())}


def make_dev_split(files: Sequence[Path], seed: int = 0) -> dict[str, dict[str, list[str]]]:
    """Per category (2+ shapes): a third of the shapes (at least 2, or 1 of 2) for testing, the
    rest (at most MAX_TRAIN) as the training pool, by a seeded shuffle; ids are file stems."""
    split = {}
    for cat, paths in by_category(files).items():
        n = len(paths)
        if n < 2:
            continue
        order = np.random.default_rng([seed, zlib.crc32(cat.encode())]).permutation(n)
        stems = [paths[i].stem for i in order]
        test = max(1 if n == 2 else 2, -(-n // 3))
        train = min(MAX_TRAIN, n - test)
        split[cat] = {"train": sorted(stems[:train]), "test": sorted(stems[train:])}
    return split


def load_dev_split(path: Path = DEV_SPLIT) -> dict[str, dict[str, list[str]]]:
    try:
        return json.loads(path.read_text())["categories"]
    except (OSError, json.JSONDecodeError, KeyError) as exc:
        raise ScanError(f"{path}: unreadable dev split ({exc}); restore it from git") from None


def val_split(dev: dict[str, dict[str, list[str]]]) -> dict[str, dict[str, list[str]]]:
    """A validation split made of the dev split's training pools only, for choosing settings
    without touching the dev test ids: per category with 3+ pool shapes, the last third of the
    pool (at least 1) is tested on and the rest is the few-shot pool."""
    out = {}
    for cat, ids in sorted(dev.items()):
        pool = list(ids["train"])
        if len(pool) < 3:
            continue
        n = max(1, len(pool) // 3)
        out[cat] = {"train": pool[:-n], "test": pool[-n:]}
    return out


def pools(train_dir: Path, test_dir: Path, split: dict | None = None) -> tuple[dict[str, list[Path]], dict[str, list[Path]]]:
    """(training pool, test shapes) per category: a split's ids, else every shape of each folder."""
    train_files, test_files = scan_files(train_dir), scan_files(test_dir)
    if split is None:
        train, test = by_category(train_files), by_category(test_files)
        return train, {c: p for c, p in test.items() if c in train}
    named_train = {p.stem: p for p in train_files}
    named_test = {p.stem: p for p in test_files}
    train, test = {}, {}
    for cat, ids in sorted(split.items()):
        a = [named_train[i] for i in ids["train"] if i in named_train]
        b = [named_test[i] for i in ids["test"] if i in named_test]
        if a and b:
            train[cat], test[cat] = a, b
    if not test:
        raise ScanError(f"{test_dir}: holds none of the split's test shapes; point --data at the folder the split names (../shared/data/fused)")
    return train, test


def draw(paths: Sequence[Path], shots: int, seed: int, category: str) -> list[Path]:
    """K training shapes of a category, seeded by (seed, crc32(category))."""
    order = np.random.default_rng([seed, zlib.crc32(category.encode())]).permutation(len(paths))
    return [sorted(paths)[i] for i in order[:shots]]


@dataclass
class Grid:
    """Reports per (K, seed), and what was skipped per K."""

    reports: dict[tuple[int, int], Report] = field(default_factory=dict)
    skipped: dict[int, dict[str, str]] = field(default_factory=dict)

    def shots(self) -> list[int]:
        return sorted({k for k, _ in self.reports})

    def seeds(self) -> list[int]:
        return sorted({s for _, s in self.reports})

    def row(self, shots: int, categories: Sequence[str] | None = None) -> dict:
        """Today's `--json` schema for one K, every number the mean over seeds."""
        reps = [self.reports[(shots, s)] for s in self.seeds() if (shots, s) in self.reports]
        per = [r.summaries() for r in reps]
        cats = sorted(set.intersection(*(set(p) for p in per))) if per else []
        if categories is not None:
            cats = [c for c in cats if c in categories]
        summaries = {}
        for c in cats:
            parts = sorted(set.union(*(set(p[c]["parts"]) for p in per)))
            summaries[c] = {
                "miou": float(np.mean([p[c]["miou"] for p in per])),
                "map50": float(np.mean([p[c]["map50"] for p in per])),
                **{k: float(np.mean([p[c][k] for p in per])) for k in ("miou_pooled", "map50_pooled") if k in per[0][c]},
                "shapes": per[0][c]["shapes"],
                "parts": {
                    name: {
                        key: float(np.mean([p[c]["parts"].get(name, {key: 0.0})[key] for p in per])) for key in ("iou", "ap50")
                    }
                    for name in parts
                },
            }
        seconds = {s: float(np.mean([r.seconds_per_shape()[s] for r in reps])) for s in reps[0].seconds_per_shape()} if reps else {}
        tune = {c: float(np.mean([r.tune_seconds.get(c, 0.0) for r in reps])) for c in cats}
        spread = {c: float(np.std([p[c]["miou"] for p in per])) for c in cats}
        pooled = overall({c: {**v, "miou": v.get("miou_pooled", 0.0), "map50": v.get("map50_pooled", 0.0)} for c, v in summaries.items()})
        return {"overall": overall(summaries), "overall_pooled": pooled, "categories": summaries, "seconds_per_shape": seconds, "tune_seconds": tune, "miou_std_over_seeds": spread}

    def common(self) -> list[str]:
        sets = [set(self.row(k)["categories"]) for k in self.shots()]
        return sorted(set.intersection(*sets)) if sets else []

    def to_json(self) -> dict:
        common = self.common()
        return {
            "seeds": self.seeds(),
            "shots": {str(k): self.row(k) for k in self.shots()},
            "like_for_like": {"categories": common, "shots": {str(k): overall(self.row(k, common)["categories"]) for k in self.shots()}},
            "skipped": {str(k): v for k, v in self.skipped.items()},
        }


def run_protocol(
    train: dict[str, list[Path]],
    test: dict[str, list[Path]],
    detector,
    shots: Sequence[int],
    seeds: Sequence[int],
    options: LiftOptions = LiftOptions(),
    angles: Sequence[tuple[float, float]] = OFFICIAL_VIEWS,
    size: int = 800,
    limit: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> Grid:
    """Every (K, seed): tune on K drawn shapes per category, score every test shape of it."""
    from pipeline.superpoints import compute_superpoints
    from pipeline.views import render_views

    say = progress or (lambda line: print(line, file=sys.stderr, flush=True))
    three_d = getattr(detector, "segment", None) is not None  # labels in 3D: no views needed
    scenes: dict[Path, tuple[Scene, dict[str, float]]] = {}
    loaded: dict[Path, object] = {}

    def scene_of(path: Path) -> tuple[Scene, dict[str, float]]:
        if path not in scenes:
            clock, start = {}, time.perf_counter()
            scan = load_labeled(path)
            clock["load"] = time.perf_counter() - start
            start = time.perf_counter()
            views = None if three_d else render_views(scan, angles=tuple(angles), size=size)
            clock["views"] = time.perf_counter() - start
            start = time.perf_counter()
            scenes[path] = (Scene(scan=scan, views=views, superpoints=compute_superpoints(scan)), clock)
            clock["superpoints"] = time.perf_counter() - start
        return scenes[path]

    def shape_of(path: Path):
        if path not in loaded:
            loaded[path] = load_labeled(path)
        return loaded[path]

    grid = Grid()
    for k in shots:
        grid.skipped[k] = {c: f"{len(p)} training shape(s), fewer than {k}" for c, p in train.items() if len(p) < k}
        for seed in seeds:
            report = Report(options=options, detector=getattr(detector, "spec", ""), skipped=dict(grid.skipped[k]))
            for cat, paths in test.items():
                if cat in grid.skipped[k] or cat not in train:
                    continue
                shapes = [shape_of(p) for p in draw(train[cat], k, seed, cat)]
                parts = _same_parts(shapes, None)
                start = time.perf_counter()
                prompt = detector.tune(shapes, list(parts))
                report.tune_seconds[cat] = time.perf_counter() - start
                report.seconds[cat] = {}
                for path in paths[:limit]:
                    scene, clock = scene_of(path)
                    parts = _same_parts([scene.scan], parts)
                    start = time.perf_counter()
                    detections = None if three_d else detector.detect(scene, list(parts), prompt)
                    clock = {**clock, "detect": time.perf_counter() - start}
                    start = time.perf_counter()
                    seg = segmentation(scene, parts, detector, detections, prompt, options)
                    clock["lifting"] = time.perf_counter() - start
                    report.categories.setdefault(cat, CategoryMetrics(parts=parts)).add(evaluate_shape(scene.scan.sem, scene.scan.ins, seg, len(parts)))
                    for stage, seconds in clock.items():
                        report.seconds[cat][stage] = report.seconds[cat].get(stage, 0.0) + seconds
                    clock_first = dict.fromkeys(("load", "views", "superpoints"), 0.0)
                    scenes[path] = (scene, clock_first)  # preparation counted once, at its first use
            grid.reports[(k, seed)] = report
            o = overall(report.summaries())
            say(f"shots {k} seed {seed}: mIoU {o['miou']:.1f} mAP50 {o['map50']:.1f} over {len(report.categories)} categories")
    return grid


def format_grid(grid: Grid) -> str:
    """Per K: categories (mean over seeds); then the K table and the like-for-like row."""
    lines = []
    for k in grid.shots():
        row = grid.row(k)
        lines.append(f"shots {k} (mean over seeds {' '.join(map(str, grid.seeds()))})")
        lines.append(f"{'category':<18} {'shapes':>6} {'mIoU':>6} {'±seed':>6} {'mAP50':>6} {'tune s':>7}")
        for c, s in row["categories"].items():
            lines.append(f"{c:<18} {s['shapes']:>6} {s['miou']:>6.1f} {row['miou_std_over_seeds'][c]:>6.1f} {s['map50']:>6.1f} {row['tune_seconds'][c]:>7.2f}")
        lines.append(f"{'overall':<18} {sum(s['shapes'] for s in row['categories'].values()):>6} {row['overall']['miou']:>6.1f} {'':>6} {row['overall']['map50']:>6.1f}")
        for c, why in grid.skipped.get(k, {}).items():
            lines.append(f"skipped {c}: {why}")
        lines.append("")
    common = grid.common()
    lines.append(f"{'K':>3} {'mIoU':>6} {'mAP50':>6} {'cats':>5}   like-for-like over {len(common)} categories: {', '.join(common)}")
    for k in grid.shots():
        row, same = grid.row(k), overall(grid.row(k, common)["categories"])
        lines.append(f"{k:>3} {row['overall']['miou']:>6.1f} {row['overall']['map50']:>6.1f} {len(row['categories']):>5}   {same['miou']:>6.1f} {same['map50']:>6.1f}")
    return "\n".join(lines)
