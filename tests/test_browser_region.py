"""In real headless Chromium: one region click (the default tool) on an unlabeled demo chair labels
a whole leg. The screenshots land in the test's tmp folder (look at them)."""

from __future__ import annotations

import numpy as np
import pytest
from test_browser import CHROMIUM, RENDER_WAIT_MS, studio_page, unlabeled_chair_project, wait_until

from app.picking import Camera

pytestmark = [pytest.mark.browser, pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt install chromium)")]


def visible_point_of(xyz: np.ndarray, uv: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> int | None:
    """A point of `mask` near the middle of the view that is the front-most point of its pixel."""
    inside = (uv > 0.2).all(axis=1) & (uv < 0.8).all(axis=1) & (depth > 0)
    for i in np.flatnonzero(mask & inside)[np.argsort(depth[mask & inside])]:
        near = np.flatnonzero((np.abs(uv - uv[i]) < 0.006).all(axis=1) & (depth > 0))
        if mask[near[np.argmin(depth[near])]]:
            return int(i)
    return None


def test_one_region_click_labels_a_whole_leg(tmp_path):
    truth, shots = unlabeled_chair_project(tmp_path)  # Chair_0 without its labels: nothing labeled yet
    with studio_page(tmp_path / "demo") as (studio, page):
        wait_until(lambda: any(v.session is not None and v.session.levels for v in studio.views.values()), 120, "the region levels")
        view = next(v for v in studio.views.values() if v.session is not None)
        assert (view.session.sem == -1).all() and view.tool == "region"
        page.get_by_text("Ctrl+click = take the region", exact=False).first.wait_for(timeout=10000)
        page.get_by_role("button", name="3 leg", exact=True).click()
        wait_until(lambda: view.active_part == 2, 10, "active part leg")
        page.wait_for_timeout(RENDER_WAIT_MS)
        page.screenshot(path=shots / "1_unlabeled.png")

        cam = view.client.camera
        camera = Camera.from_wxyz(cam.position, cam.wxyz, cam.fov, cam.aspect)
        xyz = view.info.scan.xyz
        uv, depth = camera.project(xyz)
        legs = np.unique(truth.ins[truth.sem == truth.parts.index("leg")])
        target, leg = None, None
        for leg in legs:
            target = visible_point_of(xyz, uv, depth, (truth.sem == 2) & (truth.ins == leg))
            if target is not None:
                break
        assert target is not None, "no leg in view"
        box = page.locator("canvas").first.bounding_box()
        version = view.session.version
        page.mouse.click(box["x"] + uv[target, 0] * box["width"], box["y"] + uv[target, 1] * box["height"])
        wait_until(lambda: view.session.version > version, 20, "the region click")
        assert view.session.version == version + 1  # one click, one undo step
        got = view.session.ins == view.session.ins[target]
        whole = (truth.sem == 2) & (truth.ins == leg)
        assert (got & whole).sum() / whole.sum() > 0.95  # the whole leg ...
        assert (got & whole).sum() / got.sum() > 0.8  # ... and little else (its wheel joins it)
        assert (view.session.sem[got] == 2).all()
        page.get_by_text("next click: instance", exact=False).first.wait_for(timeout=10000)
        page.wait_for_timeout(3000)
        page.screenshot(path=shots / "2_region_click.png")
