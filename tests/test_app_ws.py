"""The app over its websocket, as a browser drives it: every command, on a small demo project."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from app.picking import pick_ray
from app.server import Studio
from pipeline.demo import write_demo_project
from app.viser_client import ViserClient

POINTS = 3000


@pytest.fixture(scope="module")
def demo_template(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demo")
    write_demo_project(folder, points=POINTS)
    return folder


@pytest.fixture
def studio(demo_template, tmp_path):
    folder = tmp_path / "project"
    shutil.copytree(demo_template, folder)
    app = Studio(folder, port=0, detector="simulated", start_worker=False).start()
    yield app
    app.stop()


def connect(studio: Studio) -> ViserClient:
    client = ViserClient(studio.port)
    client.camera((1.2, 0.8, 1.7), (0, 0, 0))
    ready(client)
    return client


def ready(client: ViserClient) -> None:
    client.wait(lambda: re.search(r"\d+ superpoints", client.texts()), 60, "the scan's session")


def session_of(studio: Studio, client: ViserClient):
    key = client.value("Scan").rsplit(" (", 1)[0]
    return studio.registry.get(key)


def front_point(client: ViserClient, studio: Studio, xy=(0.0, 0.0)) -> tuple[int, np.ndarray, np.ndarray]:
    """A ray along -z through (x, y) and the point the server's picker will take for it."""
    origin, direction = np.array([xy[0], xy[1], 3.0]), np.array([0.0, 0.0, -1.0])
    view = next(iter(studio.views.values()))
    point = pick_ray(view.info.scan.xyz, origin, direction, view.info.point_size)
    assert point is not None
    return point, origin, direction


def changed(client: ViserClient, before: np.ndarray) -> bool:
    now = client.colors()
    return now.shape != before.shape or not np.array_equal(now, before)


def test_load_shows_the_scan_centered_and_colored_by_its_labels(studio):
    c = connect(studio)
    pts = c.points()
    assert pts.shape == (POINTS, 3)
    assert np.abs(pts.mean(axis=0)).max() < 0.05 and np.linalg.norm(pts, axis=1).max() <= 1.01
    assert 0 < c.scene["/scan"]["point_size"] < 0.05
    colors = c.colors()
    assert len(np.unique(colors, axis=0)) >= 4  # part colors, not one flat color
    assert "arm" in c.texts() and "wheel" in c.texts()  # the legend
    assert c.props("Active part")["options"][0] == "1 arm"
    # Load another scan through the dropdown.
    kettle = next(o for o in c.props("Scan")["options"] if o.startswith("Kettle_0"))
    c.set_value("Scan", kettle)
    c.click_button("Load scan")
    c.wait(lambda: "Kettle_0.npz" in c.texts() and re.search(r"\d+ superpoints", c.texts()), 60, "the kettle")
    c.wait(lambda: "spout" in c.texts(), 10, "the kettle legend")
    assert c.value("Category") == "Kettle"
    # every part of the kettle in one color: not the previous scan's colors on the kettle's points
    sem = studio.info("Kettle_0.npz").scan.sem
    c.wait(lambda: len(c.colors()) == len(sem), 10, "the kettle's colors")
    colors = c.colors()
    assert all(len(np.unique(colors[sem == j], axis=0)) == 1 for j in np.unique(sem))
    c.close()


def test_parts_text_and_category_suggestions_are_remembered(studio):
    c = connect(studio)
    c.set_value("Category", "Faucet")
    c.wait(lambda: c.value("Parts") == ", ".join(json.loads(_meta_text())["Faucet"]), 10, "suggested parts")
    c.set_value("Category", "Chair")
    c.wait(lambda: c.value("Parts").startswith("arm"), 10, "the chair's parts suggested again")
    c.set_value("Parts", "back, seat, leg, arm, wheel, headrest")
    c.click_button("Set parts")
    c.wait(lambda: "headrest" in c.texts(), 10, "the new legend")
    assert json.loads((studio.project.folder / "project.json").read_text())["categories"]["Chair"][-1] == "headrest"
    s = session_of(studio, c)
    assert s.parts[0] == "back" and (s.sem >= 0).any()  # labels followed their names
    assert c.props("Active part")["options"][5] == "6 headrest"
    c.close()


def test_click_assigns_ctrl_click_erases_undo_redo(studio):
    c = connect(studio)
    s = session_of(studio, c)
    point, origin, direction = front_point(c, studio)
    sp = s.superpoint_at(point)
    members = s.points_of([sp])
    c.set_value("Active part", "4 seat")
    c.wait(lambda: "font-weight:700" in c.texts() and "4. seat" in c.texts(), 5, "active part")
    before = c.colors()
    c.set_value("Active part", "5 wheel")
    c.wait(lambda: studio.views and next(iter(studio.views.values())).active_part == 4, 5, "active part set")
    c.click_scene(origin, direction)
    c.wait(lambda: (s.sem[members] == 4).all(), 10, "assignment")
    c.wait(lambda: changed(c, before), 10, "recolor")
    assert not c.props("Undo")["disabled"]
    after_assign = c.colors()
    c.click_scene(origin, direction, modifier="cmd/ctrl")
    c.wait(lambda: (s.sem[members] == -1).all(), 10, "erase")
    c.click_button("Undo")
    c.wait(lambda: (s.sem[members] == 4).all(), 10, "undo of the erase")
    c.click_button("Undo")
    c.wait(lambda: np.array_equal(c.colors(), before), 10, "undo of the assignment")
    c.click_button("Redo")
    c.wait(lambda: np.array_equal(c.colors(), after_assign), 10, "redo")
    c.close()


def test_hotkeys_choose_the_active_part(studio):
    c = connect(studio)
    c.trigger_command("Active part 3")
    c.wait(lambda: next(iter(studio.views.values())).active_part == 2, 5, "hotkey 3")
    c.close()


def test_shift_rectangle_assigns_every_visible_superpoint_inside(studio):
    c = connect(studio)
    s = session_of(studio, c)
    c.set_value("Active part", "2 back")
    c.camera((0.0, 0.0, 2.5), (0.0, 0.0, 0.0))
    c.wait(lambda: np.allclose(next(iter(studio.views.values())).client.camera.position, (0, 0, 2.5)), 5, "camera")
    before = (s.sem == 1).sum()
    c.rect_select((0.3, 0.3), (0.7, 0.7))
    c.wait(lambda: (s.sem == 1).sum() > before + 100, 10, "rectangle assignment")
    # Every superpoint touched is wholly assigned; points behind (z < front) of the middle stay as they were.
    assigned = np.unique(s.superpoints.labels[s.sem == 1])
    assert (s.sem[s.points_of(assigned)] == 1).all()
    c.close()


def test_merge_and_split_instances(studio):
    c = connect(studio)
    s = session_of(studio, c)
    instances = s.instances()
    legs = [i for i, part in instances.items() if s.parts[part] == "leg"]
    assert len(legs) >= 2
    xyz = s.scan.xyz
    origins = []
    for inst in legs[:2]:
        p = xyz[s.ins == inst]
        target = p[np.argmax(p[:, 2])]
        origins.append((target + [0, 0, 0.01], np.array([0, 0, -1.0])))
    c.set_value("Tool", "merge")
    c.wait(lambda: next(iter(studio.views.values())).tool == "merge", 5, "merge tool")
    picked = [s.instance_at(pick_ray(xyz, o, d, next(iter(studio.views.values())).info.point_size)) for o, d in origins]
    assert len(set(picked)) == 2 and all(i >= 0 for i in picked)
    for o, d in origins:
        c.click_scene(o, d)
    c.wait(lambda: (s.ins == picked[1]).sum() == 0, 10, "merge")
    merged = picked[0]
    c.set_value("Tool", "split")
    c.wait(lambda: next(iter(studio.views.values())).tool == "split", 5, "split tool")
    c.click_scene(*origins[0])
    c.wait(lambda: len(np.unique(s.ins[np.isin(s.ins, [merged]) | (s.ins > max(instances))])) >= 2, 10, "split")
    c.close()


def test_granularity_recuts_and_keeps_labels(studio):
    c = connect(studio)
    s = session_of(studio, c)
    count, labeled = s.superpoints.count, (s.sem >= 0).mean()
    c.set_value("Granularity", 0.01)
    c.wait(lambda: s.superpoints.count != count, 60, "the re-cut")
    assert s.superpoints.count > count
    assert abs((s.sem >= 0).mean() - labeled) < 0.1
    c.click_button("Undo")
    c.wait(lambda: s.superpoints.count == count, 10, "undo of the re-cut")
    c.close()


def test_color_modes_and_hide_isolate(studio):
    c = connect(studio)
    part = c.colors()
    c.set_value("Color by", "rgb")
    c.wait(lambda: changed(c, part), 5, "rgb colors")
    c.set_value("Color by", "superpoint")
    c.wait(lambda: len(np.unique(c.colors(), axis=0)) > 20, 5, "superpoint colors")
    s = session_of(studio, c)
    seat = (s.sem == s.parts.index("seat")).sum()
    c.set_value("Part", "seat")
    c.click_button("Isolate part")
    c.wait(lambda: len(c.points()) == seat, 5, "isolate")
    c.click_button("Show all")
    c.wait(lambda: len(c.points()) == POINTS, 5, "show all")
    c.click_button("Hide part")
    c.wait(lambda: len(c.points()) == POINTS - seat, 5, "hide")
    c.close()


def test_propose_push_and_export(studio):
    c = connect(studio)
    s = session_of(studio, c)
    s.erase(np.arange(s.superpoints.count))
    assert (s.sem == -1).all()
    c.click_button("Propose")
    c.wait(lambda: "Proposed" in c.texts(), 120, "the proposal")
    assert (s.sem >= 0).mean() > 0.5
    assert "simulated" in c.texts()
    c.click_button("Push to store")
    c.wait(lambda: any(n.get("title") == "Pushed" for n in c.notifications), 20, "the push")
    shapes = studio._store().shapes()
    assert len(shapes) == 1 and shapes[0].category == "Chair" and shapes[0].source == "Chair_0.npz"
    c.wait(lambda: "Chair 1" in c.texts(), 10, "store status")
    assert any("(pushed)" in o for o in c.props("Scan")["options"])
    c.click_button("Export this scan")
    c.wait(lambda: "Wrote" in c.texts(), 60, "the export")
    out = studio.project.folder / "exports"
    names = {p.name for p in out.iterdir()}
    assert {"Chair_0_label.npy", "Chair_0.ply", "Chair_0_labels.json", "Chair_0_boxes.json"} <= names
    label = np.load(out / "Chair_0_label.npy", allow_pickle=True).item()
    assert (label["semantic_seg"] == s.segmentation().sem).all()
    c.close()


def test_bad_upload_notifies_and_changes_nothing(studio):
    c = connect(studio)
    before_scans = sorted(p.name for p in studio.project.scans_dir.iterdir())
    points = c.points()
    c.upload("Upload scan", "junk.ply", b"\x00\x01 not a ply at all" * 50)
    c.wait(lambda: any(n.get("title") == "Cannot do that" and "junk.ply" in n.get("body", "") for n in c.notifications), 10, "error")
    studio.upload_limit = 1000
    c.upload("Upload scan", "big.xyz", b"0 0 0\n" * 400)
    c.wait(lambda: any("limit" in n.get("body", "") for n in c.notifications), 10, "size error")
    assert sorted(p.name for p in studio.project.scans_dir.iterdir()) == before_scans
    assert np.array_equal(c.points(), points)
    c.close()


def test_good_upload_is_added_and_loaded(studio):
    c = connect(studio)
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 3))
    text = "\n".join(" ".join(f"{v:.5f}" for v in row) for row in xyz).encode()
    c.upload("Upload scan", "blob.xyz", text)
    c.wait(lambda: "blob.xyz" in c.texts() and re.search(r"\d+ superpoints", c.texts()), 60, "the uploaded scan")
    assert (studio.project.scans_dir / "blob.xyz").exists() and len(c.points()) == 500
    c.close()


def test_two_tabs_share_one_session(studio):
    a, b = connect(studio), connect(studio)
    s = session_of(studio, a)
    point, origin, direction = front_point(a, studio)
    before_b = b.colors()
    a.click_scene(origin, direction, modifier="cmd/ctrl")
    b.wait(lambda: changed(b, before_b), 10, "the other tab's recolor")
    assert (s.sem[s.points_of([s.superpoint_at(point)])] == -1).all()
    a.close()
    b.close()


def test_review_colors_errors_and_lists_ious(studio, tmp_path):
    c = connect(studio)
    scan = session_of(studio, c).scan
    pred = scan.sem.copy()
    legs = pred == scan.parts.index("leg")
    pred[legs] = scan.parts.index("seat")
    np.save(tmp_path / "pred.npy", pred)
    c.set_value("Prediction file", str(tmp_path / "pred.npy"))
    c.click_button("Review against ground truth")
    c.wait(lambda: "| leg | 0.000 |" in c.texts(), 10, "the IoU table")
    colors = c.colors()
    assert len(np.unique(colors[legs], axis=0)) == 1 and not np.array_equal(colors[legs][0], colors[~legs][0])
    c.click_button("Jump to worst part")
    c.wait(lambda: len(c.points()) == legs.sum(), 10, "the worst part isolated")
    c.close()


def test_edits_survive_a_server_restart(demo_template, tmp_path):
    folder = tmp_path / "project"
    shutil.copytree(demo_template, folder)
    app = Studio(folder, port=0, start_worker=False).start()
    c = connect(app)
    s = session_of(app, c)
    s.erase(np.arange(s.superpoints.count))
    c.close()
    app.stop()
    again = Studio(folder, port=0, start_worker=False).start()
    try:
        c = connect(again)
        assert (session_of(again, c).sem == -1).all()
        assert "(edited)" in c.value("Scan")
        c.close()
    finally:
        again.stop()


def _meta_text() -> str:
    from pathlib import Path

    return (Path(__file__).resolve().parents[1] / "pipeline" / "data" / "partnete_meta.json").read_text()


class _Evil:
    """Unpickling this runs code: it would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def test_review_of_a_pickled_object_file_runs_nothing(studio, tmp_path):
    c = connect(studio)
    marker = tmp_path / "ran.txt"
    evil = np.empty(1, dtype=object)
    evil[0] = _Evil(marker)
    np.save(tmp_path / "evil.npy", evil, allow_pickle=True)
    c.set_value("Prediction file", str(tmp_path / "evil.npy"))
    c.click_button("Review against ground truth")
    c.wait(lambda: any(n.get("title") == "Cannot do that" and "evil.npy" in n.get("body", "") for n in c.notifications), 10, "error")
    assert not marker.exists()
    c.close()
