"""Batch labeling (`partslip label`): propose every categorized scan of a project, on a local
process pool or on Ray, and record each prediction (files + store row).

`label_one` is the whole per-scan job (load, prepare, propose), a pure function of its arguments
run in a worker process with one thread for torch, BLAS and OpenMP, so both engines give the same
labels bit for bit. The driver decides what to do (skip scans whose prediction is current: same
content hash, same prompt version), hands the jobs to an engine, and writes each result as it
comes back: NPZ, then JSON, then the store row, each atomic, so a kill -9 at any moment loses no
finished prediction. Ray is used as it is: one task per scan, the prompts put once into the
object store, Ray's own scheduling and retries (no layer of ours on top).

Scans are read by the workers from their paths: on a cluster the project folder must be at the
same path on every node (a shared file system); results come back to the driver, which alone
writes the project.
"""

from __future__ import annotations

import fnmatch
import json
import os
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from pipeline.errors import PartslipError, ScanError
from pipeline.predictions import (
    Prediction, clean_partial, content_hash, prediction_stem, read_outside, outside_files, stem_of, write_prediction,
)

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
ENGINES = ("local", "ray")


@dataclass(frozen=True)
class Failure:
    scan: str
    reason: str  # one line


@dataclass(frozen=True)
class Task:
    scan: str  # file name under scans/
    path: str
    category: str
    parts: tuple[str, ...]
    detector: str
    prompt_version: int | None
    content_hash: str


@dataclass
class Summary:
    scans: int = 0
    labeled: int = 0
    skipped: int = 0
    failed: int = 0
    seconds: float = 0.0
    engine: str = "local"
    workers: int = 1
    failures: list[Failure] = field(default_factory=list)

    def to_json(self) -> dict:
        minutes = self.seconds / 60
        return {
            "scans": self.scans, "labeled": self.labeled, "skipped": self.skipped, "failed": self.failed,
            "seconds": round(self.seconds, 3),
            "scans_per_minute": round(self.labeled / minutes, 3) if minutes > 0 else 0.0,
            "engine": self.engine, "workers": self.workers,
        }


# ------------------------------------------------------------------ the per-scan job

def one_thread() -> None:
    """One thread for every numeric library of this process: deterministic and no oversubscription."""
    for var in THREAD_VARS:
        os.environ[var] = "1"
    import torch

    from pipeline import transfer

    torch.set_num_threads(1)
    transfer.ALIGN_THREADS = 1  # the label transfer's alignments too: the pool's processes fill the cores


_DETECTORS: dict[str, object] = {}


def part_miou(pred: np.ndarray, gt: np.ndarray, n_parts: int) -> float:
    """Mean per-part point IoU over the parts present in either (as `partslip simulate` scores)."""
    values = [((pred == j) & (gt == j)).sum() / union for j in range(n_parts)
              if (union := int(((pred == j) | (gt == j)).sum()))]
    return float(np.mean(values)) if values else 1.0


def _gt_sem(scan, parts: Sequence[str]) -> np.ndarray | None:
    """The scan's own semantic labels as indices into `parts` (by name), or None when unlabeled."""
    if scan.sem is None:
        return None
    sem = np.asarray(scan.sem, np.int64)
    own = tuple(scan.parts) or tuple(parts)
    lookup = np.array([list(parts).index(p) if p in parts else -1 for p in own] + [-1], np.int64)
    return lookup[np.where((sem >= 0) & (sem < len(own)), sem, len(own))]


def label_one(scan_path: str | Path, category: str, parts: Sequence[str], detector_spec: str, prompt,
              prompt_version: int | None = None, scan_hash: str | None = None) -> Prediction:
    """Load, prepare and propose one scan: its Prediction (also its part mIoU when it carries labels)."""
    from pipeline.active import confidence, shape_descriptor
    from pipeline.detectors import load_detector, prompt_key
    from pipeline.formats import load_scan
    from pipeline.scene import prepare, propose

    wall, cpu = time.perf_counter(), time.process_time()
    path = Path(scan_path)
    scan = load_scan(path)
    detector = _DETECTORS.get(detector_spec)
    if detector is None:
        detector = _DETECTORS[detector_spec] = load_detector(detector_spec)
    scene = prepare(scan)
    _, seg = propose(scene, tuple(parts), detector, prompt)
    gt = _gt_sem(scan, parts)
    return Prediction(
        scan=path.name, category=category, parts=tuple(parts),
        sem=np.asarray(seg.sem, np.int32), ins=np.asarray(seg.ins, np.int32),
        instance_score=np.asarray(seg.instance_score, np.float32), detector=prompt_key(detector_spec),
        prompt_version=prompt_version, confidence=confidence(seg),
        seconds=time.perf_counter() - wall, cpu_seconds=time.process_time() - cpu,
        content_hash=scan_hash or content_hash(path), descriptor=shape_descriptor(scan, scene.superpoints),
        iou=None if gt is None else part_miou(np.asarray(seg.sem), gt, len(parts)),
        peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,  # KiB on Linux
    )


def run_task(task: Task, prompts: dict) -> Prediction | Failure:
    """`label_one` on a Task with its category's prompt; a bad scan is a Failure, never an exception."""
    prompt = prompts.get(task.category)
    try:
        return label_one(task.path, task.category, task.parts, task.detector, prompt, task.prompt_version, task.content_hash)
    except PartslipError as exc:
        return Failure(task.scan, str(exc).replace(str(Path(task.path).parent) + os.sep, ""))
    except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the batch; said in one line
        text = " ".join(str(exc).split())[:200]
        return Failure(task.scan, f"{task.scan}: could not be proposed ({type(exc).__name__}: {text})")


# ------------------------------------------------------------------ engines

def _ray_task(task: Task, prompts: dict) -> Prediction | Failure:
    one_thread()
    return run_task(task, prompts)


def run_local(tasks: Sequence[Task], prompts: dict, workers: int) -> Iterator[Prediction | Failure]:
    """A process pool of `workers` fresh (spawned) processes, one thread each; results as they finish."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    for var in THREAD_VARS:  # spawned children read these before numpy loads
        os.environ[var] = "1"
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=one_thread) as pool:
        futures = [pool.submit(run_task, t, {t.category: prompts.get(t.category)}) for t in tasks]
        for future in as_completed(futures):
            yield future.result()


def run_ray(tasks: Sequence[Task], prompts: dict, workers: int, address: str | None = None) -> Iterator[Prediction | Failure]:
    """One Ray task per scan; the prompts go into the object store once. Joins the cluster at
    `address`, else starts a local instance with `workers` CPUs (and shuts it down after)."""
    try:
        import ray
    except ImportError:
        raise PartslipError("--engine ray needs Ray: pip install 'partslip-studio[cluster]'") from None
    env = {"env_vars": {var: "1" for var in THREAD_VARS}}
    started = False
    if not ray.is_initialized():
        try:
            if address:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, include_dashboard=False, runtime_env=env, log_to_driver=False)
        except ConnectionError as exc:
            raise PartslipError(f"--ray-address {address}: cannot join the Ray cluster ({exc}); start it with `ray start --head`") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_ray_task)
        prompts_ref = ray.put(prompts)
        pending = [remote.remote(t, prompts_ref) for t in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------ the driver

def scan_category(path: Path, project, load: bool = True) -> str | None:
    """A scan's category: its sidecar JSON's, its own (formats that carry one; read only with
    `load`), else the project's only category; None when it has none."""
    sidecar = path.with_suffix(".json")
    if not path.is_dir() and sidecar.is_file():
        try:
            meta = json.loads(sidecar.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ScanError(f"{sidecar.name}: is not valid JSON ({exc}); it should hold the scan's category") from None
        if isinstance(meta, dict) and meta.get("category"):
            return str(meta["category"])
    if len(project.categories) == 1:
        return next(iter(project.categories))
    if not load:
        return None
    from pipeline.formats import load_scan

    return load_scan(path).category


def _parts(category: str, project, store) -> tuple[str, ...] | None:
    from pipeline.formats import partnete_meta

    return project.parts(category) or store.parts(category) or (tuple(partnete_meta().get(category, ())) or None)


def pushed_scans(store, project) -> set[str]:
    """File names of the project's scans whose labels a person pushed into the store: the app
    pushes with the scan's name as source, `partslip store push` with its path."""
    scans_dir = project.scans_dir.resolve()
    names = set()
    for shape in store.shapes():
        if shape.source is None:
            continue
        source = Path(str(shape.source))
        names.add(str(shape.source))
        if source.is_absolute() and source.parent.resolve() == scans_dir:
            names.add(source.name)
    return names


def select_scans(project, pattern: str | None) -> list[Path]:
    paths = project.scan_paths()
    if pattern:
        paths = [p for p in paths if fnmatch.fnmatch(p.name, pattern) or fnmatch.fnmatch(f"scans/{p.name}", pattern)]
    return paths


def _progress(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="scan", file=sys.stderr, dynamic_ncols=True, leave=True)


def plan(project, store, paths: Sequence[Path], spec: str, force: bool, summary: Summary) -> tuple[list[Task], dict]:
    """The tasks to run and the prompts they need; skips and failures go into `summary`."""
    from pipeline.detectors import prompt_key
    from pipeline.detectors.prototype import NO_PROMPT

    key = prompt_key(spec)
    pushed = pushed_scans(store, project)
    rows = {r.scan: r for r in store.predictions()}
    prompts: dict[str, object] = {}
    versions: dict[str, int | None] = {}
    stems: dict[str, str] = {}
    tasks = []
    for path in paths:
        name = path.name
        try:
            stem = stem_of(name)
            if stem in stems:
                raise ScanError(f"{name}: has the same file stem as {stems[stem]}, so their predictions would share a file; rename one")
            stems[stem] = name
            if name in pushed and not force:
                summary.skipped += 1  # labeled by a person and in the store
                continue
            category = scan_category(path, project)
            if not category:
                raise ScanError(f"{name}: has no category; give it a sidecar {stem}.json with \"category\", or keep one category in project.json")
            parts = _parts(category, project, store)
            if not parts:
                raise ScanError(f"{name}: category {category!r} has no part list; set its parts in project.json")
            if category not in versions:
                newest = store.newest_prompt(category, spec)
                versions[category], prompts[category] = (newest[0], newest[1]) if newest else (None, None)
            if versions[category] is None and spec.partition(":")[0] == "prototype":
                raise ScanError(f"{name}: category {category!r}: {NO_PROMPT}")
            scan_hash = content_hash(path)
            row = rows.get(name)
            stem_path = prediction_stem(project.folder, name)
            current = row is not None and row.content_hash == scan_hash and (
                row.source == "import" or (row.detector == key and row.prompt_version == versions[category]))
            if current and not force and stem_path.with_suffix(".json").is_file() and stem_path.with_suffix(".npz").is_file():
                summary.skipped += 1
                continue
            tasks.append(Task(name, str(path), category, tuple(parts), spec, versions[category], scan_hash))
        except PartslipError as exc:
            summary.failed += 1
            summary.failures.append(Failure(name, str(exc)))
    return tasks, prompts


def record(store, project_folder: Path, prediction: Prediction) -> None:
    """Files first (NPZ, JSON), then the row: what the store lists is always complete on disk."""
    from pipeline.store import PredictionRow, now_iso

    file = write_prediction(project_folder, prediction)
    stamp = now_iso()
    store.record_prediction(PredictionRow(
        scan=prediction.scan, category=prediction.category, content_hash=prediction.content_hash,
        detector=prediction.detector, prompt_version=prediction.prompt_version, confidence=prediction.confidence,
        status="predicted", file=file, source=prediction.source, iou=prediction.iou, seconds=prediction.seconds,
        created=stamp, updated=stamp,
    ))


def label_project(project_folder: str | Path, scans: str | None = None, engine: str = "local", workers: int | None = None,
                  ray_address: str | None = None, force: bool = False, progress: bool = True) -> Summary:
    """Propose every categorized scan of the project that has no current prediction."""
    from pipeline.project import Project
    from pipeline.store import Store

    if engine not in ENGINES:
        raise PartslipError(f"--engine {engine}: use one of {', '.join(ENGINES)}")
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise PartslipError(f"--workers {workers}: use at least 1")
    start = time.perf_counter()
    project = Project.open(project_folder)
    summary = Summary(engine=engine, workers=workers)
    with Store(project) as store:
        clean_partial(project.folder)
        paths = select_scans(project, scans)
        summary.scans = len(paths)
        tasks, prompts = plan(project, store, paths, project.detector, force, summary)
        results: Iterable[Prediction | Failure] = ()
        if tasks:
            results = run_local(tasks, prompts, workers) if engine == "local" else run_ray(tasks, prompts, workers, ray_address)
        bar = _progress(len(tasks), f"label ({engine}, {workers} workers)") if progress and tasks else None
        try:
            for result in results:
                if isinstance(result, Failure):
                    summary.failed += 1
                    summary.failures.append(result)
                else:
                    record(store, project.folder, result)
                    summary.labeled += 1
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    summary.seconds = time.perf_counter() - start
    return summary


def import_predictions(project_folder: str | Path, source: str | Path) -> Summary:
    """Import another model's per-point predictions, matched to the project's scans by file stem."""
    from pipeline.formats import load_scan
    from pipeline.project import Project
    from pipeline.store import Store

    start = time.perf_counter()
    project = Project.open(project_folder)
    summary = Summary(engine="import", workers=1)
    files = outside_files(Path(source))
    scans = {stem_of(p.name): p for p in project.scan_paths()}
    summary.scans = len(files)
    with Store(project) as store:
        clean_partial(project.folder)
        for stem, file in files.items():
            try:
                path = scans.get(stem)
                if path is None:
                    raise ScanError(f"{file.name}: no scan named {stem}.* in {project.scans_dir.name}/; predictions are matched to scans by file stem")
                category = scan_category(path, project)
                parts = _parts(category, project, store) if category else None
                if not parts:
                    raise ScanError(f"{path.name}: has no category with a part list; give it a sidecar JSON with \"category\"")
                scan = load_scan(path)
                sem, ins, score, parts = read_outside(file, scan.n, parts)
                gt = _gt_sem(scan, parts)
                labeled = ins >= 0
                size = np.bincount(ins[labeled], minlength=len(score)).astype(np.float64)
                conf = float((size * score).sum() / max(size.sum(), 1.0)) if labeled.any() else 0.0
                record(store, project.folder, Prediction(
                    scan=path.name, category=category, parts=parts, sem=sem, ins=ins, instance_score=score,
                    detector="import", prompt_version=None, confidence=conf, seconds=0.0, cpu_seconds=0.0,
                    content_hash=content_hash(path), iou=None if gt is None else part_miou(sem, gt, len(parts)),
                    source="import",
                ))
                summary.labeled += 1
            except PartslipError as exc:
                summary.failed += 1
                summary.failures.append(Failure(file.name, str(exc).replace(str(Path(source)) + os.sep, "")))
    summary.seconds = time.perf_counter() - start
    return summary
