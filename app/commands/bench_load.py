"""Scan loading speed: a generated 1,000,000-point binary PLY with colors (no normals, so they are
estimated) and one PartNet-Mobility folder turned into a virtual scan.

Targets on the 2-core reference machine: PLY 1.5 s or less, mesh to scan 3 s or less. Each is the
best of --repeat runs (the machine is shared, the minimum is the least disturbed run).

`--readers` adds the reader comparison behind pipeline.formats' choices: the same 1M points as
binary PLY (plyfile vs a plain numpy frombuffer, our former reader), binary / binary_compressed /
ascii PCD (pypcd4 vs ours) and a 200k-point ascii PLY (ours vs plyfile), parse only, then
load_scan of each PCD.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

RAW_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "raw"
PLY_POINTS = 1_000_000
PLY_TARGET_S = 1.5
MESH_TARGET_S = 3.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=None, help='write {"ply_1m_load_s", "mesh_to_scan_s"} here (null when skipped)')
    parser.add_argument("--mesh", type=Path, default=None,
                        help=f"a PartNet-Mobility folder (default: the median-size one under {RAW_DATA})")
    parser.add_argument("--repeat", type=int, default=3, help="runs per measurement; the best is reported (default: %(default)s)")
    parser.add_argument("--readers", action="store_true", help="also compare the file readers (own vs plyfile / pypcd4)")


def synthetic_ply(path: Path, points: int = PLY_POINTS, seed: int = 0) -> Path:
    """A binary PLY of `points` surface points (a torus over a plate) with colors, no normals."""
    import numpy as np

    rng = np.random.default_rng(seed)
    on_torus = rng.random(points) < 0.7
    u, v = rng.random((2, points)) * 2 * np.pi
    torus = np.stack([(1 + 0.3 * np.cos(v)) * np.cos(u), (1 + 0.3 * np.cos(v)) * np.sin(u), 0.3 * np.sin(v) + 0.5], axis=1)
    plate = np.concatenate([rng.uniform(-1.5, 1.5, (points, 2)), np.zeros((points, 1))], axis=1)
    xyz = np.where(on_torus[:, None], torus, plate) * 100.0 + [10.0, -20.0, 5.0]  # not in the unit sphere
    table = np.empty(points, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]))
    for i, axis in enumerate("xyz"):
        table[axis] = xyz[:, i]
    rgb = np.clip(128 + 100 * np.sin(xyz[:, :3] / 30.0), 0, 255).astype(np.uint8)
    table["red"], table["green"], table["blue"] = rgb.T
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {points}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    path.write_bytes(header.encode("ascii") + table.tobytes())
    return path


def default_mesh_folder(raw: Path = RAW_DATA) -> Path | None:
    """The PartNet-Mobility folder of median total size under `raw` (a typical shape), or None."""
    folders = sorted(p.parent for p in raw.glob("*/*/result.json") if (p.parent / "textured_objs").is_dir())
    if not folders:
        return None
    sizes = [sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) for folder in folders]
    return sorted(zip(sizes, folders))[len(folders) // 2][1]


def reader_rows(ply: Path, tmp: Path, repeat: int) -> list[tuple[str, float, float, None]]:
    """Parse-only timings of each reader pipeline.formats could use, on the same points."""
    import numpy as np
    import pypcd4
    from plyfile import PlyData, PlyElement

    from pipeline.formats import _pcd_ascii_columns, _pcd_header, load_scan, parse_ply_header, read_ply_vertices
    from pipeline.timing import best_time

    def own_binary_ply(path: Path):  # what our reader did before plyfile: header, then one frombuffer
        data = path.read_bytes()
        header = parse_ply_header(data, path)
        vertex = header.element("vertex")
        return np.frombuffer(data, np.dtype([(p.name, "<" + p.dtype) for p in vertex.properties]), vertex.count, header.body_offset).copy()

    def plyfile_read(path: Path):
        with open(path, "rb") as f:
            return np.array(PlyData.read(f, mmap="c")["vertex"].data)  # a copy: the map's pages are read

    def own_binary_pcd(path: Path):
        data = path.read_bytes()
        head, offset = _pcd_header(data, path)
        return np.frombuffer(data, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")]), int(head["POINTS"][0]), offset).copy()

    def own_ascii_pcd(path: Path):
        data = path.read_bytes()
        head, offset = _pcd_header(data, path)
        return _pcd_ascii_columns(data[offset:], ["x", "y", "z", "rgb"], ["f4"] * 4, [1] * 4, int(head["POINTS"][0]), path)

    v = plyfile_read(ply)
    n = len(v)
    rgb = np.stack([v["red"], v["green"], v["blue"]], axis=1)
    cloud = pypcd4.PointCloud.from_xyzrgb_points(np.column_stack([np.stack([v["x"], v["y"], v["z"]], axis=1), pypcd4.PointCloud.encode_rgb(rgb)]))
    pcd = {kind: tmp / f"cloud_{kind}.pcd" for kind in ("binary", "binary_compressed", "ascii")}
    for kind, path in pcd.items():
        cloud.save(path, encoding=pypcd4.Encoding(kind))
    small = 200_000
    ascii_ply = tmp / "cloud_200k_ascii.ply"
    PlyData([PlyElement.describe(np.array(v[:small]), "vertex")], text=True).write(str(ascii_ply))
    cases = [
        (f"parse {n:,}-pt binary PLY: plyfile (used)", lambda: plyfile_read(ply)),
        (f"parse {n:,}-pt binary PLY: own frombuffer (former)", lambda: own_binary_ply(ply)),
        (f"parse {small:,}-pt ascii PLY: own (used)", lambda: read_ply_vertices(ascii_ply)),
        (f"parse {small:,}-pt ascii PLY: plyfile", lambda: plyfile_read(ascii_ply)),
        (f"parse {n:,}-pt binary PCD: pypcd4 (used)", lambda: pypcd4.PointCloud.from_path(pcd["binary"]).pc_data),
        (f"parse {n:,}-pt binary PCD: own frombuffer (former)", lambda: own_binary_pcd(pcd["binary"])),
        (f"parse {n:,}-pt binary_compressed PCD: pypcd4 (used)", lambda: pypcd4.PointCloud.from_path(pcd["binary_compressed"]).pc_data),
        (f"parse {n:,}-pt ascii PCD: own (used)", lambda: own_ascii_pcd(pcd["ascii"])),
        (f"parse {n:,}-pt ascii PCD: pypcd4", lambda: pypcd4.PointCloud.from_path(pcd["ascii"]).pc_data),
    ] + [(f"load_scan {n:,}-pt {kind} PCD", lambda path=path: load_scan(path)) for kind, path in pcd.items()]
    rows = []
    for name, fn in cases:
        wall, cpu, _ = best_time(fn, repeat)
        rows.append((name, wall, cpu, None))
    return rows


def run(args: argparse.Namespace) -> int:
    from pipeline.formats import load_scan, read_ply_vertices
    from pipeline.timing import best_time
    from pipeline.scan import estimate_normals

    rows = []
    with tempfile.TemporaryDirectory(prefix="partslip-bench-load-") as tmp:
        ply = synthetic_ply(Path(tmp) / "cloud_1m.ply", PLY_POINTS)
        ply_s, ply_cpu, scan = best_time(lambda: load_scan(ply), args.repeat)
        parse_s, parse_cpu, _ = best_time(lambda: read_ply_vertices(ply), args.repeat)
        normals_s, normals_cpu, _ = best_time(lambda: estimate_normals(scan.xyz), args.repeat)
        rows += [(f"{scan.n:,}-point binary PLY, colors, no normals", ply_s, ply_cpu, PLY_TARGET_S),
                 ("  of which: parse the PLY (plyfile, memory-mapped)", parse_s, parse_cpu, None),
                 ("  of which: estimate normals", normals_s, normals_cpu, None)]
        if args.readers:
            rows += reader_rows(ply, Path(tmp), args.repeat)
    mesh = args.mesh or default_mesh_folder(RAW_DATA)
    mesh_s = None
    if mesh is None:
        print(f"mesh to scan: skipped, no PartNet-Mobility folder under {RAW_DATA} (pass --mesh FOLDER)")
    else:
        mesh_s, mesh_cpu, mesh_scan = best_time(lambda: load_scan(mesh), args.repeat)
        rows.append((f"PartNet-Mobility {mesh.parent.name}/{mesh.name} -> {mesh_scan.n:,}-point scan", mesh_s, mesh_cpu, MESH_TARGET_S))
    print(f"{'load (best of ' + str(args.repeat) + ')':<60} {'wall s':>7} {'cpu s':>7}  target")
    for name, seconds, cpu, target in rows:
        mark = "" if target is None else f"<= {target:.1f}" + (" ok" if seconds <= target else " SLOW")
        print(f"{name:<60} {seconds:>7.3f} {cpu:>7.3f}  {mark}")
    result = {"ply_1m_load_s": round(ply_s, 4), "mesh_to_scan_s": None if mesh_s is None else round(mesh_s, 4)}
    print(json.dumps(result))
    if args.json is not None:
        from pipeline.atomic import atomic_write_bytes

        atomic_write_bytes(args.json, (json.dumps(result) + "\n").encode())
    return 0
