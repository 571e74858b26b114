"""The background tuning worker: takes queued jobs from the store and writes new prompt versions.

It runs as its own process (`partslip worker --project DIR`, started beside the app by
`start_worker`), so a crash or kill -9 never touches the app. A heartbeat thread marks the job
alive; a job whose heartbeat stops is retried once by the next worker, then failed. Prompts are
written under temporary names and renamed into place in the same transaction that adds their
rows, so a version is either complete and visible or absent. Each job tunes the project's
detector and refits the prototype detector (the offline fallback); one that cannot be tuned
(weights missing, a replay or simulated detector) is noted on the job without stopping the other.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pipeline.detectors import DEFAULT_SPEC, load_detector
from pipeline.detectors.base import Prompt, save_prompt
from pipeline.errors import PartslipError, StoreError
from pipeline.project import Project
from pipeline.scan import Scan
from pipeline.store import Job, NewVersion, Store
from pipeline.superpoints import compute_superpoints

DEFAULT_POLL_S = 1.0
DEFAULT_STALE_S = 60.0
PROGRESS_S = 0.5  # how often progress reaches the job row (the app polls it)
Progress = Callable[[float, str], None]
Log = Callable[[str], None]


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def worker_token() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def detector_specs(project: Project) -> list[str]:
    """The project's detector, plus the prototype detector (always refit: it is the offline fallback)."""
    spec = project.detector
    specs = [spec]
    if spec.partition(":")[0] != DEFAULT_SPEC:
        specs.append(DEFAULT_SPEC)
    return specs


def remap_labels(scan: Scan, parts: Sequence[str]) -> Scan:
    """The scan's labels re-indexed into `parts` by name; parts not listed become -1."""
    parts = tuple(parts)
    if scan.parts == parts:
        return scan
    lookup = np.array([parts.index(p) if p in parts else -1 for p in scan.parts] + [-1], np.int32)
    sem = lookup[scan.sem]
    ins = np.where(sem >= 0, scan.ins, -1).astype(np.int32)
    return replace(scan, sem=sem, ins=ins, parts=parts)


def kept_superpoints(store: Store, shape_id: int, scan: Scan) -> Scan:
    """A stored shape with its superpoints and its input variants' (`prototype.variant_arrays`): a
    shape pushed before they were kept (or under another cut, or with a damaged file) gets them
    computed once and saved, so later tunings do not compute them again."""
    if not hasattr(scan, "superpoints"):
        return scan
    if scan.superpoints is None:
        sp = compute_superpoints(scan)
        store.save_superpoints(shape_id, sp)
        scan = replace(scan, superpoints=sp)
    if scan.variants is None:  # StoredScan carries both fields
        from pipeline.detectors.prototype import variant_arrays

        arrays = variant_arrays(scan)
        store.save_variants(shape_id, arrays)
        scan = replace(scan, variants=arrays)
    return scan


@dataclass(frozen=True)
class TrainingSet:
    shapes: tuple[Scan, ...]
    ids: tuple[int, ...]
    parts: tuple[str, ...]
    skipped: tuple[str, ...]  # one line per stored shape that could not be loaded


def training_set(store: Store, project: Project, category: str) -> TrainingSet:
    """Every loadable stored shape of `category`, labels in the project's part list for it."""
    parts = project.parts(category) or store.parts(category)
    if not parts:
        raise StoreError(f"{store.path}: has no part list for category {category!r}; push a labeled shape first")
    shapes, ids, skipped = [], [], []
    for info in store.shapes(category):
        try:
            shapes.append(remap_labels(kept_superpoints(store, info.id, store.load_shape(info.id)), parts))
            ids.append(info.id)
        except PartslipError as exc:
            skipped.append(str(exc))
    if not shapes:
        why = f" ({len(skipped)} unreadable: {skipped[0]})" if skipped else ""
        raise StoreError(f"{store.path}: no loadable shapes of category {category!r}{why}; push a labeled shape")
    return TrainingSet(tuple(shapes), tuple(ids), tuple(parts), tuple(skipped))


class _Heartbeat:
    """Writes progress and a sign of life to the job row from a thread, independent of tune's pace."""

    def __init__(self, store: Store, job: Job, worker: str, interval_s: float) -> None:
        self.store, self.job, self.worker, self.interval_s = store, job, worker, interval_s
        self.progress, self.message, self.detector = 0.0, "starting", None
        self.owned = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat-{job.id}", daemon=True)

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def beat(self) -> None:
        try:
            self.owned = self.store.heartbeat(self.job.id, self.worker, self.progress, self.message, self.detector)
        except StoreError:
            pass  # a busy or briefly unreadable store: the next beat tries again

    def _run(self) -> None:
        """Beat every `interval_s`, and sooner (at most twice a second) when progress moved."""
        last_beat, last_seen = time.monotonic(), (self.progress, self.message)
        while not self._stop.wait(min(self.interval_s, PROGRESS_S)):
            seen = (self.progress, self.message)
            if seen != last_seen or time.monotonic() - last_beat >= self.interval_s:
                self.beat()
                last_beat, last_seen = time.monotonic(), seen


class WorkerStopped(BaseException):
    """Raised from a progress report once a stop was requested: unwinds the job like Ctrl-C would."""


class _JobFailed(Exception):
    """Every detector of the job failed; the message lists why."""


def _tune_one(spec: str, job: Job, data: TrainingSet, stem: Path, report: Progress) -> NewVersion:
    """Tune one detector and write its prompt under the temporary `stem` (not yet a version)."""
    started = time.monotonic()
    report(0.0, f"tuning on {len(data.shapes)} shapes")
    tuned = load_detector(spec).tune(list(data.shapes), data.parts, report)
    meta = {
        **tuned.meta,
        "detector": spec,
        "category": job.category,
        "parts": list(data.parts),
        "shapes": list(data.ids),
        "skipped": list(data.skipped),
        "job": job.id,
    }
    save_prompt(Prompt(tensors=tuned.tensors, meta=meta), stem)
    metrics = {k: v for k, v in tuned.meta.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    metrics.update(tune_seconds=round(time.monotonic() - started, 3), skipped=len(data.skipped))
    return NewVersion(spec, stem, data.ids, metrics)


def run_job(
    store: Store,
    job: Job,
    worker: str,
    progress: Progress | None = None,
    heartbeat_s: float = 2.0,
    log: Log = _stderr,
    stop: threading.Event | None = None,
) -> Job:
    """Tune every detector of the project on the category's shapes; publish the prompts or fail the job.

    When `stop` is set the job gives itself back to the queue at the detector's next progress
    report (raising WorkerStopped there, in plain Python, never inside native code).
    """
    started = time.monotonic()
    temp_stems: list[Path] = []
    with _Heartbeat(store, job, worker, heartbeat_s) as hb:
        try:
            project = store.project.reload()
            data = training_set(store, project, job.category)
            specs = detector_specs(project)
            hb.detector = specs[0]
            new_versions, problems = [], []
            for i, spec in enumerate(specs):

                def report(fraction: float, message: str, i: int = i, spec: str = spec) -> None:
                    if stop is not None and stop.is_set():
                        raise WorkerStopped(f"stopped during {spec}: {message}")
                    hb.progress = (i + min(max(float(fraction), 0.0), 1.0)) / len(specs)
                    hb.message = f"{spec}: {message}"
                    if progress is not None:
                        progress(hb.progress, hb.message)

                stem = store.temp_prompt_stem(job.category)
                temp_stems.append(stem)
                try:
                    new_versions.append(_tune_one(spec, job, data, stem, report))
                except PartslipError as exc:  # one detector failing must not stop the others
                    problems.append(f"{spec}: {exc}")
                except Exception as exc:  # a bug in a detector: record it, keep serving
                    traceback.print_exc(file=sys.stderr)
                    problems.append(f"{spec}: internal error: {type(exc).__name__}: {exc}")
            if not new_versions:
                raise _JobFailed("; ".join(problems))
            hb.message = "publishing"
            hb.beat()
            numbers = store.finish_job(job, worker, new_versions, note="; ".join(problems) or None)
            if numbers is None:
                log(f"job {job.id} {job.category}: taken over by another worker after a missed heartbeat; result dropped")
            else:
                pairs = ", ".join(f"v{n} ({v.detector})" for n, v in zip(numbers, new_versions))
                log(f"job {job.id} {job.category}: done in {time.monotonic() - started:.1f} s: {pairs} from {len(data.ids)} shapes")
                for problem in problems:
                    log(f"job {job.id} {job.category}: not tuned: {problem}")
        except (PartslipError, _JobFailed) as exc:
            store.fail_job(job, worker, str(exc))
            log(f"job {job.id} {job.category}: failed: {exc}")
        except Exception as exc:  # a bug must not kill the worker: record it, keep serving
            traceback.print_exc(file=sys.stderr)
            store.fail_job(job, worker, f"internal error: {type(exc).__name__}: {exc}")
            log(f"job {job.id} {job.category}: failed with an internal error ({type(exc).__name__})")
        except BaseException:  # shutdown (SIGTERM, Ctrl-C): give the job back, uncounted
            store.release_job(job, worker, "the worker was stopped; it resumes when a worker runs")
            raise
        finally:
            for stem in temp_stems:
                for suffix in (".safetensors", ".json"):
                    stem.with_suffix(suffix).unlink(missing_ok=True)
    return store.job(job.id)


def run_worker(
    project_folder: str | Path,
    once: bool = False,
    poll: float = DEFAULT_POLL_S,
    stale_s: float = DEFAULT_STALE_S,
    stop: threading.Event | None = None,
    log: Log = _stderr,
) -> int:
    """Serve the project's job queue until `stop` is set (or, with `once`, until it is empty).

    Returns the number of jobs run.
    """
    stop = stop or threading.Event()
    store = Store(project_folder)
    worker = worker_token()
    heartbeat_s = max(0.2, min(2.0, stale_s / 5))
    done = 0
    try:
        while not stop.is_set():
            for stale in store.recover_stale(stale_s):
                log(f"job {stale.id} {stale.category}: {stale.state} ({stale.error or stale.message})")
            job = store.claim_job(worker)
            if job is None:
                if once:
                    break
                stop.wait(poll)
                continue
            log(f"job {job.id} {job.category}: started (attempt {job.attempts})")
            run_job(store, job, worker, heartbeat_s=heartbeat_s, log=log, stop=stop)
            done += 1
    except WorkerStopped as exc:
        log(f"worker stopped: {exc}; the job went back to the queue")
    finally:
        store.close()
    return done


def stop_on_signals(stop: threading.Event, signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT)) -> None:
    """Turn `signals` into `stop.set()`; a second one exits at once (its job is then retried as stale).

    Call it from the main thread. The Python-level handlers do nothing: SIGTERM's C handler only
    writes the signal number to a wakeup socket, and a thread reading it sets `stop`. So nothing
    is ever raised inside native code (cut pursuit, torch) and no lock is taken in a handler. (A
    handler raising SystemExit crashed the worker with SIGSEGV in 4 of 12 loaded test runs.)
    """
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    for signum in signals:
        signal.signal(signum, lambda number, frame: None)
        signal.siginterrupt(signum, False)  # restart interrupted system calls instead of EINTR

    def watch(keep_open: socket.socket = writer) -> None:
        received = 0
        while True:
            for number in reader.recv(64):
                if number not in signals:
                    continue
                received += 1
                if received > 1:
                    os._exit(128 + number)
                stop.set()
                _stderr(f"worker: {signal.Signals(number).name}: stopping at the job's next step (send it again to exit now)")

    threading.Thread(target=watch, name="signals", daemon=True).start()


def start_worker(project_folder: str | Path, stale_s: float | None = None, **popen_kwargs) -> subprocess.Popen:
    """Start `partslip worker --project DIR` as a child process (what `partslip serve` runs beside the app)."""
    command = [sys.executable, "-m", "app.cli", "worker", "--project", str(Path(project_folder).resolve())]
    if stale_s is not None:
        command += ["--stale-seconds", str(stale_s)]
    popen_kwargs.setdefault("cwd", Path(__file__).resolve().parents[1])
    return subprocess.Popen(command, **popen_kwargs)
