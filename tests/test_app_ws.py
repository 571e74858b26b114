"""The app over its websocket, as a browser drives it: every command, on a small demo project."""

from __future__ import annotations

import json
import re
import shutil
import tempfile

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


def paint_a_new_instance(c: ViserClient, studio: Studio, s, view, what: str) -> None:
    """With the paint tool, one click on the front point as a new instance; wait until the session changed."""
    c.set_value("Tool", "paint")
    c.wait(lambda: view.tool == "paint", 5, "paint tool")
    c.click_button("New instance")
    _, origin, direction = front_point(c, studio)
    version = s.version
    c.click_scene(origin, direction)
    c.wait(lambda: s.version > version, 10, what)


def part_buttons(client: ViserClient) -> list[str]:
    """Labels of the per-part buttons ("1 arm", ...), top to bottom."""
    with client._cond:
        rows = [c["props"] for c in client.gui.values() if c["type"] == "GuiButtonMessage" and re.match(r"\d+ ", c["props"]["label"])]
    return [p["label"] for p in sorted(rows, key=lambda p: p["order"])]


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
    assert part_buttons(c)[0] == "1 arm"
    # Load another scan through the dropdown.
    kettle = next(o for o in c.props("Scan")["options"] if o.startswith("Kettle_0"))
    c.set_value("Scan", kettle)
    c.click_button("Load scan")
    c.wait(lambda: re.search(r"\*\*Kettle_0\.npz\*\*: [\d,]+ points, \d+ superpoints", c.texts()), 60, "the kettle")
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
    c.wait(lambda: part_buttons(c)[5:] == ["6 headrest"], 5, "the headrest button")
    c.close()


def test_click_assigns_ctrl_click_erases_undo_redo(studio):
    c = connect(studio)
    s = session_of(studio, c)
    point, origin, direction = front_point(c, studio)
    sp = s.superpoint_at(point)
    members = s.points_of([sp])
    c.click_button("4 seat")
    c.wait(lambda: next(iter(studio.views.values())).active_part == 3, 5, "active part")
    before = c.colors()
    c.click_button("5 wheel")
    c.wait(lambda: studio.views and next(iter(studio.views.values())).active_part == 4, 5, "active part set")
    c.set_value("Tool", "paint")  # the plain one-superpoint click (region is the default tool)
    c.wait(lambda: next(iter(studio.views.values())).tool == "paint", 5, "paint tool")
    c.click_scene(origin, direction)
    c.wait(lambda: (s.sem[members] == 4).all(), 10, "assignment")
    c.wait(lambda: changed(c, before), 10, "recolor")
    c.wait(lambda: not c.props("Undo")["disabled"], 5, "undo enabled")  # the panel thread follows the recolor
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
    c.click_button("2 back")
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


def test_remove_tool_unlabels_the_instance_under_the_click(studio):
    c = connect(studio)
    s = session_of(studio, c)
    xyz = s.scan.xyz
    leg = next(i for i, part in s.instances().items() if s.parts[part] == "leg")
    p = xyz[s.ins == leg]
    origin, direction = p[np.argmax(p[:, 2])] + [0, 0, 0.01], np.array([0, 0, -1.0])
    target = s.instance_at(pick_ray(xyz, origin, direction, next(iter(studio.views.values())).info.point_size))
    count = int((s.ins == target).sum())
    assert target >= 0 and count > 0
    c.set_value("Tool", "remove")
    c.wait(lambda: next(iter(studio.views.values())).tool == "remove", 5, "remove tool")
    c.click_scene(origin, direction)
    c.wait(lambda: (s.ins == target).sum() == 0, 10, "remove")
    c.click_button("Undo")
    c.wait(lambda: (s.ins == target).sum() == count, 10, "undo of the remove")
    c.set_value("Tool", "region")
    c.close()


def test_new_instance_makes_the_next_region_click_start_one_over_an_instance_of_the_part(studio):
    c = connect(studio)
    s = session_of(studio, c)
    view = next(iter(studio.views.values()))
    xyz = s.scan.xyz
    leg = next(i for i, part in s.instances().items() if s.parts[part] == "leg")
    p = xyz[s.ins == leg]
    origin, direction = p[np.argmax(p[:, 2])] + [0, 0, 0.01], np.array([0, 0, -1.0])
    target = pick_ray(xyz, origin, direction, view.info.point_size)
    leg = int(s.ins[target])
    c.click_button("3 leg")
    c.wait(lambda: view.active_part == 2, 5, "active part leg")
    c.set_value("Tool", "region")
    c.wait(lambda: view.tool == "region", 5, "region tool")
    c.click_button("New instance")
    c.wait(lambda: view.fresh, 5, "new instance pressed")
    version = s.version
    c.click_scene(origin, direction)
    c.wait(lambda: s.version > version and not view.fresh, 20, "the region click")
    assert view.active_instance != leg and s.ins[target] == view.active_instance  # a new instance, not the leg's
    c.click_button("Undo")
    c.wait(lambda: s.ins[target] == leg, 10, "undo")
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
    assert f"Wrote {len(names)} files" in c.texts()  # every file, the view images too
    c.wait(lambda: any(n.get("title") == "Exported" and n.get("body", "").startswith(f"{len(names)} files") for n in c.notifications),
           5, "the export's notification (seen wherever the panel is scrolled)")
    assert {"Chair_0_label.npy", "Chair_0.ply", "Chair_0_labels.json", "Chair_0_boxes.json"} <= names
    label = np.load(out / "Chair_0_label.npy", allow_pickle=True).item()
    assert (label["semantic_seg"] == s.segmentation().sem).all()
    c.close()


def test_a_failed_propose_says_it_stopped_and_keeps_the_labels(studio, monkeypatch):
    """A detector error mid-Propose: the panel no longer shows the stage it stopped in, the
    notification gives the one line, and the session's labels are untouched."""
    from pipeline.errors import DetectorError

    def refuse():
        raise DetectorError("the detector refused: label this scan and push it")

    c = connect(studio)
    s = session_of(studio, c)
    before = s.sem.copy()
    monkeypatch.setattr(studio.controller, "detector", refuse)
    c.click_button("Propose")
    c.wait(lambda: any(n.get("title") == "Cannot do that" and "refused" in n.get("body", "") for n in c.notifications), 30, "error")
    c.wait(lambda: "Propose stopped: the detector refused" in c.texts(), 10, "the panel's line")
    assert "detecting and lifting" not in c.texts() and "rendering views" not in c.texts()
    assert np.array_equal(s.sem, before)
    c.close()


def test_bad_upload_notifies_and_changes_nothing(studio):
    c = connect(studio)
    before_scans = sorted(p.name for p in studio.project.scans_dir.iterdir())
    points = c.points()
    c.upload("Upload scan", "junk.ply", b"\x00\x01 not a ply at all" * 50)
    c.wait(lambda: any(n.get("title") == "Cannot do that" and "junk.ply" in n.get("body", "") for n in c.notifications), 10, "error")
    body = next(n["body"] for n in c.notifications if "junk.ply" in n.get("body", ""))
    assert body.startswith("upload junk.ply:") and tempfile.gettempdir() not in body  # the user's name, no temp path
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
    c.wait(lambda: re.search(r"\*\*blob\.xyz\*\*: [\d,]+ points, \d+ superpoints", c.texts()), 60, "the uploaded scan")
    assert (studio.project.scans_dir / "blob.xyz").exists() and len(c.points()) == 500
    c.wait(lambda: c.value("Scan") == "blob.xyz (new)", 5, "the uploaded scan selected in the list")
    c.click_button("Load scan")  # Load now loads what the list shows: the upload, not the previous scan
    c.wait(lambda: next(iter(studio.views.values())).key == "blob.xyz" and len(c.points()) == 500, 10, "blob again")
    c.close()


def test_two_tabs_share_one_session(studio):
    a, b = connect(studio), connect(studio)
    s = session_of(studio, a)
    point, origin, direction = front_point(a, studio)
    before_b = b.colors()
    a.set_value("Tool", "paint")  # Ctrl+click erases one superpoint with the plain tool
    a.wait(lambda: "Tool: paint" in a.texts(), 5, "the paint tool")
    a.click_scene(origin, direction, modifier="cmd/ctrl")
    b.wait(lambda: changed(b, before_b), 10, "the other tab's recolor")
    assert (s.sem[s.points_of([s.superpoint_at(point)])] == -1).all()
    a.set_value("Parts", "back, seat, leg, arm, wheel")
    a.click_button("Set parts")
    b.wait(lambda: part_buttons(b)[:2] == ["1 back", "2 seat"], 10, "the other tab's part buttons")
    a.close()
    b.close()


def test_review_colors_errors_and_lists_ious(studio):
    c = connect(studio)
    view = next(iter(studio.views.values()))
    scan = session_of(studio, c).scan
    pred = scan.sem.copy()
    legs = pred == scan.parts.index("leg")
    pred[legs] = scan.parts.index("seat")
    (studio.project.folder / "predictions").mkdir()
    np.save(studio.project.folder / "predictions" / "pred.npy", pred)
    c.wait(lambda: "predictions/pred.npy" in c.props("Prediction")["options"], 10, "the prediction listed")
    before_colors, before_camera = c.colors(), view.client.camera.position.copy()
    c.set_value("Prediction", "predictions/pred.npy")
    c.click_button("Review against ground truth")
    c.wait(lambda: "| leg | 0.0 |" in c.texts(), 10, "the IoU table")
    colors = c.colors()
    assert len(np.unique(colors[legs], axis=0)) == 1 and not np.array_equal(colors[legs][0], colors[~legs][0])
    c.click_button("Jump to worst part")
    c.wait(lambda: len(c.points()) == legs.sum(), 10, "the worst part isolated")
    c.wait(lambda: not np.allclose(view.client.camera.position, before_camera), 5, "the camera on the worst part")
    on_worst = view.client.camera.position.copy()
    c.click_button("Show all")
    c.wait(lambda: len(c.points()) == POINTS and not np.allclose(view.client.camera.position, on_worst)
           and _inside_free_canvas(view, scan.xyz, 800, 800), 5, "show all refits the whole chair")
    c.click_button("Jump to worst part")
    c.wait(lambda: len(c.points()) == legs.sum(), 10, "the worst part again")
    c.click_button("Leave review")
    c.wait(lambda: len(c.points()) == POINTS and np.array_equal(c.colors(), before_colors), 10, "the coloring back")
    assert np.allclose(view.client.camera.position, before_camera)
    c.wait(lambda: "| leg |" not in c.texts() and c.props("Leave review")["disabled"], 5, "the review panel cleared")
    c.close()


def test_review_of_the_labels_being_edited_and_of_an_upload(studio):
    c = connect(studio)
    s = session_of(studio, c)
    scan = s.scan
    seat = scan.parts.index("seat")
    s.erase(np.unique(s.superpoints.labels[scan.sem == seat]))  # the seat's labels gone from the edit
    c.set_value("Prediction", "(labels being edited)")
    c.click_button("Review against ground truth")
    c.wait(lambda: "| seat | 0.0 |" in c.texts() and "the labels being edited" in c.texts(), 10, "the edited labels' review")
    c.set_value("Color by", "instance")  # a coloring leaves the review
    c.wait(lambda: "| seat |" not in c.texts(), 5, "left by the color choice")
    c.upload("Upload a prediction", "mine.npy", _npy_bytes(scan.sem))
    c.wait(lambda: "| seat | 100.0 |" in c.texts() and "upload mine.npy" in c.texts(), 10, "the upload's review")
    outside = studio.project.folder.parent / "outside.npy"  # a crafted client's value, not an option
    np.save(outside, scan.sem)
    c.set_value("Prediction", "../outside.npy")
    c.click_button("Review against ground truth")
    c.wait(lambda: any(n.get("body", "").startswith("../outside.npy: no such file in the project") for n in c.notifications), 10, "refused")
    c.upload("Upload a prediction", "short.npy", _npy_bytes(scan.sem[:10]))
    c.wait(lambda: any(n.get("body", "").startswith("upload short.npy: 10 labels") for n in c.notifications), 10, "the error")
    assert not any(tempfile.gettempdir() in n.get("body", "") for n in c.notifications)
    c.close()


def _npy_bytes(array) -> bytes:
    import io

    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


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
    buffer = __import__("io").BytesIO()
    np.save(buffer, evil, allow_pickle=True)
    proof = np.empty(1, dtype=object)
    proof[0] = _Evil(tmp_path / "proof.txt")
    np.save(tmp_path / "proof.npy", proof, allow_pickle=True)
    np.load(tmp_path / "proof.npy", allow_pickle=True)  # what Review did before: it runs the code
    assert (tmp_path / "proof.txt").exists()
    c.upload("Upload a prediction", "evil.npy", buffer.getvalue())
    c.wait(lambda: any(n.get("title") == "Cannot do that" and "upload evil.npy" in n.get("body", "") for n in c.notifications), 10, "error")
    (studio.project.folder / "predictions").mkdir()
    (studio.project.folder / "predictions" / "evil.npy").write_bytes(buffer.getvalue())
    c.wait(lambda: "predictions/evil.npy" in c.props("Prediction")["options"], 10, "the file listed")
    c.set_value("Prediction", "predictions/evil.npy")
    c.click_button("Review against ground truth")
    c.wait(lambda: any("predictions/evil.npy" in n.get("body", "") for n in c.notifications), 10, "error")
    assert not marker.exists()
    c.close()


def _inside_free_canvas(view, xyz, width, height) -> bool:
    from app.camera import PANEL_PAD_PX, PANEL_PX, projected_extent

    lo, hi = projected_extent(view.client.camera, xyz)
    right = width if width < 576 else width - PANEL_PX - 2 * PANEL_PAD_PX
    return bool((lo >= 0).all() and hi[0] <= right and hi[1] <= height)


@pytest.mark.parametrize("size", [(1400, 900), (900, 1000), (500, 800)])
def test_load_fits_the_scan_beside_the_panel(studio, size):
    width, height = size
    c = ViserClient(studio.port)
    c.camera((0.1, 0.1, 0.4), (0, 0, 0), width=width, height=height)  # too close: the chair overflows
    ready(c)
    view = next(iter(studio.views.values()))
    xyz = view.info.scan.xyz
    c.wait(lambda: _inside_free_canvas(view, xyz, width, height), 10, "the fitted camera")
    # not a tiny speck either: the sphere takes most of the free canvas's smaller side
    lo, hi = __import__("app.camera", fromlist=["projected_extent"]).projected_extent(view.client.camera, xyz)
    free = width if width < 576 else width - 414
    assert (hi - lo).max() > 0.5 * min(free, height)
    c.close()


def test_fit_view_button_key_and_show_all_reframe(studio):
    c = connect(studio)
    view = next(iter(studio.views.values()))
    xyz = view.info.scan.xyz
    c.camera((0.05, 0.05, 0.3), (0, 0, 0))
    c.wait(lambda: np.allclose(view.client.camera.position, (0.05, 0.05, 0.3)), 5, "the moved camera")
    assert not _inside_free_canvas(view, xyz, 800, 800)
    c.trigger_command("Fit view")  # the F key
    c.wait(lambda: _inside_free_canvas(view, xyz, 800, 800), 5, "fit by key")
    c.camera((0.05, 0.05, 0.3), (0, 0, 0))
    c.wait(lambda: np.allclose(view.client.camera.position, (0.05, 0.05, 0.3)), 5, "the moved camera")
    c.click_button("Fit view")
    c.wait(lambda: _inside_free_canvas(view, xyz, 800, 800), 5, "fit by button")
    s = session_of(studio, c)
    c.set_value("Part", "seat")
    c.click_button("Isolate part")
    c.wait(lambda: len(c.points()) == (s.sem == s.parts.index("seat")).sum(), 5, "isolate")
    c.camera((0.05, 0.05, 0.3), (0, 0, 0))
    c.wait(lambda: np.allclose(view.client.camera.position, (0.05, 0.05, 0.3)), 5, "the moved camera")
    c.click_button("Show all")
    c.wait(lambda: len(c.points()) == POINTS and _inside_free_canvas(view, xyz, 800, 800), 5, "show all refits")
    c.close()


def test_typed_parts_apply_on_enter(studio):
    c = connect(studio)
    s = session_of(studio, c)
    c.set_value("Parts", "seat, back, leg, arm, wheel")
    c.wait(lambda: "Press Enter" in c.texts(), 5, "the pending hint")
    c.submit("Parts")  # Enter, no Set parts
    c.wait(lambda: s.parts == ("seat", "back", "leg", "arm", "wheel"), 10, "the typed parts")
    c.wait(lambda: "Press Enter" not in c.texts() and part_buttons(c)[0] == "1 seat", 5, "applied")
    c.close()


def test_active_part_button_is_highlighted(studio):
    from pipeline import palette

    c = connect(studio)
    c.click_button("4 seat")
    c.wait(lambda: next(iter(studio.views.values())).active_part == 3, 5, "active part")

    def highlighted():
        return [label for label in part_buttons(c) if c.props(label)["color"] != "gray"]

    c.wait(lambda: highlighted() == ["4 seat"], 5, "only the active button highlighted")
    assert tuple(c.props("4 seat")["color"]) == tuple(int(v) for v in palette.part_color(3))
    assert c.props("4 seat")["_icon_html"] and not c.props("1 arm")["_icon_html"]
    c.trigger_command("Active part 2")
    c.wait(lambda: highlighted() == ["2 back"], 5, "the hotkey's part highlighted")
    c.close()


def test_switching_scans_clears_the_previous_scans_lines(studio):
    c = connect(studio)
    c.click_button("Propose")
    c.wait(lambda: "Proposed" in c.texts(), 120, "the proposal")
    c.click_button("Review against ground truth")  # the labels being edited
    c.wait(lambda: "| leg |" in c.texts(), 10, "the IoU table")
    kettle = next(o for o in c.props("Scan")["options"] if o.startswith("Kettle_0"))
    c.set_value("Scan", kettle)
    c.click_button("Load scan")
    c.wait(lambda: re.search(r"\*\*Kettle_0\.npz\*\*: [\d,]+ points, \d+ superpoints", c.texts()), 60, "the kettle")
    assert "Proposed" not in c.texts() and "| leg |" not in c.texts()
    assert c.props("Jump to worst part")["disabled"] and c.props("Leave review")["disabled"]
    view = next(iter(studio.views.values()))
    assert view.mode == "part" and view.review is None  # the kettle in part colors, not review colors
    c.close()


def test_reload_opens_the_scan_the_tab_was_on(studio):
    c = connect(studio)
    kettle = next(o for o in c.props("Scan")["options"] if o.startswith("Kettle_0"))
    c.set_value("Scan", kettle)
    c.click_button("Load scan")
    c.wait(lambda: re.search(r"\*\*Kettle_0\.npz\*\*: [\d,]+ points, \d+ superpoints", c.texts()), 60, "the kettle")
    storage = c.storage
    c.close()
    again = ViserClient(studio.port, storage=storage)  # the same browser, reloaded
    again.camera((1.2, 0.8, 1.7), (0, 0, 0))  # viser connects a tab once it reports its camera
    ready(again)
    assert again.value("Scan").startswith("Kettle_0.npz") and "Kettle_0.npz" in again.texts()
    other = connect(studio)  # another browser starts at the first scan
    assert other.value("Scan").startswith("Chair_0.npz")
    again.close()
    other.close()


def test_a_scan_edited_after_its_push_is_no_longer_pushed(studio):
    c = connect(studio)
    c.click_button("Push to store")
    c.wait(lambda: c.value("Scan") == "Chair_0.npz (pushed)", 20, "pushed")
    point, origin, direction = front_point(c, studio)
    c.click_scene(origin, direction, modifier="cmd/ctrl")
    c.wait(lambda: c.value("Scan") == "Chair_0.npz (edited)", 10, "edited after the push")
    c.click_button("Push to store")
    c.wait(lambda: c.value("Scan") == "Chair_0.npz (pushed)", 20, "pushed again")
    c.close()


def test_pushed_status_survives_a_restart(demo_template, tmp_path):
    folder = tmp_path / "project"
    shutil.copytree(demo_template, folder)
    app = Studio(folder, port=0, detector="simulated", start_worker=False).start()
    c = connect(app)
    s = session_of(app, c)
    s.erase([s.superpoint_at(0)])  # edited, autosaved
    c.click_button("Push to store")
    c.wait(lambda: c.value("Scan") == "Chair_0.npz (pushed)", 20, "pushed")
    c.close()
    app.stop()
    again = Studio(folder, port=0, detector="simulated", start_worker=False).start()
    try:
        c = connect(again)
        assert c.value("Scan") == "Chair_0.npz (pushed)"
        c.close()
    finally:
        again.stop()


def test_download_sends_the_scans_labels_to_the_browser(studio):
    import io
    import zipfile

    from pipeline.formats import read_label_npy

    c = connect(studio)
    s = session_of(studio, c)
    s.erase([s.superpoint_at(0)])  # the working labels, not the file's
    c.click_button("Download this scan")
    c.wait(lambda: "Chair_0_label.npy" in c.downloads, 20, "the label.npy download")
    path = studio.project.folder / "got_label.npy"
    path.write_bytes(c.downloads["Chair_0_label.npy"])
    assert (read_label_npy(path)["semantic_seg"] == s.segmentation().sem).all()
    c.wait(lambda: "Sent **Chair_0_label.npy**" in c.texts(), 5, "the message")
    c.set_value("Format", "ply")
    c.click_button("Download whole project (zip)")
    name = "project_ply.zip"
    c.wait(lambda: name in c.downloads, 60, "the project zip")
    names = zipfile.ZipFile(io.BytesIO(c.downloads[name])).namelist()
    assert sorted(names) == sorted(f"{k.rsplit('.', 1)[0]}.ply" for k in studio.scan_keys())
    c.wait(lambda: f"({len(names)} files inside)" in c.texts(), 5, "the count")
    c.close()


def _write_npz_scan(path, scan, xyz) -> None:
    from pipeline.atomic import atomic_write_bytes
    from pipeline.demo import npz_bytes

    atomic_write_bytes(path, npz_bytes(xyz=xyz.astype(np.float32), rgb=scan.rgb, normal=scan.normal, sem=scan.sem, ins=scan.ins))
    atomic_write_bytes(path.with_suffix(".json"), json.dumps({"category": "Chair", "parts": list(scan.parts)}).encode())


F16 = 2e-3  # viser sends point positions as float16


def test_up_axis_and_quarter_turns(studio, tmp_path):
    from pipeline.demo import generate
    from pipeline.formats import load_scan
    from pipeline.orientation import rotate90, up_rotation
    from pipeline.project import Project

    chair = generate("Chair", seed=3, points=POINTS)
    _write_npz_scan(tmp_path / "upright.npz", chair, chair.xyz)
    upright = load_scan(tmp_path / "upright.npz")
    # The same chair as a z-up scanner writes it: (x, y, z) y-up is (x, -z, y) z-up.
    zup = studio.project.scans_dir / "zup.npz"
    _write_npz_scan(zup, chair, chair.xyz.astype(np.float64) @ up_rotation("z"))
    c = connect(studio)
    view = next(iter(studio.views.values()))
    studio.controller.emit_all("scans")  # the file was copied into scans/ by hand
    c.wait(lambda: any(o.startswith("zup.npz") for o in c.props("Scan")["options"]), 5, "the z-up scan listed")
    c.set_value("Scan", "zup.npz (new)")
    c.click_button("Load scan")
    c.wait(lambda: view.key == "zup.npz" and view.session is not None, 60, "the z-up scan")
    lying = c.points()
    assert not np.allclose(lying, upright.xyz, atol=F16)  # on its side
    c.set_value("Up axis", "z")
    c.wait(lambda: np.allclose(c.points(), upright.xyz, atol=F16), 10, "the same points, in the same order, upright")
    assert np.allclose(Project.open(studio.project.folder).scan_rotation("zup.npz"), up_rotation("z"))
    labels = view.session.sem.copy()
    before = c.points()
    c.set_value("Turn 90°", "Y")  # the Y button of the group
    c.wait(lambda: np.allclose(c.points(), before @ rotate90("y").T, atol=2 * F16), 10, "the quarter turn")
    c.wait(lambda: c.value("Up axis") == "turned", 5, "no single up axis now")
    assert np.array_equal(view.session.sem, labels)  # labels are per point: a turn keeps them
    # exports go back to the file's own coordinates
    assert np.allclose(view.session.labeled_scan().original_xyz(), load_scan(zup).original_xyz(), atol=1e-4)
    c.close()


def test_the_granularity_slider_never_changes_a_label(studio):
    """Labels are per point: a coarser cut only regroups what one click selects (it used to give
    each new superpoint its majority label, so small parts such as the chair's wheels vanished)."""
    c = connect(studio)
    s = session_of(studio, c)
    sem, ins, count = s.sem.copy(), s.ins.copy(), s.superpoints.count
    c.set_value("Granularity", 0.3)  # the coarsest cut the slider allows
    c.wait(lambda: s.superpoints.count < count, 60, "the coarse re-cut")
    assert np.array_equal(s.sem, sem) and np.array_equal(s.ins, ins)
    c.set_value("Granularity", 0.05)
    c.wait(lambda: s.superpoints.count > 0.5 * count and s.reg == 0.05, 60, "the re-cut back")
    assert np.array_equal(s.sem, sem) and np.array_equal(s.ins, ins)
    c.close()


def test_a_slow_granularity_recut_does_not_block_the_tab(studio):
    """The re-cut runs in its own thread (seconds at 2M points): a click during it goes through,
    and the new superpoints come in when the cut is done (issue 14)."""
    import threading

    c = connect(studio)
    s = session_of(studio, c)
    view = next(iter(studio.views.values()))
    started, release, cut = threading.Event(), threading.Event(), s.recut

    def slow(scan, reg):
        started.set()
        release.wait(30)
        return cut(scan, reg)

    s.recut = slow
    try:
        count = s.superpoints.count
        c.set_value("Granularity", 0.2)
        assert started.wait(10), "the re-cut did not start"
        paint_a_new_instance(c, studio, s, view, "the click during the re-cut")
        assert s.superpoints.count == count and s.reg != 0.2  # the cut is still running
        assert c.value("Granularity") == 0.2  # the panel's refresh after the click left the slider alone
    finally:
        release.set()
    c.wait(lambda: s.reg == 0.2 and s.superpoints.count < count, 60, "the re-cut")
    c.close()


def test_a_click_goes_through_while_another_tab_s_scan_prepares(studio, monkeypatch, tmp_path):
    """A large scan's first cut runs its cut pursuit in the cut worker process (it holds the GIL:
    seconds at 2M points, in which the server answered nothing): here the worker is held busy, so
    the second tab's scan stays in its cut while the first tab's click goes through (issue 14)."""
    import subprocess

    from pipeline import apart, superpoints

    here, real = [], superpoints.cut
    monkeypatch.setattr(superpoints, "cut", lambda xyz, *a: here.append(len(xyz)) or real(xyz, *a))
    monkeypatch.setattr(apart, "APART_ABOVE", 1000)  # the demo scans count as large
    c = connect(studio)
    s = session_of(studio, c)
    view = next(iter(studio.views.values()))
    flag = tmp_path / "release"
    busy = apart._worker().submit(subprocess.run, ["sh", "-c", f"until [ -e '{flag}' ]; do sleep 0.05; done"])
    other = ViserClient(studio.port)
    try:
        other.camera((1.2, 0.8, 1.7), (0, 0, 0))
        other.wait(lambda: re.search(r"\d+ superpoints", other.texts()), 60, "the second tab's first scan")
        kettle = next(o for o in other.props("Scan")["options"] if o.startswith("Kettle_0"))
        other.set_value("Scan", kettle)
        other.click_button("Load scan")
        key = kettle.rsplit(" (", 1)[0]
        other.wait(lambda: key in studio._preparations, 30, "the kettle's preparation")
        prep = studio.preparation(key)
        other.wait(lambda: prep.text.startswith("superpoints of"), 30, "the kettle's cut")
        paint_a_new_instance(c, studio, s, view, "the click during the other scan's cut")
        assert not busy.done()
        with pytest.raises(TimeoutError):  # the kettle is still in its cut, behind the busy worker
            prep.superpoints(timeout=0)
    finally:
        flag.touch()
    other.wait(lambda: re.search(r"\*\*Kettle_0\.npz\*\*: [\d,]+ points, \d+ superpoints", other.texts()), 60, "the kettle")
    kettle_n = studio.info(key).scan.n
    assert kettle_n not in here  # its cut pursuit never ran in the server process
    assert np.array_equal(studio.preparation(key).superpoints().labels, superpoints.compute_superpoints(studio.info(key).scan).labels)
    other.close()
    c.close()


def test_next_click_names_the_instance_the_click_really_makes_after_an_undo(studio):
    c = connect(studio)
    s = session_of(studio, c)
    view = next(iter(studio.views.values()))
    point, origin, direction = front_point(c, studio)
    c.click_button("5 wheel")
    c.wait(lambda: view.active_part == 4, 5, "active part")
    c.set_value("Tool", "paint")
    c.wait(lambda: view.tool == "paint", 5, "paint tool")
    c.click_button("New instance")
    c.click_scene(origin, direction)
    c.wait(lambda: view.active_instance is not None and (s.ins == view.active_instance).any(), 10, "the new instance")
    made = view.active_instance
    c.wait(lambda: f"next click: instance {made}" in c.texts(), 10, "the legend naming the instance")
    c.wait(lambda: not c.props("Undo")["disabled"], 5, "undo enabled")
    c.click_button("Undo")
    c.wait(lambda: not (s.ins == made).any(), 10, "the instance undone")
    c.wait(lambda: re.search(r"next click: (new )?instance (\d+)", c.texts()), 10, "the legend after the undo")
    named = int(re.search(r"next click: (?:new )?instance (\d+)", c.texts())[1])
    c.click_scene(origin, direction)  # the legend's number is the id this click gives
    c.wait(lambda: (s.sem[point] == 4) and s.ins[point] >= 0, 10, "the click after the undo")
    assert int(s.ins[point]) == named
    c.close()
