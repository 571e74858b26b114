"""The file readers behind load_scan: plyfile for binary PLY (and ascii PLY with list properties),
pypcd4 for binary and binary_compressed PCD, our own text readers where they are more complete."""

from __future__ import annotations

import numpy as np
import pypcd4
import pytest
from plyfile import PlyData, PlyElement

from pipeline.errors import ScanError
from pipeline.formats import load_scan

RNG = np.random.default_rng(7)
XYZ = RNG.normal(size=(400, 3)) * [3.0, 1.0, 2.0] + [10.0, -4.0, 1.0]
RGB = RNG.integers(0, 256, (400, 3), dtype=np.uint8)


GRID = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0), [0.0, 1.0]), axis=-1).reshape(-1, 3) * 0.5 + [3.0, 0.0, -1.0]
GRID_RGB = np.repeat(np.array([[200, 10, 10], [10, 200, 10], [10, 10, 200], [90, 90, 90]], np.uint8), len(GRID) // 4, axis=0)


def _cloud() -> pypcd4.PointCloud:
    """A compressible cloud (a grid, four colors): pypcd4 writes random data as plain binary."""
    return pypcd4.PointCloud.from_xyzrgb_points(np.column_stack([GRID.astype(np.float32), pypcd4.PointCloud.encode_rgb(GRID_RGB)]))


def test_binary_compressed_pcd_loads_the_same_points_as_binary(tmp_path):
    _cloud().save(tmp_path / "b.pcd", encoding=pypcd4.Encoding.BINARY)
    _cloud().save(tmp_path / "c.pcd", encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    assert b"\nDATA binary_compressed\n" in (tmp_path / "c.pcd").read_bytes()[:300]
    binary, compressed = load_scan(tmp_path / "b.pcd"), load_scan(tmp_path / "c.pcd")
    np.testing.assert_array_equal(compressed.xyz, binary.xyz)
    np.testing.assert_array_equal(compressed.rgb, binary.rgb)
    np.testing.assert_array_equal(compressed.rgb, GRID_RGB)
    np.testing.assert_allclose(compressed.original_xyz(), GRID, atol=1e-4)
    np.testing.assert_allclose(compressed.normal, binary.normal, atol=1e-6)


def test_damaged_binary_compressed_pcd_is_one_line(tmp_path):
    _cloud().save(tmp_path / "c.pcd", encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    data = (tmp_path / "c.pcd").read_bytes()
    (tmp_path / "cut.pcd").write_bytes(data[: len(data) // 2])
    (tmp_path / "flip.pcd").write_bytes(data[:-200] + bytes(b ^ 0x5A for b in data[-200:]))
    for name in ("cut.pcd", "flip.pcd"):
        with pytest.raises(ScanError) as info:
            load_scan(tmp_path / name)
        assert "\n" not in str(info.value) and name in str(info.value)


def test_pcl_ascii_pcd_with_integer_rgba_and_odd_whitespace(tmp_path):
    """PCL writes packed colors as uint32 integers in ascii, and other tools pad with spaces/tabs."""
    packed = (np.uint32(255) << 24 | RGB[:, 0].astype(np.uint32) << 16 | RGB[:, 1].astype(np.uint32) << 8 | RGB[:, 2])
    head = (f"VERSION 0.7\nFIELDS x y z rgba\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(XYZ)}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(XYZ)}\nDATA ascii\n")
    rows = "\n".join(f"{x:.6f}\t{y:.6f}  {z:.6f} {int(c)} " for (x, y, z), c in zip(XYZ, packed))
    (tmp_path / "pcl.pcd").write_text(head + rows + "\n")
    scan = load_scan(tmp_path / "pcl.pcd")
    np.testing.assert_array_equal(scan.rgb, RGB)
    np.testing.assert_allclose(scan.original_xyz(), XYZ, atol=1e-5)


def _vertices(with_list: bool = False) -> np.ndarray:
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    table = np.empty(len(XYZ), fields + ([("tags", "O")] if with_list else []))
    for i, axis in enumerate("xyz"):
        table[axis] = XYZ[:, i]
    table["red"], table["green"], table["blue"] = RGB.T
    if with_list:
        table["tags"] = [np.arange(i % 3, dtype=np.int32) for i in range(len(XYZ))]
    return table


@pytest.mark.parametrize("text,byte_order,with_list", [(False, "<", True), (True, "=", True), (False, ">", False)])
def test_ply_with_a_list_property_in_the_vertices_and_any_byte_order(tmp_path, text, byte_order, with_list):
    """Our former reader refused list properties in the vertex element; plyfile reads them. (No
    big-endian file with lists: plyfile 1.1 writes their rows in native order.)"""
    element = PlyElement.describe(_vertices(with_list), "vertex", val_types={"tags": "i4"}, len_types={"tags": "u1"})
    PlyData([element], text=text, byte_order=byte_order).write(str(tmp_path / "l.ply"))
    scan = load_scan(tmp_path / "l.ply")
    np.testing.assert_allclose(scan.original_xyz(), XYZ, atol=1e-4)
    np.testing.assert_array_equal(scan.rgb, RGB)


def test_binary_ply_after_a_list_element(tmp_path):
    """An element with lists before the vertices (a walk our reader did in Python) is plyfile's job."""
    notes = np.empty(2, [("text", "O")])
    notes["text"] = [np.arange(3, dtype=np.uint8), np.arange(5, dtype=np.uint8)]
    PlyData([PlyElement.describe(notes, "note", val_types={"text": "u1"}), PlyElement.describe(_vertices(), "vertex")]).write(str(tmp_path / "n.ply"))
    np.testing.assert_allclose(load_scan(tmp_path / "n.ply").original_xyz(), XYZ, atol=1e-4)
