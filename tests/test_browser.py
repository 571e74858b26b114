"""End to end in real headless Chromium: open the demo project, load a scan, type parts, propose,
click one superpoint, undo, push. Screenshots land in the test's tmp folder (look at them)."""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from typing import Iterator

import numpy as np
import pytest

from app.picking import Camera
from app.server import Studio
from pipeline.atomic import atomic_write_bytes
from pipeline.demo import generate, npz_bytes, write_demo_project

CHROMIUM = shutil.which("chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
RENDER_WAIT_MS = 15000  # SwiftShader needs a while before the first frames of a 20k-point cloud

pytestmark = [pytest.mark.browser, pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt install chromium)")]


def wait_until(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.2)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")


def unlabeled_chair_project(tmp_path):
    """(truth, screenshots folder): the demo project under tmp_path/demo with Chair_0 written again
    without its labels (nothing labeled yet), and the truth scan to judge against."""
    write_demo_project(tmp_path / "demo", points=20000)
    truth = generate("Chair", seed=0, points=20000)
    path = tmp_path / "demo" / "scans" / "Chair_0.npz"
    atomic_write_bytes(path, npz_bytes(xyz=truth.xyz, rgb=truth.rgb, normal=truth.normal))
    atomic_write_bytes(path.with_suffix(".json"), json.dumps({"category": "Chair", "parts": list(truth.parts)}).encode())
    shots = tmp_path / "screenshots"
    shots.mkdir()
    print(f"screenshots: {shots}")
    return truth, shots


@contextlib.contextmanager
def studio_page(folder, width: int = 1400, height: int = 900, **page_options) -> Iterator[tuple[Studio, object]]:
    """(studio, page): a started Studio on the project `folder` (simulated detector, no worker) and
    a headless Chromium page open on it, once the first scan's superpoints show; afterwards the
    browser closes and the studio stops (also when the test fails)."""
    from playwright.sync_api import sync_playwright

    studio = Studio(folder, port=0, detector="simulated", start_worker=False).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            try:
                page = browser.new_page(viewport={"width": width, "height": height}, **page_options)
                page.goto(f"http://127.0.0.1:{studio.port}")
                page.get_by_text("superpoints", exact=False).first.wait_for(timeout=120000)
                yield studio, page
            finally:
                browser.close()
    finally:
        studio.stop()


def test_label_one_scan_in_chromium(tmp_path):
    write_demo_project(tmp_path / "demo", points=20000)
    shots = tmp_path / "screenshots"
    shots.mkdir()
    print(f"screenshots: {shots}")
    with studio_page(tmp_path / "demo") as (studio, page):
        # Load another scan from the list.
        page.locator('input[value="Chair_0.npz (new)"]').first.click()
        page.get_by_role("option", name="Chair_1.npz (new)").click()
        page.get_by_role("button", name="Load scan", exact=True).click()
        page.get_by_text("Chair_1.npz", exact=False).first.wait_for(timeout=30000)
        wait_until(lambda: any(v.key == "Chair_1.npz" and v.session is not None for v in studio.views.values()), 60, "Chair_1")
        view = next(v for v in studio.views.values() if v.key == "Chair_1.npz")
        page.get_by_text(f"{view.session.superpoints.count} superpoints", exact=False).first.wait_for(timeout=30000)
        page.wait_for_timeout(RENDER_WAIT_MS)
        page.screenshot(path=shots / "1_loaded.png")

        # Type the parts (another order) and set them.
        parts = page.locator('input[value="arm, back, leg, seat, wheel"]').first
        parts.fill("seat, back, leg, arm, wheel")
        page.get_by_role("button", name="Set parts", exact=True).click()
        wait_until(lambda: view.session.parts == ("seat", "back", "leg", "arm", "wheel"), 20, "the new parts")
        page.get_by_role("button", name="1 seat", exact=True).wait_for(timeout=20000)

        # Propose.
        page.get_by_role("button", name="Propose", exact=True).click()
        page.get_by_text("Proposed", exact=False).first.wait_for(timeout=180000)
        page.wait_for_timeout(3000)
        page.screenshot(path=shots / "2_proposed.png")

        # Click one superpoint with the paint tool: project the nearest point at the middle of the view to pixels.
        page.get_by_role("button", name="2 back", exact=True).click()
        wait_until(lambda: view.active_part == 1, 10, "active part back")
        page.get_by_role("button", name="paint", exact=True).click()
        wait_until(lambda: view.tool == "paint", 10, "the paint tool")
        cam = view.client.camera
        camera = Camera.from_wxyz(cam.position, cam.wxyz, cam.fov, cam.aspect)
        xyz = view.info.scan.xyz
        uv, depth = camera.project(xyz)
        central = np.flatnonzero((np.abs(uv - [0.45, 0.5]) < 0.08).all(axis=1))
        assert len(central), "the scan is not in the middle of the view"
        target = central[np.argmin(depth[central])]
        box = page.locator("canvas").first.bounding_box()
        before_sem = view.session.sem.copy()
        version = view.session.version
        page.mouse.click(box["x"] + uv[target, 0] * box["width"], box["y"] + uv[target, 1] * box["height"])
        wait_until(lambda: view.session.version > version, 20, "the click's assignment")
        assigned = np.flatnonzero(view.session.sem != before_sem)
        assert len(assigned) and (view.session.sem[assigned] == 1).all()
        assert len(np.unique(view.session.superpoints.labels[assigned])) == 1  # one superpoint
        page.wait_for_timeout(3000)
        page.screenshot(path=shots / "3_clicked.png")

        # Undo.
        page.get_by_role("button", name="Undo", exact=True).click()
        wait_until(lambda: np.array_equal(view.session.sem, before_sem), 20, "undo")

        # Push.
        page.get_by_role("button", name="Push to store", exact=True).click()
        page.get_by_text("is shape", exact=False).first.wait_for(timeout=30000)
        page.get_by_text("Chair 1", exact=False).first.wait_for(timeout=20000)
        page.wait_for_timeout(2000)
        page.screenshot(path=shots / "4_pushed.png")
        shapes = studio._store().shapes()
        assert len(shapes) == 1 and shapes[0].source == "Chair_1.npz"
