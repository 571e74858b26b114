"""What a newcomer meets, in real headless Chromium: the first screen, a load, a review left
again, a z-up scan turned upright, and a download caught as a browser download. After each
step the scan must lie inside the canvas the control panel leaves free: checked from the
camera the browser reported (server side) and from the screenshot's colored pixels.
Screenshots land in the test's tmp folder and in $PARTSLIP_SHOTS when set (look at them)."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from test_browser import CHROMIUM, studio_page, wait_until

from app.camera import PANEL_PAD_PX, PANEL_PX, projected_extent
from pipeline.demo import generate, npz_bytes, write_demo_project

WIDTH, HEIGHT = 1400, 900
FREE_RIGHT = WIDTH - PANEL_PX - 2 * PANEL_PAD_PX  # the canvas left of the floating panel
MASKS = [(0, 0, 330, 170), (0, HEIGHT - 80, 80, HEIGHT)]  # the WebGL notice (top left), the axes gizmo

pytestmark = [pytest.mark.browser, pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt install chromium)")]


def colored(png: bytes) -> np.ndarray:
    """(H, W) mask of saturated pixels (part colors) in the free canvas; panel and overlays masked."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
    mask = (img.max(axis=2) - img.min(axis=2)) > 60
    mask[:, FREE_RIGHT:] = False
    for x0, y0, x1, y1 in MASKS:
        mask[y0:y1, x0:x1] = False
    return mask


def settled_shot(page, path: Path, shots: list[Path], timeout: float = 60) -> np.ndarray:
    """Screenshot once two frames in a row are the same and show the scan; returns its mask."""
    deadline, last = time.monotonic() + timeout, None
    while True:
        png = page.screenshot()
        mask = colored(png)
        if (last is not None and png == last and mask.sum() > 2000) or time.monotonic() > deadline:
            break
        last = png
        page.wait_for_timeout(1500)
    path.write_bytes(png)
    shots.append(path)
    return mask


def assert_inside(view, mask: np.ndarray, what: str) -> None:
    assert view.css == (WIDTH, HEIGHT), "the page told its CSS size"
    lo, hi = projected_extent(view.client.camera, view.info.scan.xyz[view.shown], view.css)  # CSS pixels
    assert lo[0] >= 0 and lo[1] >= 0 and hi[0] <= FREE_RIGHT and hi[1] <= HEIGHT, f"{what}: projected {lo}..{hi}"
    ys, xs = np.nonzero(mask)
    assert len(xs) > 2000, f"{what}: the scan is not drawn"
    margin = 4  # nothing touches the free canvas's edges: the scan is not cut off
    assert xs.min() > margin and ys.min() > margin and xs.max() < FREE_RIGHT - margin and ys.max() < HEIGHT - margin, what
    assert (ys.max() - ys.min()) > 0.5 * HEIGHT, f"{what}: the scan is a speck"


def choose(page, current: str, option: str) -> None:
    """Pick `option` in the viser dropdown whose input shows `current`."""
    page.locator(f'input[value="{current}"]').first.click()
    page.get_by_role("option", name=option, exact=True).click()


def test_first_screen_load_review_up_axis_and_download(tmp_path):
    from pipeline.formats import read_label_npy
    from pipeline.orientation import up_rotation

    write_demo_project(tmp_path / "demo", points=8000)
    chair = generate("Chair", seed=5, points=8000)  # a z-up scanner's chair: (x, y, z) y-up is (x, -z, y)
    zup = tmp_path / "demo" / "scans" / "zup_chair.npz"
    zup.write_bytes(npz_bytes(xyz=(chair.xyz.astype(np.float64) @ up_rotation("z")).astype(np.float32), rgb=chair.rgb,
                              normal=chair.normal, sem=chair.sem, ins=chair.ins))
    zup.with_suffix(".json").write_text(json.dumps({"category": "Chair", "parts": list(chair.parts)}))
    out = tmp_path / "screenshots"
    out.mkdir()
    shots: list[Path] = []
    try:
        with studio_page(tmp_path / "demo", WIDTH, HEIGHT, accept_downloads=True) as (studio, page):
            view = next(iter(studio.views.values()))
            assert_inside(view, settled_shot(page, out / "1_first_open.png", shots), "first open")

            # Typed part names apply on Enter; the key F fits the view again.
            parts = page.locator('input[value="arm, back, leg, seat, wheel"]').first
            parts.fill("seat, back, leg, arm, wheel")
            page.keyboard.press("Enter")  # the input keeps the focus
            wait_until(lambda: view.session.parts == ("seat", "back", "leg", "arm", "wheel"), 20, "the parts applied by Enter")
            fitted = view.client.camera.position.copy()
            view.client.camera.position = fitted * 0.3  # too close, as a user's zoom leaves it
            wait_until(lambda: np.allclose(view.client.camera.position, fitted * 0.3, atol=1e-3), 10, "the zoom")
            page.evaluate("document.activeElement && document.activeElement.blur()")  # hotkeys wait while typing
            page.keyboard.press("f")
            wait_until(lambda: np.allclose(view.client.camera.position, fitted, atol=1e-3), 10, "the F key's fit")

            choose(page, view.gui["scan"].value, "Table_0.npz (new)")
            page.get_by_role("button", name="Load scan", exact=True).click()
            wait_until(lambda: view.key == "Table_0.npz" and view.session is not None, 60, "the table")
            page.get_by_text("Table_0.npz", exact=False).first.wait_for(timeout=30000)
            assert_inside(view, settled_shot(page, out / "2_after_load.png", shots), "after a load")

            before = view.client.camera.position.copy()
            page.get_by_text("Review", exact=True).first.click()  # open the folder
            page.get_by_role("button", name="Review against ground truth", exact=True).click()
            page.get_by_text("Reviewing", exact=False).first.wait_for(timeout=20000)
            page.get_by_role("button", name="Jump to worst part", exact=True).click()
            wait_until(lambda: len(view.shown) < view.info.scan.n, 10, "the worst part isolated")
            settled_shot(page, out / "3_review_worst_part.png", shots)
            page.get_by_role("button", name="Leave review", exact=True).click()
            wait_until(lambda: view.review is None and len(view.shown) == view.info.scan.n, 10, "the review left")
            wait_until(lambda: np.allclose(view.client.camera.position, before, atol=1e-3), 10, "the camera back")
            assert_inside(view, settled_shot(page, out / "4_after_leaving_review.png", shots), "after leaving review")

            choose(page, view.gui["scan"].value, "zup_chair.npz (new)")
            page.get_by_role("button", name="Load scan", exact=True).click()
            wait_until(lambda: view.key == "zup_chair.npz" and view.session is not None, 60, "the z-up chair")
            settled_shot(page, out / "5_zup_chair_lying.png", shots)
            choose(page, "y", "z")
            wait_until(lambda: np.allclose(view.info.scan.rotation, up_rotation("z")), 10, "the turn")
            assert_inside(view, settled_shot(page, out / "6_zup_chair_upright.png", shots), "after the up-axis change")

            page.get_by_text("Export", exact=True).first.click()  # open the folder
            with page.expect_download(timeout=30000) as caught:
                page.get_by_role("button", name="Download this scan", exact=True).click()
            download = caught.value
            assert download.suggested_filename == "zup_chair_label.npy"
            saved = tmp_path / download.suggested_filename
            download.save_as(saved)
            assert (read_label_npy(saved)["semantic_seg"] == view.session.segmentation().sem).all()
            page.get_by_text("Sent", exact=False).first.wait_for(timeout=10000)
            settled_shot(page, out / "7_downloaded.png", shots)
    finally:
        extra = os.environ.get("PARTSLIP_SHOTS")
        if extra:
            Path(extra).mkdir(parents=True, exist_ok=True)
            for shot in shots:
                shutil.copy(shot, Path(extra) / shot.name)
        print(f"screenshots: {out}")
