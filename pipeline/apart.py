"""Superpoint cuts of large scans in a child process.

Cut pursuit (pycut-pursuit) holds the GIL for its whole run: about 1.5 s of CPU on the 100k-point
sample of a 2M-point scan. Run in a thread of the app, it froze the server's event loop and every
tab's clicks for that long (measured: a 5 ms sleep loop woke 12 s late during one cut on the loaded
machine). The granularity slider and the region levels of a large scan therefore cut in one
spawned worker process (started on first use, reused, closed by `shutdown`); small scans cut in
the calling thread (milliseconds). Same function, same arguments: the same partition.
"""

from __future__ import annotations

import atexit
import multiprocessing
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from pipeline.scan import Scan
from pipeline.superpoints import CUT_POINTS, Superpoints, compute_superpoints

APART_ABOVE = CUT_POINTS  # scans of more points cut in the worker process

_lock = threading.Lock()
_pool: ProcessPoolExecutor | None = None


def superpoints_apart(scan: Scan, reg: float) -> Superpoints:
    """compute_superpoints(scan, reg) in the worker process for a large scan (in this thread otherwise,
    or where no process can be started)."""
    if scan.n <= APART_ABOVE:
        return compute_superpoints(scan, reg=reg)
    try:
        return _worker().submit(compute_superpoints, scan, reg).result()
    except (OSError, RuntimeError, BrokenProcessPool):  # no worker process here: cut in this thread
        return compute_superpoints(scan, reg=reg)


def _worker() -> ProcessPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        return _pool


def worker_peak_mb() -> float | None:
    """Peak resident memory of the worker process (MB), None when none runs (benchmarks)."""
    with _lock:
        procs = list(getattr(_pool, "_processes", {}).values()) if _pool is not None else []
    peaks = []
    for proc in procs:
        try:
            for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peaks.append(int(line.split()[1]) / 1024)
        except OSError:
            continue
    return max(peaks) if peaks else None


def shutdown() -> None:
    """Stop the worker process (the app's stop; also at exit)."""
    global _pool
    with _lock:
        pool, _pool = _pool, None
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


atexit.register(shutdown)
