"""Scan orientation: files are turned y-up (the glTF/Blender turn for z-up), the turn is kept with
the scan, and every export goes back to the file's own coordinates."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo import generate
from pipeline.errors import ScanError, StoreError
from pipeline.export import export_npz, export_ply
from pipeline.formats import load_scan
from pipeline.orientation import UP_AXES, check_rotation, reorient, rotate90, up_rotation
from pipeline.project import Project

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def chair():
    return generate("Chair", 1, points=2500)


def test_the_z_up_turn_is_gltfs():
    x, y, z = 0.3, -1.2, 2.5
    np.testing.assert_allclose(up_rotation("z") @ [x, y, z], [x, z, -y])
    for up in UP_AXES:
        r = check_rotation(up_rotation(up))
        axis = np.zeros(3)
        axis["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
        np.testing.assert_allclose(r @ axis, [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotate90("x") @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rotate90("z") @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotate90("-y") @ rotate90("y"), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.matrix_power(rotate90("y"), 4), np.eye(3), atol=1e-12)
    with pytest.raises(ScanError):
        check_rotation(np.diag([1.0, 1.0, -1.0]))  # a mirror
    with pytest.raises(ScanError):
        up_rotation("up")


def test_reorient_keeps_labels_order_and_the_files_coordinates(chair):
    turned = reorient(reorient(chair, rotate90("x")), up_rotation("-z"))
    np.testing.assert_array_equal(turned.sem, chair.sem)
    np.testing.assert_allclose(turned.original_xyz(), chair.original_xyz(), atol=1e-4)
    np.testing.assert_allclose(turned.original_normal(), chair.normal, atol=1e-5)
    assert not np.allclose(turned.xyz, chair.xyz, atol=1e-2)
    np.testing.assert_allclose(np.linalg.norm(turned.xyz, axis=1), np.linalg.norm(chair.xyz, axis=1), atol=1e-5)


def _z_up_copy(chair, path: Path) -> np.ndarray:
    """The chair's PLY as a z-up tool would write it: y-up (x, y, z) is stored as (x, -z, y)."""
    to_z_up = up_rotation("z").T
    z_up = reorient(chair, to_z_up)
    baked = z_up.__class__(**{**z_up.__dict__, "rotation": np.eye(3)})  # a file that knows nothing of y-up
    export_ply(baked, path)
    return baked.original_xyz()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "1"})


def test_import_up_z_gives_the_y_up_originals_points_in_order(chair, tmp_path):
    export_ply(chair, tmp_path / "yup.ply")
    z_coords = _z_up_copy(chair, tmp_path / "zup.ply")
    assert _cli("import", str(tmp_path / "yup.ply"), "--out", str(tmp_path / "y.npz")).returncode == 0
    proc = _cli("import", str(tmp_path / "zup.ply"), "--out", str(tmp_path / "z.npz"), "--up", "z")
    assert proc.returncode == 0, proc.stderr
    y, z = load_scan(tmp_path / "y.npz"), load_scan(tmp_path / "z.npz")
    np.testing.assert_allclose(z.xyz, y.xyz, atol=1e-5)
    np.testing.assert_allclose(z.normal, y.normal, atol=1e-5)
    np.testing.assert_array_equal(z.sem, y.sem)
    np.testing.assert_array_equal(z.rgb, y.rgb)
    plain = load_scan(tmp_path / "zup.ply")
    assert not np.allclose(plain.xyz, y.xyz, atol=1e-2)  # without --up it lies on its side

    # Exports go back to the z-up file's own coordinates: PLY, NPZ round trip, and the store.
    export_ply(z, tmp_path / "back.ply")
    np.testing.assert_allclose(load_scan(tmp_path / "back.ply").original_xyz(), z_coords, atol=1e-4)
    np.testing.assert_allclose(z.original_normal(), plain.normal, atol=1e-4)
    export_npz(z, tmp_path / "again.npz")
    again = load_scan(tmp_path / "again.npz")
    np.testing.assert_allclose(again.xyz, y.xyz, atol=1e-5)
    np.testing.assert_allclose(again.original_xyz(), z_coords, atol=1e-4)

    from pipeline.store import Store

    with Store(tmp_path / "project") as store:
        stored = store.load_shape(store.push(z, "Chair"))
    np.testing.assert_allclose(stored.xyz, y.xyz, atol=1e-5)
    np.testing.assert_allclose(stored.original_xyz(), z_coords, atol=1e-4)


def test_load_scan_up(chair, tmp_path):
    _z_up_copy(chair, tmp_path / "zup.ply")
    np.testing.assert_allclose(load_scan(tmp_path / "zup.ply", up="z").xyz, chair.xyz, atol=1e-5)
    with pytest.raises(ScanError, match="up axis"):
        load_scan(tmp_path / "zup.ply", up="w")


def test_import_a_folder_with_a_progress_bar(chair, tmp_path):
    (tmp_path / "in").mkdir()
    export_ply(chair, tmp_path / "in" / "a.ply")
    _z_up_copy(chair, tmp_path / "in" / "b.ply")
    proc = _cli("import", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--up=-y")  # argparse wants = before a leading minus
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.json", "a.npz", "b.json", "b.npz"]
    assert "2/2" in proc.stderr  # tqdm's bar
    np.testing.assert_allclose(load_scan(tmp_path / "out" / "a.npz").xyz, reorient(chair, up_rotation("-y")).xyz, atol=1e-5)


def test_project_up_and_per_scan_rotation(chair, tmp_path):
    project = Project.open(tmp_path / "p")
    assert project.up == "y"
    np.testing.assert_array_equal(project.scan_rotation("a.ply"), np.eye(3))
    project.set_up("z")
    project.set_scan_rotation("b.ply", rotate90("x") @ up_rotation("z"))
    reopened = Project.open(tmp_path / "p")
    assert reopened.up == "z"
    np.testing.assert_allclose(reopened.scan_rotation("a.ply"), up_rotation("z"))
    np.testing.assert_allclose(reopened.scan_rotation(tmp_path / "p" / "scans" / "b.ply"), rotate90("x") @ up_rotation("z"))
    doc = json.loads((tmp_path / "p" / "project.json").read_text())
    assert doc["up"] == "z" and set(doc["rotations"]) == {"b.ply"}

    export_ply(chair, tmp_path / "p" / "scans" / "b.ply")
    loaded = reopened.load_scan(tmp_path / "p" / "scans" / "b.ply")
    np.testing.assert_allclose(loaded.xyz, reorient(chair, rotate90("x") @ up_rotation("z")).xyz, atol=1e-5)
    np.testing.assert_allclose(loaded.original_xyz(), chair.original_xyz(), atol=1e-4)

    with pytest.raises(StoreError, match="rotation"):
        reopened.set_scan_rotation("b.ply", np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(StoreError, match="up axis"):
        reopened.set_up("sideways")
    reopened.set_scan_rotation("b.ply", None)
    np.testing.assert_allclose(Project.open(tmp_path / "p").scan_rotation("b.ply"), up_rotation("z"))

    doc = json.loads((tmp_path / "p" / "project.json").read_text())
    doc["up"] = "q"
    (tmp_path / "p" / "project.json").write_text(json.dumps(doc))
    with pytest.raises(StoreError, match='"up"'):
        Project.open(tmp_path / "p")
