"""`partslip bench app`: server-side click-to-recolor and load latency on a large scan.

Runs the real app on a temporary project holding one demo chair of --points points, connects the
test websocket client, and times (a) a click message from entering the server's handler to the
recolor being queued for sending, (b) a load request to the point cloud being queued, plus the
client-observed round trips of both (which add serialization, socket and decode time).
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
    parser.add_argument("--json", dest="json_path", default=None, help="write {points, click_to_recolor_ms, load_ms}")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.atomic import atomic_write_bytes
    from pipeline.demo import generate, npz_bytes

    from app.viser_client import ViserClient

    TimedStudio = _timed_studio()

    clicks = max(args.clicks, 20)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "bench"
        t0 = time.perf_counter()
        scan = generate("Chair", seed=0, points=args.points)
        path = folder / "scans" / "chair.npz"
        atomic_write_bytes(path, npz_bytes(xyz=scan.xyz, rgb=scan.rgb, normal=scan.normal, sem=scan.sem, ins=scan.ins))
        atomic_write_bytes(path.with_suffix(".json"), json.dumps({"category": "Chair", "parts": list(scan.parts)}).encode())
        print(f"made a {scan.n:,}-point chair in {time.perf_counter() - t0:.1f} s")

        studio = TimedStudio(folder, port=0, start_worker=False).start()
        try:
            client = ViserClient(studio.port)
            client.camera((1.2, 0.8, 1.7), (0, 0, 0))
            t0 = time.perf_counter()
            client.wait(lambda: re.search(r"\d+ superpoints", client.texts()), 600, "the session (superpoints)")
            print(f"superpoints for the first load: {time.perf_counter() - t0:.1f} s (once per scan, after the scan is shown)")
            view = next(iter(studio.views.values()))
            client.set_value("Color by", "instance")  # every edit then changes colors (a new instance id)
            client.wait(lambda: view.mode == "instance", 30, "instance colors")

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

            load_ms, load_rt = [], []
            for _ in range(args.loads):
                with studio._lock:
                    studio._infos.clear()  # a cold load: read the file again
                with client._cond:
                    client.scene.pop("/scan", None)  # wait for the new cloud, not the old one
                t = time.perf_counter()
                client.set_value("Scan", client.props("Scan")["options"][0])
                client.click_button("Load scan")
                client.wait(lambda: len(studio.load_ms) > len(load_ms), 60, "the load")
                load_ms.append(studio.load_ms[-1])
                client.wait(lambda: "/scan" in client.scene and len(client.points()) == scan.n, 60, "the scan")
                load_rt.append(1000 * (time.perf_counter() - t))
            client.close()
        finally:
            studio.stop()

    result = {
        "points": int(scan.n),
        "click_to_recolor_ms": round(statistics.median(timed), 2),
        "load_ms": round(statistics.median(load_ms), 1),
    }
    print(f"points                      {scan.n:,}")
    print(f"click -> recolor queued     median {result['click_to_recolor_ms']:.1f} ms over {len(timed)} clicks (target <= 30)")
    print(f"click round trip (client)   median {statistics.median(round_trips):.1f} ms")
    print(f"load -> scan queued         median {result['load_ms']:.0f} ms over {len(load_ms)} cold loads (target <= 1000)")
    print(f"load round trip (client)    median {statistics.median(load_rt):.0f} ms")
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def _timed_studio():
    from app.server import Studio

    class TimedStudio(Studio):
        """The app with timers around the click handler and the scan-sending half of load."""

        def __init__(self, *a, **kw) -> None:
            super().__init__(*a, **kw)
            self.click_ms: list[float] = []
            self.click_changed: list[bool] = []
            self.load_ms: list[float] = []
            self._load_t0 = time.perf_counter()
            load = self.controller.load  # the panels call the controller's load: time it there

            def timed_load(view, key: str) -> None:
                self._load_t0 = time.perf_counter()
                load(view, key)

            self.controller.load = timed_load

        def _on_click(self, event) -> None:
            self._time_click(super()._on_click, event)

        def _on_erase_click(self, event) -> None:
            self._time_click(super()._on_erase_click, event)

        def _time_click(self, handler, event) -> None:
            view = self._view_of(event)
            version = view.session.version if view and view.session else -1
            t = time.perf_counter()
            handler(event)
            self.click_ms.append(1000 * (time.perf_counter() - t))
            self.click_changed.append(bool(view and view.session and view.session.version != version))

        def _frame_camera(self, view) -> None:  # the scan has been queued when load frames the camera
            self.load_ms.append(1000 * (time.perf_counter() - self._load_t0))
            super()._frame_camera(view)

    return TimedStudio
