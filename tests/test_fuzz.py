"""Fuzz the scan loaders: seeded mutants of valid PLY (ascii, binary), PCD (ascii, binary,
binary_compressed), XYZ, NPZ and OBJ files (truncated, flipped bytes, absurd header counts, NaN
and inf, inserted garbage). Each must load or raise PartslipError with a one-line message naming
the file; never another exception, never a hang (each mutant has a deadline in a worker process,
which runs under a memory limit so an absurd count cannot take the machine's memory).

Meshes are scanned at 64x64 pixels in the worker instead of 512x512: the fuzz is about reading
the bytes, and the small render keeps every OBJ mutant under a tenth of a second.
"""

from __future__ import annotations

import io
import multiprocessing
import re
import resource
import zipfile
from pathlib import Path

import numpy as np
import pypcd4
import pytest
from plyfile import PlyData, PlyElement

import pipeline.formats
from pipeline.demo import generate
from pipeline.errors import PartslipError
from pipeline.export import export_npz, export_ply
from pipeline.formats import load_scan

SEED = 20261216
PER_KIND = 6  # mutants per (seed file, mutation kind): 8 files x 5 kinds x 6 = 240
DEADLINE_S = 20.0  # a small file that takes longer than this is stuck
MUTATIONS = ("truncate", "flip", "count", "nonfinite", "garbage")
ABSURD = (b"0", b"-1", b"2147483647", b"4294967296", b"999999999999", b"18446744073709551617", b"1e9")
NONFINITE = (b"nan", b"inf", b"-inf", b"1e999", b"NaN")


def _seed_files(folder: Path) -> dict[str, Path]:
    """One small valid file of each kind (a few hundred points)."""
    scan = generate("Chair", 3, points=300)
    files = {"ply_binary": export_ply(scan, folder / "binary.ply"), "npz": export_npz(scan, folder / "scan.npz")[0]}
    xyz, rgb = scan.original_xyz().astype(np.float32), scan.rgb
    table = np.empty(scan.n, [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    table["x"], table["y"], table["z"] = xyz.T
    table["red"], table["green"], table["blue"] = rgb.T
    PlyData([PlyElement.describe(table, "vertex")], text=True).write(str(folder / "ascii.ply"))
    files["ply_ascii"] = folder / "ascii.ply"
    cloud = pypcd4.PointCloud.from_xyzrgb_points(np.column_stack([xyz, pypcd4.PointCloud.encode_rgb(rgb)]))
    cloud.save(folder / "binary.pcd", encoding=pypcd4.Encoding.BINARY)
    files["pcd_binary"] = folder / "binary.pcd"
    grid = np.stack(np.meshgrid(np.arange(12.0), np.arange(12.0), [0.0, 1.0]), axis=-1).reshape(-1, 3).astype(np.float32)
    colors = np.repeat(np.array([[200, 10, 10], [10, 10, 200]], np.uint8), len(grid) // 2, axis=0)
    pypcd4.PointCloud.from_xyzrgb_points(np.column_stack([grid, pypcd4.PointCloud.encode_rgb(colors)])).save(
        folder / "compressed.pcd", encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    assert b"DATA binary_compressed" in (folder / "compressed.pcd").read_bytes()[:300]
    files["pcd_compressed"] = folder / "compressed.pcd"
    head = (f"VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {scan.n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {scan.n}\nDATA ascii\n")
    packed = rgb[:, 0].astype(np.uint32) << 16 | rgb[:, 1].astype(np.uint32) << 8 | rgb[:, 2]
    (folder / "ascii.pcd").write_text(head + "".join(f"{a:.5f} {b:.5f} {c:.5f} {p}\n" for (a, b, c), p in zip(xyz, packed)))
    files["pcd_ascii"] = folder / "ascii.pcd"
    (folder / "cloud.xyz").write_text("".join(f"{a:.5f} {b:.5f} {c:.5f} {r} {g} {bl}\n" for (a, b, c), (r, g, bl) in zip(xyz, rgb)))
    files["xyz"] = folder / "cloud.xyz"
    box = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    faces = [(1, 2, 4), (1, 4, 3), (5, 7, 8), (5, 8, 6), (1, 5, 6), (1, 6, 2), (3, 4, 8), (3, 8, 7), (1, 3, 7), (1, 7, 5), (2, 6, 8), (2, 8, 4)]
    (folder / "mesh.obj").write_text(
        "o box\n" + "".join(f"v {a} {b} {c}\n" for a, b, c in box) + "".join(f"f {a} {b} {c}\n" for a, b, c in faces)
        + "o roof\nv 0 1 0\nv 1 1 0\nv 1 1 1\nv 0 1 1\nv 0.5 1.6 0.5\nf 9 10 13\nf 10 11 13\nf 11 12 13\nf 12 9 13\n")
    files["obj"] = folder / "mesh.obj"
    return files


def _header_end(data: bytes) -> int:
    """Where the header of a PLY, PCD or .npy ends (0 for formats without one)."""
    if data.startswith(b"\x93NUMPY"):
        return data.find(b"\n") + 1
    for marker in (b"end_header\n", b"DATA binary_compressed\n", b"DATA binary\n", b"DATA ascii\n"):
        at = data.find(marker)
        if at >= 0:
            return at + len(marker)
    return 0


def mutate(data: bytes, kind: str, rng: np.random.Generator) -> bytes:
    if data.startswith(b"PK") and rng.random() < 0.5:  # an NPZ: half the mutants damage one member, in a sound zip
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            members = {name: z.read(name) for name in z.namelist()}
        name = sorted(members)[int(rng.integers(0, len(members)))]
        members[name] = mutate(members[name], kind, rng)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for key, value in members.items():
                z.writestr(key, value)
        return buf.getvalue()
    out = bytearray(data)
    if kind == "truncate":
        return bytes(out[: int(rng.integers(0, len(out)))])
    if kind == "flip":
        for pos in rng.integers(0, len(out), int(rng.integers(1, 17))):
            out[pos] ^= 1 << int(rng.integers(0, 8))
        return bytes(out)
    if kind == "count":  # a number in the header (or, without a header, anywhere) made absurd
        end = _header_end(data) or len(data)
        numbers = [m for m in re.finditer(rb"\d+", data[:end])]
        m = numbers[int(rng.integers(0, len(numbers)))]
        return data[: m.start()] + ABSURD[int(rng.integers(0, len(ABSURD)))] + data[m.end():]
    if kind == "nonfinite":
        start = _header_end(data)
        text = data[start:]
        floats = list(re.finditer(rb"-?\d+\.\d+", text))
        if floats and not data.startswith(b"PK") and b"DATA binary" not in data[:start] and b"binary_" not in data[:start]:
            for m in (floats[i] for i in sorted(rng.choice(len(floats), min(3, len(floats)), replace=False), reverse=True)):
                text = text[: m.start()] + NONFINITE[int(rng.integers(0, len(NONFINITE)))] + text[m.end():]
            return data[:start] + text
        value = np.array([[np.nan, np.inf, -np.inf][int(rng.integers(0, 3))]], "<f4").tobytes()
        for pos in rng.integers(start, max(start + 1, len(out) - 4), 3):
            pos -= (pos - start) % 4
            out[pos : pos + 4] = value
        return bytes(out)
    pos = int(rng.integers(0, len(out) + 1))
    junk = (rng.integers(0, 256, int(rng.integers(1, 65)), dtype=np.uint8).tobytes() if rng.random() < 0.5
            else [b"\nelement face 3\n", b"\n#\n", b" 1e308 ", b"\n\n\n", b"property list uchar int x\n", b"f 1 2 999999\n"][int(rng.integers(0, 6))])
    return bytes(out[:pos]) + junk + bytes(out[pos:])


def _small_meshes(path: Path, point_limit: int):
    from pipeline.mesh_scan import load_mesh

    return load_mesh(path, point_limit, points=2000, size=64)


def _worker(conn) -> None:
    """Load each path it is sent; answer ("ok" | "error" | "crash", message)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm = int(re.search(r"VmSize:\s+(\d+) kB", Path("/proc/self/status").read_text())[1]) * 1024
    resource.setrlimit(resource.RLIMIT_AS, (vm + (3 << 30), hard))
    for ext in pipeline.formats.MESH_EXTENSIONS:
        pipeline.formats.LOADERS[ext] = _small_meshes
    while True:
        path = conn.recv()
        if path is None:
            return
        try:
            load_scan(path)
            conn.send(("ok", ""))
        except PartslipError as exc:
            conn.send(("error", str(exc)))
        except BaseException as exc:  # noqa: BLE001 - what the fuzz is looking for
            conn.send(("crash", f"{type(exc).__name__}: {exc}"))


class Runner:
    """A forked worker that loads mutants one by one; restarted after a hang or a crash."""

    def __init__(self) -> None:
        self.context = multiprocessing.get_context("fork")
        self.process = None

    def _start(self) -> None:
        self.conn, child = self.context.Pipe()
        self.process = self.context.Process(target=_worker, args=(child,), daemon=True)
        self.process.start()

    def load(self, path: Path) -> tuple[str, str]:
        if self.process is None or not self.process.is_alive():
            self._start()
        self.conn.send(path)
        if not self.conn.poll(DEADLINE_S):
            self.stop()
            return "hang", f"no answer in {DEADLINE_S:.0f} s"
        try:
            return self.conn.recv()
        except EOFError:
            self.stop()
            return "crash", "the worker process died (a segfault or out of memory)"

    def stop(self) -> None:
        if self.process is not None:
            if self.process.is_alive():
                self.process.kill()
            self.process.join()
            self.process = None


@pytest.fixture(scope="module")
def runner():
    from pipeline import mesh_scan  # noqa: F401 - imported once before the fork, not per worker

    r = Runner()
    yield r
    r.conn.send(None) if r.process is not None and r.process.is_alive() else None
    r.stop()


def test_every_mutant_loads_or_gives_one_line(tmp_path, runner):
    seeds = _seed_files(tmp_path)
    for kind, path in seeds.items():
        assert runner.load(path) == ("ok", ""), (kind, runner.load(path))
    rng = np.random.default_rng(SEED)
    outcomes: dict[str, list[str]] = {kind: [] for kind in seeds}
    bad = []
    index = 0
    for kind, path in seeds.items():
        data = path.read_bytes()
        for mutation in MUTATIONS:
            for _ in range(PER_KIND):
                mutant = tmp_path / "mutants" / f"m{index:03d}_{kind}_{mutation}{path.suffix}"
                mutant.parent.mkdir(exist_ok=True)
                mutant.write_bytes(mutate(data, mutation, rng))
                if path.suffix == ".npz":  # the sidecar with category and parts, unchanged
                    mutant.with_suffix(".json").write_bytes(path.with_suffix(".json").read_bytes())
                status, message = runner.load(mutant)
                outcomes[kind].append(status)
                if status == "error" and ("\n" in message or mutant.name not in message):
                    bad.append((mutant.name, "not one line naming the file", message))
                elif status not in ("ok", "error"):
                    bad.append((mutant.name, status, message))
                index += 1
    assert index >= 200
    assert not bad, "\n".join(f"{name}: {what}: {message}" for name, what, message in bad)
    for kind, statuses in outcomes.items():
        assert "error" in statuses, f"no {kind} mutant was refused: the mutations do not reach the reader"
