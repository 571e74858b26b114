"""In real headless Chromium: with one leg of a demo chair labeled and active, the Edit panel's
"Label copies" labels its other legs in one undo step and says how many it found. The screenshot
lands in the test's tmp folder (look at it)."""

from __future__ import annotations

import numpy as np
import pytest
from test_browser import CHROMIUM, RENDER_WAIT_MS, studio_page, unlabeled_chair_project, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium is not installed (apt install chromium)")]


def test_label_copies_labels_the_other_legs(tmp_path):
    truth, shots = unlabeled_chair_project(tmp_path)
    leg_part = truth.parts.index("leg")
    legs = [g for g in np.unique(truth.ins[truth.sem == leg_part])]
    with studio_page(tmp_path / "demo") as (studio, page):
        wait_until(lambda: any(v.session is not None for v in studio.views.values()), 120, "the scan")
        view = next(v for v in studio.views.values() if v.session is not None)
        one = np.flatnonzero((truth.sem == leg_part) & (truth.ins == legs[0]))
        session = view.session
        session._apply("assign", one, np.full(len(one), leg_part, np.int32), np.zeros(len(one), np.int32))  # one leg labeled
        view.active_part, view.active_instance = leg_part, 0
        view.emit("active")
        version = session.version
        page.get_by_role("button", name="Label copies").click()
        wait_until(lambda: session.version > version, 30, "Label copies")
        assert session.version == version + 1  # one undo step
        page.get_by_text("Label copies found", exact=False).first.wait_for(timeout=10000)
        found = [g for g in legs[1:] if (session.sem[(truth.sem == leg_part) & (truth.ins == g)] == leg_part).mean() > 0.8]
        assert len(found) >= 2, f"legs labeled by Label copies: {len(found)} of {len(legs) - 1}"
        page.wait_for_timeout(RENDER_WAIT_MS)
        page.screenshot(path=shots / "label_copies.png")
