"""Run prompt tuning for one category in the foreground, with a progress bar (tqdm, on stderr).

It goes through the store's job queue like the background worker (so history and versions stay
in one place), but claims its own job and runs it in this process.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--project", type=Path, required=True, help="project folder")
    parser.add_argument("--category", required=True, help="category to tune (see `partslip store list`)")


def progress_bar(stream=None):
    """A Progress callback (fraction, message) drawing a tqdm bar on stderr; call .close() at the end.

    `stream` defaults to the sys.stderr of the call, not of the import (tests swap it)."""
    from tqdm import tqdm

    bar = tqdm(total=100, unit="%", file=stream or sys.stderr, bar_format="{l_bar}{bar:30}| {n:.0f}% {postfix}")

    def show(fraction: float, message: str) -> None:
        bar.update(max(0.0, min(1.0, fraction)) * 100 - bar.n)
        bar.set_postfix_str(message[:60])

    show.close = bar.close
    show.write = lambda line: bar.write(line, file=stream or sys.stderr)  # a log line above the bar
    return show


def run(args: argparse.Namespace) -> int:
    from pipeline.errors import StoreError
    from pipeline.store import Store
    from pipeline.worker import run_job, worker_token

    with Store(args.project) as store:
        running = store.jobs(args.category, states=("running",))
        if running:
            job = running[0]
            raise StoreError(
                f"{store.path}: tuning job {job.id} for {args.category!r} is already running ({job.progress:.0%}, "
                f"{job.message}); wait for it or stop the worker"
            )
        worker = worker_token()
        job = store.claim_job(worker, job_id=store.enqueue(args.category))
        if job is None:
            raise StoreError(f"{store.path}: another process started tuning {args.category!r} just now; wait for it")
        bar = progress_bar()
        result = run_job(store, job, worker, progress=bar, log=bar.write)
        bar.close()
        if result.state != "done":
            raise StoreError(f"tuning {args.category!r} failed: {result.error}")
        versions = ", ".join(f"v{v}" for v in result.versions)
        print(f"{args.category}: new prompt version {versions}")
        if result.error:
            print(f"note: {result.error}", file=sys.stderr)
    return 0
