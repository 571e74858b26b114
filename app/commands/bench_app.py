"""`partslip bench app`: server-side click-to-recolor and load latency on a large scan.

Runs the real app on a temporary project holding one demo chair of --points points, connects the
test websocket client, and times (a) a click message from entering the server's handler to the
recolor being queued for sending, (b) a load request to the point cloud being queued, plus the
client-observed round trips of both (which add serialization, socket and decode time).

Issue 14 (2M points): the scan on screen within 2 s of Load (of a large scan a subsample is
drawn: pipeline.draw), a click recolors within 30 ms server-side, peak memory at most 3 GB. The
demo scan is made in a child process, so `peak_rss_mb` is the app's (server, scan, session,
superpoints, views) and not the generator's. On a shared machine wall times include waiting for
a core: `click_cpu_ms` / `load_cpu_ms` are the CPU time of the handler's own thread.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--points", type=int, default=300_000)
    parser.add_argument("--clicks", type=int, default=30, help="clicks to time (median reported; at least 20)")
    parser.add_argument("--loads", type=int, default=5, help="cold loads to time (median reported)")
    parser.add_argument("--json", dest="json_path", default=None,
                        help="write {points, drawn, click_to_recolor_ms, click_cpu_ms, region_click_ms, region_click_cpu_ms, region_click_sized_ms, load_ms, load_cpu_ms, first_load_ms, superpoints_s, prepare_s, prepare_stall_ms, peak_rss_mb, cut_worker_peak_mb}")


def run(args: argparse.Namespace) -> int:
    import resource
    import subprocess
    import sys

    import numpy as np

    from pipeline.atomic import atomic_write_bytes

    from app.viser_client import ViserClient

    TimedStudio = _timed_studio()

    clicks = max(args.clicks, 20)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "bench"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", MAKE_SCAN, str(folder / "scans" / "chair.npz"), str(args.points)], check=True)
        print(f"made a {args.points:,}-point chair in {time.perf_counter() - t0:.1f} s (in a child process)")

        studio = TimedStudio(folder, port=0, start_worker=False).start()
        probe = _StallProbe()
        try:
            t0 = time.perf_counter()
            client = ViserClient(studio.port)
            client.camera((1.2, 0.8, 1.7), (0, 0, 0))
            client.wait(lambda: "/scan" in client.scene and studio.views, 120, "the first scan")
            view = next(iter(studio.views.values()))
            first_load_ms = studio.load_ms[0] if studio.load_ms else float("nan")
            client.wait(lambda: re.search(r"\d+ superpoints", client.texts()), 600, "the session (superpoints)")
            superpoints_s = time.perf_counter() - t0
            studio.preparation(view.key).wait(600)
            prepare_s = time.perf_counter() - t0
            stall_ms = probe.stop()  # the server's other threads while the scan prepared
            scan = view.info.scan
            print(f"first load: scan queued {first_load_ms:.0f} ms after the tab's load began; superpoints ready "
                  f"{superpoints_s:.1f} s, views too {prepare_s:.1f} s after connecting (in the background)")
            client.set_value("Color by", "instance")  # every edit then changes colors (a new instance id)
            client.wait(lambda: view.mode == "instance", 30, "instance colors")
            client.set_value("Tool", "paint")  # click_to_recolor_ms: the plain one-superpoint click
            client.wait(lambda: view.tool == "paint", 30, "the paint tool")

            rng = np.random.default_rng(0)
            rays = []
            for target in rng.choice(scan.n, clicks, replace=False):
                p = view.info.scan.xyz[target]
                rays.append((p + [0.0, 0.0, 3.0], [0.0, 0.0, -1.0]))
            round_trips = []
            for k, (origin, direction) in enumerate(rays):
                seen = client.messages
                before = studio.click_ms[:]
                t = time.perf_counter()
                client.click_scene(origin, direction, modifier="cmd/ctrl" if k % 2 else None)
                client.wait(lambda: len(studio.click_ms) > len(before), 30, "the click")
                if studio.click_changed[-1]:
                    client.wait(lambda: client.messages > seen, 30, "the recolor")
                    round_trips.append(1000 * (time.perf_counter() - t))
            timed = [ms for ms, changed in zip(studio.click_ms, studio.click_changed) if changed]
            timed_cpu = [ms for ms, changed in zip(studio.click_cpu_ms, studio.click_changed) if changed]
            region_ms = _region_clicks(client, studio, view, rays)
            plain_cpu = len(studio.region_cpu_ms)
            view.session.set_sizes(_own_sizes(scan, view.session.parts))  # as a store holding this shape would give
            sized_ms = _region_clicks(client, studio, view, rays, warm=False)

            load_ms, load_rt, load_cpu = [], [], []
            for _ in range(args.loads):
                with studio._lock:
                    studio._infos.clear()  # a cold load: read the file again
                with client._cond:
                    client.scene.pop("/scan", None)  # wait for the new cloud, not the old one
                done = len(studio.load_ms)  # the first load (on connect) is in there too
                t = time.perf_counter()
                client.set_value("Scan", client.props("Scan")["options"][0])
                client.click_button("Load scan")
                client.wait(lambda: len(studio.load_ms) > done, 60, "the load")
                load_ms.append(studio.load_ms[-1])
                load_cpu.append(studio.load_cpu_ms[-1])
                client.wait(lambda: "/scan" in client.scene and len(client.points()) == view.draw.m, 60, "the scan")
                load_rt.append(1000 * (time.perf_counter() - t))
            client.close()
            from pipeline.apart import worker_peak_mb

            worker_mb = worker_peak_mb()  # the cut worker process (region levels of a large scan), before stop ends it
        finally:
            probe.stop()
            studio.stop()

    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {
        "points": int(scan.n),
        "drawn": int(view.draw.m),
        "click_to_recolor_ms": round(statistics.median(timed), 2),
        "click_cpu_ms": round(statistics.median(timed_cpu), 2),
        "load_ms": round(statistics.median(load_ms), 1),
        "load_cpu_ms": round(statistics.median(load_cpu), 1),
        "first_load_ms": round(first_load_ms, 1),
        "superpoints_s": round(superpoints_s, 2),
        "prepare_s": round(prepare_s, 2),
        "prepare_stall_ms": round(stall_ms, 1),
        "peak_rss_mb": round(peak_mb),
        "cut_worker_peak_mb": None if worker_mb is None else round(worker_mb),
        "region_click_ms": round(statistics.median(region_ms), 2),
        "region_click_cpu_ms": round(statistics.median(studio.region_cpu_ms[:plain_cpu]), 2),
        "region_click_sized_ms": round(statistics.median(sized_ms), 2),
    }
    load_target = 2000 if scan.n >= 1_000_000 else 1000
    print(f"points                      {scan.n:,} ({view.draw.m:,} drawn)")
    print(f"stall while preparing       {result['prepare_stall_ms']:.0f} ms: the longest a 5 ms sleep in another thread of the"
          " server overslept between connect and the end of preparation (the GIL, and the shared machine's cores)")
    print(f"click -> recolor queued     median {result['click_to_recolor_ms']:.1f} ms over {len(timed)} clicks, "
          f"{result['click_cpu_ms']:.1f} ms cpu of the handler's thread (target <= 30)")
    print(f"click round trip (client)   median {statistics.median(round_trips):.1f} ms")
    print(f"region click -> recolor     median {result['region_click_ms']:.1f} ms ({result['region_click_cpu_ms']:.1f} ms CPU)"
          f" over {len(region_ms)} region clicks (target <= 50)")
    print(f"... with the store's sizes  median {result['region_click_sized_ms']:.1f} ms over {len(sized_ms)} region clicks"
          " (a first click tries finer levels for a region of a stored instance's size: pipeline.region.SIZE_LEVELS)")
    print(f"load -> scan queued         median {result['load_ms']:.0f} ms over {len(load_ms)} cold loads, "
          f"{result['load_cpu_ms']:.0f} ms cpu (target <= {load_target})")
    print(f"load round trip (client)    median {statistics.median(load_rt):.0f} ms")
    both = peak_mb + (worker_mb or 0.0)
    print(f"peak memory                 {peak_mb:.0f} MB app + {worker_mb or 0:.0f} MB cut worker process = {both:.0f} MB at most"
          " (target <= 3000 at 2M points)")
    if args.json_path:
        atomic_write_bytes(args.json_path, (json.dumps(result, indent=1) + "\n").encode())
    return 0


MAKE_SCAN = """
import json, sys
from pathlib import Path
from pipeline.atomic import atomic_write_bytes
from pipeline.demo import generate, npz_bytes
path, points = Path(sys.argv[1]), int(sys.argv[2])
scan = generate("Chair", seed=0, points=points)
atomic_write_bytes(path, npz_bytes(xyz=scan.xyz, rgb=scan.rgb, normal=scan.normal, sem=scan.sem, ins=scan.ins))
atomic_write_bytes(path.with_suffix(".json"), json.dumps({"category": "Chair", "parts": list(scan.parts)}).encode())
"""


def _own_sizes(scan, parts) -> dict[int, np.ndarray]:
    """The sizes a prompt tuned on this very scan would hand the session after Propose
    (pipeline.instances.stored_shares), by index into the session's `parts`."""
    from pipeline.instances import stored_shares

    return {} if scan.sem is None else stored_shares([(scan.sem, scan.ins)], scan.parts, parts)


def _region_clicks(client, studio, view, rays, warm: bool = True) -> list[float]:
    """Region clicks (the default tool), once the session's region levels are ready: a click on a
    new instance, then a Ctrl-click on it, in turn; handler time of the clicks that changed labels."""
    client.set_value("Tool", "region")
    client.wait(lambda: view.tool == "region", 30, "the region tool")
    if warm:
        t0 = time.perf_counter()
        client.wait(lambda: bool(view.session.levels), 600, "the region levels")
        print(f"region levels ready {time.perf_counter() - t0:.1f} s after the clicks above (background, once per scan)")
        view.session.region_click(0, 0)  # the first click builds the level graphs if the warm-up has not
        view.session.undo()
    start = len(studio.click_ms)
    for k, (origin, direction) in enumerate(rays):
        if k % 2 == 0:
            client.click_button("New instance")
            client.wait(lambda: view.active_instance is None, 30, "a new instance")
        before = len(studio.click_ms)
        client.click_scene(origin, direction, modifier="cmd/ctrl" if k % 2 else None)
        client.wait(lambda: len(studio.click_ms) > before, 300, "the region click")
    return [ms for ms, changed in zip(studio.click_ms[start:], studio.click_changed[start:]) if changed]


class _StallProbe:
    """A thread of the server process that sleeps 5 ms in a loop and keeps its longest oversleep:
    how long the server's event loop could not run (e.g. a cut holding the GIL) while it ran."""

    def __init__(self) -> None:
        import threading

        self.worst_ms, self._stop = 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, name="stall probe", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.perf_counter()
            time.sleep(0.005)
            self.worst_ms = max(self.worst_ms, 1000 * (time.perf_counter() - t) - 5.0)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.worst_ms


def _timed_studio():
    from app.server import Studio

    class TimedStudio(Studio):
        """The app with timers around the click handler and the scan-sending half of load."""

        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, **kw)
            self.click_ms: list[float] = []
            self.click_changed: list[bool] = []
            self.click_cpu_ms: list[float] = []
            self.region_cpu_ms: list[float] = []
            self.load_ms: list[float] = []
            self.load_cpu_ms: list[float] = []
            self._load_t0 = self._load_cpu0 = time.perf_counter()
            load = self.controller.load  # the panels call the controller's load: time it there

            def timed_load(view, key: str, **kw) -> None:
                self._load_t0, self._load_cpu0 = time.perf_counter(), time.thread_time()
                load(view, key, **kw)

            self.controller.load = timed_load

        def _on_click(self, event) -> None:
            self._time_click(super()._on_click, event)

        def _on_erase_click(self, event) -> None:
            self._time_click(super()._on_erase_click, event)

        def _time_click(self, handler, event) -> None:
            view = self._view_of(event)
            version = view.session.version if view and view.session else -1
            t, cpu = time.perf_counter(), time.thread_time()
            handler(event)
            self.click_ms.append(1000 * (time.perf_counter() - t))
            self.click_cpu_ms.append(1000 * (time.thread_time() - cpu))
            if view is not None and view.tool == "region":
                self.region_cpu_ms.append(self.click_cpu_ms[-1])
            self.click_changed.append(bool(view and view.session and view.session.version != version))

        def _frame_camera(self, view) -> None:  # the scan has been queued when load frames the camera
            self.load_ms.append(1000 * (time.perf_counter() - self._load_t0))
            self.load_cpu_ms.append(1000 * (time.thread_time() - self._load_cpu0))
            super()._frame_camera(view)

    return TimedStudio
