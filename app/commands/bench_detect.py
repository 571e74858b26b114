"""What proposing costs: the prototype detector's tuning and proposing, and the forward time and
peak memory of Grounding DINO / OWLv2 at their published sizes.

Prototype (the default detector, no weights): tune on --shapes stored shapes of one category
(../shared/data/fused when present, demo scans otherwise) twice, cold (each shape's superpoints
computed, as for shapes that come without them), from a store (the superpoints and input variants kept in it,
loaded with the shapes: a worker's first job) and warm (cached in the process), then
propose on a prepared --points scan of the same category (views and superpoints done: what the app
does on Propose). Targets: tune <= 10 s, propose <= 0.3 s. Wall seconds beside CPU seconds (this
process), since other load on a shared machine disturbs the wall clock.

`--size tiny|base`: Grounding DINO tiny/base and OWLv2 B/16 / L/14 built at their published
architecture sizes (pipeline.detectors.tiny) with RANDOM weights, run through the real detect code
on --views views of a demo scan at --image px, on the CPU and on CUDA when present. A speed and
memory figure only, never a quality one. `--size toy` uses the few-layer test configs at the view size (quick).
Peak memory: the process's peak resident set during the timed call (CPU; reset before it, so it
includes what the process already holds: torch, the weights, the warm-up's allocator cache), or
torch's peak allocated CUDA memory. `--checkpoint SPEC` times real detector checkpoints too.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

TARGETS = {"tune": 10.0, "propose": 0.3}
NOTE = "random weights at the published architecture sizes: a speed and memory figure only, never a quality one"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=None, help="also write every number here")
    parser.add_argument("--size", choices=("toy", "tiny", "base"), default=None, help="time Grounding DINO and OWLv2 at this size (random weights)")
    parser.add_argument("--device", choices=("all", "cpu", "cuda"), default="all", help="where --size runs: cpu, cuda, or all present (default)")
    parser.add_argument("--views", type=int, default=10, help="views per detect call (default: %(default)s)")
    parser.add_argument("--image", type=int, default=800, help="rendered view size in pixels (default: %(default)s)")
    parser.add_argument("--batch", type=int, default=10, help="views per forward pass (the detectors' default: %(default)s)")
    parser.add_argument("--aggregate", action="store_true", help="also time multi-view feature aggregation (aggregate=on)")
    parser.add_argument("--repeat", type=int, default=1, help="timed calls per measurement; the fastest is reported (default: %(default)s)")
    parser.add_argument("--no-prototype", action="store_true", help="skip the prototype's tune and propose timing")
    parser.add_argument("--shapes", type=int, default=16, help="stored shapes the prototype tunes on (default: %(default)s)")
    parser.add_argument("--points", type=int, default=50000, help="points of the demo scans when no fused shapes exist (default: %(default)s)")
    parser.add_argument("--category", default=None, help="category of the stored shapes (default: the fused category with most shapes)")
    parser.add_argument("--data", type=Path, default=None, help="folder of labeled fused shapes (default: ../shared/data/fused, demo scans when absent)")
    parser.add_argument("--checkpoint", action="extend", nargs="+", default=[], metavar="SPEC", help="real detector specs to time too")
    parser.add_argument("--allow-download", action="store_true", help="let a --checkpoint download its weights")


def clock(fn, repeat: int = 1):
    """(wall s, CPU s) of the fastest of `repeat` calls, and its result."""
    from pipeline.timing import best_time

    return best_time(fn, repeat)


def store_shapes(args: argparse.Namespace):
    """(source, category, shapes to tune on, a held-out shape to propose on)."""
    from pipeline.errors import PartslipError

    root = Path(__file__).resolve().parents[2]
    folder = args.data if args.data is not None else root.parent / "shared" / "data" / "fused"
    if folder.is_dir():
        from pipeline.formats import load_scan

        by_category: dict[str, list[Path]] = {}
        for path in sorted(folder.glob("*.npz")):
            by_category.setdefault(path.stem.rsplit("_", 1)[0], []).append(path)
        category = args.category or max(sorted(by_category), key=lambda c: len(by_category[c]))
        paths = by_category.get(category, [])
        if len(paths) < args.shapes + 1:
            raise PartslipError(f"{folder}: {len(paths)} {category} shapes, need {args.shapes + 1} (--shapes + one to propose on); lower --shapes")
        scans = [load_scan(p) for p in paths[: args.shapes + 1]]
        return f"{folder} ({category})", category, scans[:-1], scans[-1]
    from pipeline.demo import generate

    category = args.category or "Chair"
    scans = [generate(category, seed=i, points=args.points) for i in range(args.shapes + 1)]
    return f"demo scans ({category}, {args.points} points)", category, scans[:-1], scans[-1]


def bench_prototype(args: argparse.Namespace) -> dict:
    from pipeline.detectors import load_detector, prototype
    from pipeline.scene import prepare, propose

    source, category, shapes, held = store_shapes(args)
    parts = list(held.parts)
    detector = load_detector("prototype")
    cache = getattr(prototype, "_SAMPLES", None)
    if cache is not None:
        cache.clear()  # cold: no shape's superpoints known yet
    cold, cold_cpu, _ = clock(lambda: detector.tune(shapes, parts))
    warm, warm_cpu, prompt = clock(lambda: detector.tune(shapes, parts), max(args.repeat, 2))
    store_row = tune_from_store(shapes, category, parts, detector, cache)
    scene = prepare(held, size=args.image)  # "prepared": views and superpoints are done before Propose
    propose(scene, parts, detector, prompt)  # warm-up
    wall, cpu, (_, seg) = clock(lambda: propose(scene, parts, detector, prompt), max(args.repeat, 3))
    result = {
        "source": source,
        "category": category,
        "shapes": len(shapes),
        "propose_points": held.n,
        "tune_cold": {"wall_s": round(cold, 3), "cpu_s": round(cold_cpu, 3)},
        "tune_cold_store": store_row["tune"],
        "push": store_row["push"],
        "tune_warm": {"wall_s": round(warm, 3), "cpu_s": round(warm_cpu, 3)},
        "propose": {"wall_s": round(wall, 4), "cpu_s": round(cpu, 4)},
        "targets_s": TARGETS,
    }
    print(f"prototype detector: tune on {len(shapes)} stored shapes of {source}; propose on a prepared {held.n:,}-point scan")
    rows = (("tune (cold, scans: superpoints computed)", "tune_cold", "tune"), ("tune (cold, from the store: superpoints and input variants kept)", "tune_cold_store", "tune"),
            ("tune (warm)", "tune_warm", "tune"), ("propose", "propose", "propose"))
    print(f"  push {len(shapes)} shapes into a store (superpoints computed there): {store_row['push']['wall_s']:.3f} s wall {store_row['push']['cpu_s']:.3f} s cpu")
    for label, key, target in rows:
        row = result[key]
        verdict = "ok" if row["wall_s"] <= TARGETS[target] else "over"
        print(f"  {label:<54} {row['wall_s']:8.3f} s wall {row['cpu_s']:8.3f} s cpu   (target {TARGETS[target]} s, {verdict})")
    print(f"  ({seg.instances} instances proposed)", flush=True)
    return result


def tune_from_store(shapes, category: str, parts, detector, cache) -> dict:
    """What a worker's first tuning costs on a store: push the shapes into a temporary project
    (each push keeps the scan's superpoints), forget every cached sample, then load the shapes
    from the store and tune (timed together: the worker does both)."""
    import json
    import tempfile

    from pipeline import borders
    from pipeline.store import Store

    with tempfile.TemporaryDirectory() as folder:
        Path(folder, "project.json").write_text(json.dumps({"name": "bench", "detector": "prototype", "categories": {category: list(parts)}}))
        with Store(folder) as store:
            push, push_cpu, ids = clock(lambda: [store.push(s, category, source=f"bench:{i}") for i, s in enumerate(shapes)])
            if cache is not None:
                cache.clear()
            borders._CACHE.clear()  # a fresh worker has no border rows in memory: the store's kept context serves
            tune, tune_cpu, _ = clock(lambda: detector.tune([store.load_shape(i) for i in ids], parts))
    return {"push": {"wall_s": round(push, 3), "cpu_s": round(push_cpu, 3)}, "tune": {"wall_s": round(tune, 3), "cpu_s": round(tune_cpu, 3)}}


def peak_reset(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    else:
        try:  # Linux: writing 5 resets the peak resident set (VmHWM) to the current one
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            pass


def peak_mib(device) -> tuple[float, float]:
    """(peak MiB since the last reset, MiB held now). Before the call, held = the process, the weights
    and the warm-up's allocator cache (CPU), or the allocated tensors (CUDA)."""
    import resource

    import torch

    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20, torch.cuda.memory_allocated(device) / 2**20
    status = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key, _, value = line.partition(":")
            status[key] = value.strip()
        return float(status["VmHWM"].split()[0]) / 1024, float(status["VmRSS"].split()[0]) / 1024
    except (OSError, KeyError, ValueError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0.0


def build(kind: str, size: str, device, batch: int, folder: Path, image: int = 800):
    """A detector of `kind` at `size` on `device`, through the backend's own detect code (toy models see `image` px)."""
    import threading

    import numpy as np
    import torch

    from pipeline.detectors import grounding_dino, hf, owlv2, tiny

    if size == "toy":  # saved and loaded back through the real loading code, as the tests do
        from pipeline.detectors import load_detector

        path = (tiny.build_grounding_dino if kind == "grounding-dino" else tiny.build_owlv2)(folder / kind, image_size=image)
        detector = load_detector(f"{kind}:{path}")
        return replace(detector, batch=batch), sum(p.numel() for p in detector.loaded.model.parameters())
    from transformers import GroundingDinoForObjectDetection, Owlv2ForObjectDetection

    make = tiny.published_grounding_dino if kind == "grounding-dino" else tiny.published_owlv2
    config, tokenizer, dims = make(size)
    torch.manual_seed(0)
    model = (GroundingDinoForObjectDetection if kind == "grounding-dino" else Owlv2ForObjectDetection)(config)
    dtype = torch.float16 if device.type == "cuda" else torch.float32  # as pipeline.detectors.hf loads
    model.to(device=device, dtype=dtype).eval().requires_grad_(False)
    fixed = kind == "owlv2"
    mean, std = ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)) if fixed else ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
    loaded = hf.Loaded(model, tokenizer, device, dtype, dims, fixed, np.float32(mean), np.float32(std), threading.Lock())
    cls = grounding_dino.GroundingDinoDetector if kind == "grounding-dino" else owlv2.Owlv2Detector
    name = tiny.PUBLISHED[size][kind]
    return cls(spec=f"{kind}:{name} (random weights)", loaded=loaded, batch=batch), sum(p.numel() for p in model.parameters())


def bench_sizes(args: argparse.Namespace) -> dict:
    import tempfile

    import torch

    from pipeline.demo import generate
    from pipeline.detectors.tiny import PUBLISHED
    from pipeline.errors import PartslipError
    from pipeline.scene import Scene, prepare
    from pipeline.views import OFFICIAL_VIEWS, sphere_views

    if args.views < 1 or args.image < 32 or args.batch < 1:
        raise PartslipError("--views and --batch must be at least 1 and --image at least 32 px")
    devices = [d for d in ("cpu", "cuda") if args.device in ("all", d) and (d == "cpu" or torch.cuda.is_available())]
    if args.device == "cuda" and not devices:
        raise PartslipError("--device cuda: torch sees no CUDA device here; use --device cpu")
    scan = generate("Chair", seed=0, points=20000)
    angles = OFFICIAL_VIEWS if args.views == len(OFFICIAL_VIEWS) else sphere_views(args.views)
    scene = prepare(scan, angles=angles, size=args.image)
    one = Scene(scan, type(scene.views)(**{k: v[:1] for k, v in scene.views.__dict__.items()}), scene.superpoints)
    parts = list(scan.parts)
    names = PUBLISHED.get(args.size, {"grounding-dino": "toy test config", "owlv2": "toy test config"})
    print(f"--size {args.size}: {NOTE}")
    print(f"{args.views} views at {args.image} px, batch {args.batch}, parts {' . '.join(parts)}; torch {torch.get_num_threads()} CPU threads")
    if "cuda" not in devices:
        print("  (no CUDA device here: CPU only)")
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="partslip-bench-") as tmp:
        for device_name in devices:
            device = torch.device(device_name)
            for kind in ("grounding-dino", "owlv2"):
                detector, params = build(kind, args.size, device, args.batch, Path(tmp), args.image)
                variants = [("", detector)] + ([(",aggregate=on", replace(detector, aggregate=True))] if args.aggregate else [])
                for suffix, det in variants:
                    det.detect(one, parts)  # warm-up on one view: lazy init, allocator, kernels
                    peak_reset(device)
                    held = peak_mib(device)[1]
                    wall, cpu, found = clock(lambda d=det: d.detect(scene, parts), args.repeat)
                    peak = peak_mib(device)[0]
                    weights = params * (2 if device.type == "cuda" else 4) / 2**20  # float16 on CUDA, as hf loads
                    label = f"{kind}{suffix} {device_name}"
                    results[label] = {
                        "model": names[kind], "size": args.size, "device": device_name, "parameters_m": round(params / 1e6, 1),
                        "views": scene.views.k, "image_px": args.image, "batch": args.batch, "wall_s": round(wall, 3),
                        "cpu_s": round(cpu, 3), "per_view_s": round(wall / scene.views.k, 3), "peak_mib": round(peak), "held_mib": round(held),
                        "weights_mib": round(weights),
                        "boxes": found.m,
                    }
                    print(
                        f"  {label:<30} {names[kind]:<38} {params / 1e6:6.1f} M params  {wall:8.2f} s wall {cpu:8.2f} s cpu "
                        f"({wall / scene.views.k:.2f} s/view)  peak {peak:7.0f} MiB (weights {weights:.0f}, resident before {held:.0f})",
                        flush=True,
                    )
                del detector, variants
                if device.type == "cuda":
                    torch.cuda.empty_cache()
    return {"note": NOTE, "rows": results}


def bench_checkpoints(args: argparse.Namespace) -> dict:
    from pipeline.demo import generate
    from pipeline.detectors import load_detector
    from pipeline.scene import prepare

    detectors = {spec: load_detector(spec, allow_download=args.allow_download) for spec in args.checkpoint}  # fail early
    scan = generate("Chair", seed=0, points=20000)
    scene = prepare(scan, size=args.image)
    out = {}
    for spec, detector in detectors.items():
        detector.detect(scene, scan.parts)
        wall, cpu, _ = clock(lambda d=detector: d.detect(scene, scan.parts), max(args.repeat, 3))
        out[spec] = {"views": scene.views.k, "wall_s": round(wall, 4), "cpu_s": round(cpu, 4)}
        print(f"{spec:<48} {scene.views.k} views at {args.image} px  {wall:.3f} s wall {cpu:.3f} s cpu", flush=True)
    return out


def run(args: argparse.Namespace) -> int:
    from pipeline.atomic import atomic_write_bytes

    report: dict = {}
    if args.checkpoint:
        report["checkpoints"] = bench_checkpoints(args)
    if not args.no_prototype:
        report["prototype"] = bench_prototype(args)
    if args.size:
        report["sizes"] = bench_sizes(args)
    if args.json:
        atomic_write_bytes(args.json, json.dumps(report, indent=1).encode())
    return 0
