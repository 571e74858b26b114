"""`partslip import --point-limit N` on a mesh: a virtual scan of N points, its views rendered as
large as that needs (issue 14: raw meshes imported at 1M points; 512 px views fuse to ~0.4M)."""

from __future__ import annotations

import numpy as np
import trimesh

from app.cli import main
from pipeline.formats import load_scan
from pipeline.mesh_scan import FUSED_POINTS, MAX_VIEW_SIZE, view_size
from tests.test_mesh_scan import two_boxes

POINTS = 450_000  # more than the 400,184 points 512 px views give of the two boxes


def test_view_size_grows_with_the_points_asked_for():
    assert view_size(FUSED_POINTS) == 512 and view_size(250_000) == 512
    assert view_size(POINTS) == 768 and view_size(1_000_000) == 1024
    sizes = [view_size(n) for n in (10**5, 10**6, 2 * 10**6, 10**7, 10**9)]
    assert sizes == sorted(sizes) and sizes[-1] == MAX_VIEW_SIZE and all(s % 128 == 0 for s in sizes)


def test_import_with_a_point_limit_scans_a_mesh_at_that_many_points(tmp_path, capsys):
    mesh = tmp_path / "boxes.obj"
    trimesh.util.concatenate(two_boxes()).export(mesh)
    assert main(["import", str(mesh), "--out", str(tmp_path / "dense.npz"), "--point-limit", str(POINTS)]) == 0
    assert f"{POINTS:,} points" in capsys.readouterr().out
    dense = load_scan(tmp_path / "dense.npz")
    assert dense.n == POINTS
    assert main(["import", str(mesh), "--out", str(tmp_path / "plain.npz")]) == 0  # no limit: the usual 50k scan
    plain = load_scan(tmp_path / "plain.npz")
    assert plain.n == FUSED_POINTS
    # the same surface, denser: every plain point has a dense point about a 768 px pixel away
    from scipy.spatial import cKDTree

    gap = cKDTree(dense.original_xyz()).query(plain.original_xyz()[:2000])[0]
    assert np.percentile(gap, 99) < 0.01 * np.ptp(plain.original_xyz(), axis=0).max()


def test_a_dense_import_needs_no_limit_on_point_clouds(tmp_path):
    """dense_mesh is for meshes only: a point cloud keeps its own points."""
    from pipeline.demo import generate
    from pipeline.export import export_ply

    ply = export_ply(generate("Kettle", seed=0, points=500), tmp_path / "k.ply")
    assert load_scan(ply, point_limit=1000, dense_mesh=True).n == 500
