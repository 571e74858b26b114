"""Every way a scan gets in: `load_scan(path)` picks the reader by extension or folder kind.

Point clouds (PLY, PCD, XYZ/TXT, the labeled-scan NPZ, PartNet-Ensembled folders) are parsed here
with numpy; meshes and PartNet-Mobility folders go to their own loaders. Every reader ends in
`make_scan`, and every failure on bad bytes becomes a one-line ScanError naming the file: no
parser exception reaches the user.
"""

from __future__ import annotations

import io
import json
import pickle
import re
import warnings
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from pipeline.errors import PartslipError, ScanError
from pipeline.orientation import check_rotation, reorient, up_rotation
from pipeline.scan import DEFAULT_POINT_LIMIT, Scan, make_scan

MESH_EXTENSIONS = (".obj", ".glb", ".gltf", ".stl", ".off")
META_PATH = Path(__file__).parent / "data" / "partnete_meta.json"
PARTSLIP_COMMENT = "partslip"  # our PLY header comments: "comment partslip <key> <json>"


def partnete_meta() -> dict[str, list[str]]:
    """PartNet-Ensembled category -> part names (the official release's list)."""
    return json.loads(META_PATH.read_text())


# ------------------------------------------------------------------------------------------- PLY

PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
PLY_HEADER_LIMIT = 1 << 20  # the header must end within the first MiB
PLY_ENDIAN = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}


@dataclass(frozen=True)
class PlyProperty:
    name: str
    dtype: str  # numpy code of the value (the item type of a list)
    count_dtype: str | None = None  # numpy code of a list's length prefix; None = scalar


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: tuple[PlyProperty, ...]

    def has(self, name: str) -> bool:
        return any(p.name == name for p in self.properties)

    @property
    def scalar(self) -> bool:
        return all(p.count_dtype is None for p in self.properties)


@dataclass(frozen=True)
class PlyHeader:
    format: str  # ascii | binary_little_endian | binary_big_endian
    elements: tuple[PlyElement, ...]
    comments: tuple[str, ...]
    body_offset: int  # byte offset of the first element's data

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)

    def meta(self) -> dict:
        """Our `comment partslip <key> <json>` lines (category, parts)."""
        out = {}
        for line in self.comments:
            words = line.split(None, 2)
            if len(words) == 3 and words[0] == PARTSLIP_COMMENT:
                try:
                    out[words[1]] = json.loads(words[2])
                except json.JSONDecodeError:
                    continue
        return out


def parse_ply_header(data: bytes, path: Path) -> PlyHeader:
    """The header of a PLY file, or ScanError saying which line is wrong."""
    if not data.startswith(b"ply"):
        raise ScanError(f"{path}: does not start with 'ply'; it is not a PLY file")
    match = re.search(rb"end_header[ \t]*\r?\n", data[:PLY_HEADER_LIMIT])
    if match is None:
        raise ScanError(f"{path}: the PLY header has no end_header line; the file is damaged or not a PLY")
    fmt, comments, elements = None, [], []
    for raw in data[: match.start()].decode("ascii", errors="replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("obj_info",):
            continue
        if words[0] == "comment":
            comments.append(raw.strip()[len("comment"):].strip())
        elif words[0] == "format" and len(words) >= 2 and words[1] in PLY_ENDIAN:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(PlyElement(words[1], int(words[2]), ()))
        elif words[0] == "property" and elements:
            if len(words) == 5 and words[1] == "list" and words[2] in PLY_TYPES and words[3] in PLY_TYPES:
                prop = PlyProperty(words[4], PLY_TYPES[words[3]], PLY_TYPES[words[2]])
            elif len(words) == 3 and words[1] in PLY_TYPES:
                prop = PlyProperty(words[2], PLY_TYPES[words[1]])
            else:
                raise ScanError(f"{path}: bad PLY header line {raw.strip()!r}; expected 'property <type> <name>'")
            last = elements[-1]
            elements[-1] = replace(last, properties=last.properties + (prop,))
        else:
            raise ScanError(f"{path}: bad PLY header line {raw.strip()!r}")
    if fmt is None:
        raise ScanError(f"{path}: the PLY header has no valid 'format' line (ascii, binary_little_endian or binary_big_endian)")
    return PlyHeader(fmt, tuple(elements), tuple(comments), match.end())


def _scalar_bytes(element: PlyElement) -> int | None:
    """Bytes of a binary element without list properties (None when it has lists)."""
    if not element.scalar:
        return None
    return element.count * sum(np.dtype(p.dtype).itemsize for p in element.properties)


def _read_binary_vertices(path: Path, header: PlyHeader, size: int) -> np.ndarray:
    """Binary vertices through plyfile (memory-mapped, then copied). When every element up to
    the vertices has a fixed size, a short file is reported before plyfile reads it."""
    from plyfile import PlyData

    end = header.body_offset
    for element in header.elements:
        length = _scalar_bytes(element)
        if length is None:
            break
        end += length
        if element.name == "vertex":
            if size < end:
                raise ScanError(
                    f"{path}: truncated: the header declares {element.count:,} vertices ({length:,} bytes) but the file "
                    f"ends {end - size:,} bytes early; the file was cut off, export it again"
                )
            break
    with open(path, "rb") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy's notes on odd bytes; the checks after parsing speak to the user
        # Copied at once: plyfile's fast path is a memory map, which must not outlive this call
        # (a file cut short while mapped would kill the process with SIGBUS, not raise).
        return np.array(PlyData.read(f, mmap="c")["vertex"].data)


def _read_ascii_vertices(data: bytes, header: PlyHeader, path: Path) -> np.ndarray:
    lines = data[header.body_offset :].split(b"\n")
    first = 0
    for element in header.elements:
        if element.name == "vertex":
            break
        first += element.count  # ascii PLY: one line per item
    vertex = header.element("vertex")
    rows = lines[first : first + vertex.count]
    if len(rows) < vertex.count:
        raise ScanError(f"{path}: truncated: the header declares {vertex.count:,} vertices but only {len(rows):,} lines follow")
    width = len(vertex.properties)
    values = _text_table(b"\n".join(rows), vertex.count, width, path)
    if values.shape != (vertex.count, width):
        raise ScanError(f"{path}: the vertex lines hold {values.shape[0]:,} rows of {values.shape[1]} numbers, expected "
                        f"{vertex.count:,} x {width}; some lines are incomplete")
    out = np.empty(vertex.count, np.dtype([(p.name, p.dtype) for p in vertex.properties]))
    for i, p in enumerate(vertex.properties):
        out[p.name] = values[:, i]
    return out


def read_ply_vertices(path: Path, head: bytes | None = None) -> tuple[PlyHeader, np.ndarray]:
    """The header and the vertex element (a structured array, one field per property).

    Binary files and ascii files with list properties in the vertex element are read by plyfile;
    ascii files of scalar vertex properties (nearly all ascii point clouds) by our own reader,
    which is measured 4-5x faster than plyfile's ascii path (`partslip bench load`). `head`: the
    file's first bytes when the caller has read them already (the header lies in the first MiB)."""
    head = _ply_head(path) if head is None else head
    header = parse_ply_header(head, path)
    vertex = header.element("vertex")
    if vertex is None:
        raise ScanError(f"{path}: the PLY has no 'vertex' element, so no points")
    if header.format == "ascii" and vertex.scalar:
        return header, _read_ascii_vertices(path.read_bytes(), header, path)
    if header.format == "ascii":
        from plyfile import PlyData

        with open(path, "rb") as f, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # plyfile's loadtxt warns on empty lists
            return header, PlyData.read(f)["vertex"].data
    return header, _read_binary_vertices(path, header, path.stat().st_size)


def _ply_head(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(PLY_HEADER_LIMIT)


def _field(v: np.ndarray, *groups: tuple[str, ...]) -> np.ndarray | None:
    """(N, 3) columns of the first group of property names all present, e.g. ('nx', 'ny', 'nz')."""
    present = v.dtype.names or ()
    for group in groups:
        if all(n in present for n in group):
            return np.stack([v[n] for n in group], axis=1)
    return None


def _ply_colors(v: np.ndarray) -> np.ndarray | None:
    names = v.dtype.names or ()
    for group in (("scan_red", "scan_green", "scan_blue"), ("red", "green", "blue"), ("r", "g", "b"),
                  ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(n in names for n in group):
            rgb = np.stack([v[n] for n in group], axis=1)
            if rgb.dtype.kind in "iu" and rgb.dtype != np.uint8:
                wide = rgb.astype(np.float64)
                return wide / 257.0 if wide.max(initial=0) > 255 else np.clip(wide, 0, 255).astype(np.uint8)
            return rgb
    return None


def _label_field(v: np.ndarray, names: tuple[str, ...]) -> np.ndarray | None:
    for name in names:
        if name in (v.dtype.names or ()):
            return np.asarray(v[name]).astype(np.int64)
    return None


SEM_NAMES = ("sem", "semantic", "semantic_seg")
NORMAL_NAMES = ("nx", "ny", "nz")
INS_NAMES = ("ins", "instance", "instance_seg")


def load_ply(path: Path, point_limit: int = DEFAULT_POINT_LIMIT, dense_mesh: bool = False) -> Scan:
    """A PLY point cloud (ascii or binary, any scalar types, colors, normals, sem/ins labels);
    a PLY with faces and no per-vertex labels is a mesh and becomes a virtual scan."""
    head = _ply_head(path)
    header = parse_ply_header(head, path)
    face = header.element("face")
    vertex = header.element("vertex")
    if face is not None and face.count > 0 and vertex is not None and not any(vertex.has(n) for n in SEM_NAMES):
        return _load_mesh(path, point_limit, dense_mesh)
    header, v = read_ply_vertices(path, head)
    xyz = _field(v, ("x", "y", "z"))
    if xyz is None:
        raise ScanError(f"{path}: the PLY vertices have no x, y, z properties (found {', '.join(v.dtype.names or ())})")
    meta = header.meta()
    return make_scan(
        xyz,
        _ply_colors(v),
        _field(v, NORMAL_NAMES, ("normal_x", "normal_y", "normal_z")),
        _label_field(v, SEM_NAMES),
        _label_field(v, INS_NAMES),
        parts=tuple(meta.get("parts", ())),
        category=meta.get("category"),
        source=path,
        point_limit=point_limit,
    )


# ------------------------------------------------------------------------------------------- PCD

PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
             ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


def _pcd_header(data: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    fields: dict[str, list[str]] = {}
    offset = 0
    while offset < len(data):
        end = data.find(b"\n", offset)
        end = len(data) if end < 0 else end
        line = data[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        words = line.split()
        fields[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return fields, offset
    raise ScanError(f"{path}: the PCD header has no DATA line; the file is damaged or not a PCD")


def _pcd_rgb(values: np.ndarray, type_code: str) -> np.ndarray:
    """PCL packs colors as 0x00RRGGBB in a float32 or uint32 field."""
    packed = np.ascontiguousarray(values, np.float32).view(np.uint32) if type_code == "f4" else values.astype(np.uint32)
    return np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)


def _pcd_ascii_columns(body: bytes, names: list[str], codes: list[str], width: list[int], n: int, path: Path) -> dict[str, np.ndarray]:
    """Our own ascii reader (numpy's text parser, as fast as pypcd4's, measured by `partslip bench
    load --readers`), kept because it is more complete: any whitespace between values (pypcd4's
    np.loadtxt wants single spaces), and PCL's rgb/rgba written as uint32 integers, which pypcd4's
    float32 column rounds."""
    total = sum(width)
    values = _text_table(body, n, total, path)
    if values.shape[0] < n or values.shape[1] != total:
        raise ScanError(f"{path}: the PCD body holds {values.shape[0]:,} rows of {values.shape[1]} numbers, expected {n:,} points x {total}; "
                        "the file is cut off or damaged")
    starts = np.cumsum([0] + width)
    columns = {name: values[:, starts[i] : starts[i + 1]] for i, name in enumerate(names)}
    for i, name in enumerate(names):
        if name in ("rgb", "rgba"):
            column = values[:, starts[i]]
            # PCL writes packed colors as integers; a packed float32 (Open3D) is below 2.4e-38.
            integer = codes[i] != "f4" or np.abs(column).max(initial=0) >= 1
            columns[name] = (column.astype(np.uint32).view(np.float32) if integer and codes[i] == "f4" else column.astype(codes[i]))[:, None]
    return columns


def _text_table(body: bytes, rows: int, columns: int, path: Path) -> np.ndarray:
    """(rows, columns) float64 of whitespace-separated text lines, numpy's C parser."""
    if rows == 0 or not body.strip():
        return np.zeros((0, columns))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy's note that blank lines are not counted as rows
            return np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, max_rows=rows, comments=None)
    except ValueError as exc:
        ragged = re.search(r"changed from (\d+) to (\d+) at row (\d+)", str(exc))
        what = (f"data line {ragged[3]} holds {ragged[2]} numbers where the lines before hold {ragged[1]}" if ragged
                else f"the data lines are not a table of numbers ({_one_line(exc)})")
        raise ScanError(f"{path}: {what}; the file is damaged") from None


def _pcd_binary_columns(data: bytes, offset: int, head: dict, names: list[str], codes: list[str], width: list[int],
                        n: int, kind: str, path: Path) -> dict[str, np.ndarray]:
    """DATA binary and binary_compressed (LZF, field by field) through pypcd4. Sizes are checked
    against the file first, so a damaged header gives our message instead of a huge allocation."""
    import pypcd4

    itemsize = sum(np.dtype(c).itemsize * w for c, w in zip(codes, width))
    body = len(data) - offset
    if kind == "binary" and body < n * itemsize:
        raise ScanError(f"{path}: truncated: the header declares {n:,} points ({n * itemsize:,} bytes) but only {body:,} bytes follow")
    if kind == "binary_compressed":
        if body < 8:
            raise ScanError(f"{path}: truncated: the compressed PCD body has no size header; the file was cut off")
        packed, unpacked = (int(v) for v in np.frombuffer(data, "<u4", 2, offset))
        if unpacked != n * itemsize or packed > body - 8:
            raise ScanError(f"{path}: the compressed PCD body declares {packed:,} -> {unpacked:,} bytes for {n:,} points of "
                            f"{itemsize} bytes in a body of {body:,} bytes; the file is damaged or cut off")
    # pypcd4 reads the 10 standard header lines only: hand it a normalized header and our body.
    height = int(head.get("HEIGHT", ["1"])[0])
    meta = pypcd4.MetaData(fields=tuple(names), size=tuple(np.dtype(c).itemsize for c in codes),
                           type=tuple(np.dtype(c).kind.upper() for c in codes), count=tuple(width),
                           points=n, width=n // max(height, 1) if height > 0 and n % height == 0 else n,
                           height=height if height > 0 and n % height == 0 else 1, data=pypcd4.Encoding(kind))
    cloud = pypcd4.PointCloud.from_fileobj(io.BytesIO(meta.compose_header().encode("ascii") + data[offset:]))
    table, fields = cloud.pc_data, cloud.metadata.fields
    return {name: np.stack([table[fields[i]]] if w == 1 else [table[f"{fields[i]}__{j:04d}"] for j in range(w)], axis=1)
            for i, (name, w) in enumerate(zip(names, width))}


def load_pcd(path: Path, point_limit: int = DEFAULT_POINT_LIMIT) -> Scan:
    """A PCL .pcd point cloud (DATA ascii, binary or binary_compressed): x y z, rgb/rgba (packed),
    normals, labels. The header is ours (one-line messages); binary bodies are pypcd4's."""
    data = path.read_bytes()
    head, offset = _pcd_header(data, path)
    names = head.get("FIELDS", [])
    sizes, types = head.get("SIZE", []), head.get("TYPE", [])
    counts = head.get("COUNT", ["1"] * len(names))
    if not names or not (len(names) == len(sizes) == len(types) == len(counts)):
        raise ScanError(f"{path}: the PCD header's FIELDS, SIZE, TYPE and COUNT lines disagree; the file is damaged")
    try:
        codes = [PCD_TYPES[(t.upper(), int(s))] for t, s in zip(types, sizes)]
        width = [int(c) for c in counts]
        n = int(head.get("POINTS", [None])[0] or int(head["WIDTH"][0]) * int(head.get("HEIGHT", ["1"])[0]))
    except (KeyError, ValueError, IndexError):
        raise ScanError(f"{path}: the PCD header has an unknown SIZE/TYPE pair or a bad POINTS/WIDTH count") from None
    kind = (head["DATA"] or ["?"])[0].lower()
    if kind == "ascii":
        columns = _pcd_ascii_columns(data[offset:], names, codes, width, n, path)
    elif kind in ("binary", "binary_compressed"):
        columns = _pcd_binary_columns(data, offset, head, names, codes, width, n, kind, path)
    else:
        raise ScanError(f"{path}: PCD 'DATA {kind}' is not supported; save it as ascii, binary or binary_compressed")
    col = {name: c[:, 0] for name, c in columns.items()}
    if not all(k in col for k in "xyz"):
        raise ScanError(f"{path}: the PCD has no x, y, z fields (found {', '.join(names)})")
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1)
    rgb = None
    for name in ("rgb", "rgba"):
        if name in col:
            rgb = _pcd_rgb(col[name], codes[names.index(name)])
    if rgb is None and all(k in col for k in "rgb"):
        rgb = np.stack([col["r"], col["g"], col["b"]], axis=1)
    normal = np.stack([col[k] for k in ("normal_x", "normal_y", "normal_z")], axis=1) if "normal_x" in col else None
    sem = next((col[k] for k in SEM_NAMES if k in col), None)
    ins = next((col[k] for k in INS_NAMES if k in col), None)
    notices: tuple[str, ...] = ()
    finite = np.isfinite(xyz).all(axis=1)
    if int(head.get("HEIGHT", ["1"])[0]) > 1 and not finite.all():
        # An organized cloud marks pixels without a measurement with NaN: drop them, say so.
        keep = np.flatnonzero(finite)
        notices = (f"dropped {n - len(keep):,} points without a measurement (NaN) from the organized cloud",)
        xyz, rgb, normal, sem, ins = (None if a is None else a[keep] for a in (xyz, rgb, normal, sem, ins))
    scan = make_scan(xyz, rgb, normal, sem, ins, source=path, point_limit=point_limit)
    return replace(scan, notices=notices + scan.notices)


# ------------------------------------------------------------------------------------------- XYZ


def load_xyz(path: Path, point_limit: int = DEFAULT_POINT_LIMIT) -> Scan:
    """Whitespace or comma separated columns: x y z [r g b] [nx ny nz], or x y z intensity
    [r g b] (.pts); '#' comments and one header line (names, or a point count) are skipped.
    Six columns are xyz + normals when the last three have unit length on every row, else xyz + rgb."""
    lines = [ln for ln in path.read_bytes().replace(b",", b" ").splitlines() if ln.strip() and not ln.lstrip().startswith((b"#", b"//"))]
    if lines and (not _numeric(lines[0]) or len(lines[0].split()) == 1):
        lines = lines[1:]  # a header of column names, or a point count (.pts)
    if not lines:
        raise ScanError(f"{path}: the file holds zero points (no numeric rows)")
    if not _numeric(lines[0]):
        raise ScanError(f"{path}: is not a text table of numbers (row {lines[0][:40].decode('ascii', 'replace')!r}); each line should be x y z [r g b] [nx ny nz]")
    cols = len(lines[0].split())
    if cols not in (3, 4, 6, 7, 9):
        raise ScanError(f"{path}: rows have {cols} columns; expected 3 (x y z), 4 or 7 (x y z intensity [r g b], as .pts), "
                        "6 (x y z r g b or x y z nx ny nz) or 9 (x y z r g b nx ny nz)")
    values = np.array(b" ".join(lines).split(), dtype=np.float64)
    if values.size != len(lines) * cols:
        raise ScanError(f"{path}: rows have different numbers of columns (the first has {cols}); fix the damaged rows")
    values = values.reshape(len(lines), cols)
    if cols in (4, 7):
        values = np.delete(values, 3, axis=1)  # intensity: not used
    rgb = normal = None
    if values.shape[1] == 6 and np.allclose(np.linalg.norm(values[:, 3:6], axis=1), 1.0, atol=1e-2):
        normal = values[:, 3:6]
    elif values.shape[1] >= 6:
        rgb = values[:, 3:6]
        normal = values[:, 6:9] if values.shape[1] == 9 else None
    return make_scan(values[:, :3], rgb, normal, source=path, point_limit=point_limit)


def _numeric(line: bytes) -> bool:
    try:
        [float(w) for w in line.split()]
    except ValueError:
        return False
    return True


# ------------------------------------------------------------------------------------------- NPZ


def _sidecar_meta(path: Path) -> dict:
    """The .json beside a labeled-scan NPZ (category, parts), or {} when there is none."""
    meta_path = path.with_suffix(".json")
    if not meta_path.is_file():
        return {}
    try:
        meta = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScanError(f"{meta_path}: is not valid JSON ({exc}); it should hold the scan's category and parts") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("parts", []), list):
        raise ScanError(f"{meta_path}: should be an object with 'category' and a 'parts' list")
    return meta


def load_npz(path: Path, point_limit: int = DEFAULT_POINT_LIMIT) -> Scan:
    """The labeled-scan NPZ (xyz, rgb, normal, sem, ins; center/scale when we wrote it) + its .json."""
    if not zipfile.is_zipfile(path):
        raise ScanError(f"{path}: is not an NPZ archive (not a zip file); write it with numpy.savez")
    arrays = {k: np.asarray(v) for k, v in read_arrays(path).items()
              if k in ("xyz", "rgb", "normal", "sem", "ins", "center", "scale", "rotation")}
    if "xyz" not in arrays:
        raise ScanError(f"{path}: has no 'xyz' array; a labeled-scan NPZ holds xyz, rgb, normal, sem, ins")
    xyz = arrays["xyz"].astype(np.float64)
    normal = arrays.get("normal")
    rotation = check_rotation(arrays["rotation"], f"{path}: its 'rotation'") if "rotation" in arrays else np.eye(3)
    if "rotation" in arrays:  # back to the file's axes first; the turn is applied again below
        xyz = xyz @ rotation
        normal = None if normal is None else normal.astype(np.float64) @ rotation
    if "center" in arrays and "scale" in arrays:
        xyz = xyz * float(arrays["scale"]) + arrays["center"].astype(np.float64).reshape(1, 3)
    meta = _sidecar_meta(path)
    scan = make_scan(
        xyz, arrays.get("rgb"), normal, arrays.get("sem"), arrays.get("ins"),
        parts=tuple(meta.get("parts", ())), category=meta.get("category"), source=path, point_limit=point_limit,
    )
    return reorient(scan, rotation)


# --------------------------------------------------------------------------- labels (label.npy, JSON)


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and plain containers only: a file from a stranger cannot run code."""

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"), ("numpy", "dtype"),
        ("_codecs", "encode"),  # how protocol-2 pickles spell bytes
    }

    def find_class(self, module: str, name: str):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise _Refused(f"{module}.{name}")


class _Refused(Exception):
    """A pickle names a callable outside the allow-list: the file would run code."""


class PickleRefused(ScanError):
    """A .npy/.npz holds pickled objects beyond numpy arrays and plain containers: never loaded."""


def _read_npy_stream(f, size: int, name: str):
    """One .npy (a file or an NPZ member of `size` bytes): a plain array read without pickle, or
    an object array through the allow-list unpickler; the 0-d object array of a dict is unwrapped."""
    version = np.lib.format.read_magic(f)
    if version not in ((1, 0), (2, 0), (3, 0)):
        raise ValueError(f"unknown .npy version {version}")
    read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read_header(f)
    if dtype.hasobject:
        try:
            value = _ArrayUnpickler(f).load()
        except _Refused as exc:
            raise PickleRefused(f"{name}: holds pickled Python objects ({exc}) that would run code when loaded; refused. "
                            "Save plain arrays (np.save / np.savez of numbers) instead") from None
        if isinstance(value, np.ndarray) and value.dtype.hasobject and value.shape == ():
            value = value.item()
        return value
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if count * dtype.itemsize > size:
        raise ValueError(f"the header declares {count:,} values of {dtype.itemsize} bytes but the file holds {size:,} bytes")
    data = f.read(count * dtype.itemsize)
    if len(data) != count * dtype.itemsize:
        raise ValueError("the array data is cut off")
    array = np.frombuffer(data, dtype, count).copy()
    return array.reshape(shape[::-1]).T if fortran else array.reshape(shape)


def read_arrays(path: str | Path, keys: Sequence[str] | None = None, display_name: str | None = None) -> dict:
    """Every array of an .npz, or of an .npy (a pickled dict such as label.npy gives its items,
    a plain array gives {"arr_0": array}): the one reader of .npy/.npz files in the project.

    Nothing but numpy arrays and plain containers is ever unpickled, so no file runs code. With
    `keys`, those must be present (only they are read from an NPZ). Every failure is a one-line
    ScanError naming `display_name` (the user's name of the file) or the path."""
    path = Path(path)
    name = display_name or str(path)
    if not path.is_file():
        raise ScanError(f"{name}: no such file")
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                members = {m.filename[:-4] if m.filename.endswith(".npy") else m.filename: m for m in z.infolist()}
                wanted = list(members) if keys is None else [k for k in keys if k in members]
                out = {}
                for key in wanted:
                    with z.open(members[key]) as f:
                        out[key] = _read_npy_stream(f, members[key].file_size, name)
        else:
            with open(path, "rb") as f:
                value = _read_npy_stream(f, path.stat().st_size, name)
            out = {str(k): v for k, v in value.items()} if isinstance(value, dict) else {"arr_0": value}
    except PartslipError:
        raise
    except MemoryError:
        raise ScanError(f"{name}: too large to load in memory") from None
    except Exception as exc:  # noqa: BLE001 - any parser failure on bad bytes is the file's fault
        raise ScanError(f"{name}: cannot be read as .npy/.npz arrays ({type(exc).__name__}: {_one_line(exc)}); "
                        "the file is damaged or not written by numpy") from None
    missing = [k for k in keys or () if k not in out]
    if missing:
        raise ScanError(f"{name}: has no {', '.join(repr(k) for k in missing)} (found {', '.join(out) or 'nothing'})")
    return out


def read_label_npy(path: Path, display_name: str | None = None) -> dict:
    """A PartNet-Ensembled label.npy: dict with semantic_seg and instance_seg (pickled object
    array, read by `read_arrays`' allow-list unpickler), or a plain integer array of semantic labels."""
    name = display_name or str(path)
    value = read_arrays(path, display_name=name)
    if set(value) == {"arr_0"} and isinstance(value["arr_0"], np.ndarray):
        value = {"semantic_seg": value["arr_0"]}
    if "semantic_seg" not in value:
        raise ScanError(f"{name}: holds no 'semantic_seg' labels; a label.npy is np.save of a dict with semantic_seg and instance_seg")
    return value


def read_label_json(path: Path) -> dict:
    """Our label JSON: per-point `instance` ids and an `objects` table (id -> part); returns
    {semantic_seg, instance_seg, parts, category} like a label.npy."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        parts = [str(p) for p in doc.get("parts", [])]
        instance = np.asarray(doc["instance"], dtype=np.int64)
        objects = {int(o["id"]): o for o in doc["objects"]}
    except FileNotFoundError:
        raise ScanError(f"{path}: no such label file") from None
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ScanError(f"{path}: is not a label JSON ({_one_line(exc)}); it needs 'instance' (one id per point) and 'objects'") from None
    sem_of = {}
    for oid, obj in objects.items():
        if oid < 0:
            raise ScanError(f"{path}: object id {oid} is negative; ids are 0 or more (-1 marks unlabeled points)")
        part = obj.get("part")
        if part not in parts:
            raise ScanError(f"{path}: object {oid} has part {part!r}, which is not in the file's parts list {parts}")
        sem_of[oid] = parts.index(part)
    unknown = set(np.unique(instance[instance >= 0]).tolist()) - set(sem_of)
    if unknown:
        raise ScanError(f"{path}: points refer to instance ids {sorted(unknown)[:5]} that the objects table does not list")
    lookup = np.full(max(sem_of, default=0) + 1, -1, np.int64)
    lookup[list(sem_of)] = list(sem_of.values())
    sem = np.where(instance >= 0, lookup[np.maximum(instance, 0)], -1)
    return {"semantic_seg": sem, "instance_seg": np.where(instance >= 0, instance, -1), "parts": parts, "category": doc.get("category")}


def apply_labels(scan: Scan, path: str | Path) -> Scan:
    """The scan with the labels of a label.npy or label JSON (lengths must match its points)."""
    path = Path(path)
    labels = read_label_json(path) if path.suffix.lower() == ".json" else read_label_npy(path)
    sem = np.asarray(labels["semantic_seg"]).reshape(-1)
    ins = np.asarray(labels.get("instance_seg", np.full(sem.shape, -1))).reshape(-1)
    if len(sem) != scan.n or len(ins) != scan.n:
        raise ScanError(f"{path}: {len(sem):,} labels for a scan of {scan.n:,} points; the label file belongs to another scan")
    parts = tuple(labels.get("parts") or scan.parts)
    if len(parts) and sem.max(initial=-1) >= len(parts):
        raise ScanError(f"{path}: semantic label {int(sem.max())} but only {len(parts)} part names")
    scan = scan.with_labels(sem, ins, parts)
    return replace(scan, category=labels.get("category") or scan.category)


# ----------------------------------------------------------------------------------------- folders


def load_partnete(folder: Path, point_limit: int = DEFAULT_POINT_LIMIT) -> Scan:
    """A PartNet-Ensembled shape folder: pc.ply + label.npy; the category is the parent folder's
    name when it is a PartNet-Ensembled category (its parts come from the official list)."""
    labels = read_label_npy(folder / "label.npy")
    header, v = read_ply_vertices(folder / "pc.ply")
    xyz = _field(v, ("x", "y", "z"))
    if xyz is None:
        raise ScanError(f"{folder / 'pc.ply'}: the PLY vertices have no x, y, z properties")
    sem = np.asarray(labels["semantic_seg"]).reshape(-1)
    ins = np.asarray(labels.get("instance_seg", np.full(sem.shape, -1))).reshape(-1)
    if len(sem) != len(xyz) or len(ins) != len(xyz):
        raise ScanError(f"{folder / 'label.npy'}: {len(sem):,} labels for the {len(xyz):,} points of pc.ply; the two files do not belong together")
    meta = partnete_meta()
    category = labels.get("category") or (folder.parent.name if folder.parent.name in meta else None)
    parts = tuple(labels.get("parts") or meta.get(category, ()))
    return make_scan(xyz, _ply_colors(v), _field(v, NORMAL_NAMES), sem, ins, parts, category,
                     source=folder, point_limit=point_limit)


def _load_mesh(path: Path, point_limit: int, dense_mesh: bool = False) -> Scan:
    from pipeline.mesh_scan import load_mesh

    return load_mesh(path, point_limit, points=None, size=None) if dense_mesh else load_mesh(path, point_limit)


def _load_partnet_mobility(folder: Path, point_limit: int, dense_mesh: bool = False) -> Scan:
    from pipeline.partnet_mobility import load_partnet_mobility

    return load_partnet_mobility(folder, point_limit, points=None, size=None) if dense_mesh else load_partnet_mobility(folder, point_limit)


def folder_kind(folder: Path) -> str | None:
    """'partnet-mobility', 'partnet-ensembled', or None for a folder that is neither."""
    if (folder / "result.json").is_file() and (folder / "textured_objs").is_dir():
        return "partnet-mobility"
    if (folder / "pc.ply").is_file() and (folder / "label.npy").is_file():
        return "partnet-ensembled"
    return None


# ------------------------------------------------------------------------------------------ entry

LOADERS: dict[str, Callable[[Path, int], Scan]] = {
    ".ply": load_ply, ".pcd": load_pcd, ".npz": load_npz,
    **{ext: load_xyz for ext in (".xyz", ".txt", ".pts", ".xyzrgb", ".xyzn")},
    **{ext: _load_mesh for ext in MESH_EXTENSIONS},
}
FOLDER_LOADERS: dict[str, Callable[[Path, int], Scan]] = {
    "partnet-mobility": _load_partnet_mobility, "partnet-ensembled": load_partnete,
}
SUPPORTED = tuple(LOADERS)


def _one_line(exc: BaseException, limit: int = 160) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load_scan(path: str | Path, point_limit: int = DEFAULT_POINT_LIMIT, display_name: str | None = None,
              up: str = "y", dense_mesh: bool = False) -> Scan:
    """Any supported scan file or shape folder as a Scan, turned so that the file's `up` axis
    (pipeline.orientation.UP_AXES) becomes +y; bad input raises ScanError (one line).

    A mesh (or PartNet-Mobility shape) becomes a virtual scan of pipeline.mesh_scan.FUSED_POINTS
    points; with `dense_mesh`, of `point_limit` points, its views rendered large enough for them
    (`partslip import --point-limit`: 1M-point scans of a mesh, issue 14).

    `display_name` (e.g. the browser's name of an uploaded temporary file) replaces the path in
    every message, so the user reads the name of their own file; scan.source stays the path."""
    path = Path(path)
    with renamed_errors(path, display_name), np.errstate(all="ignore"):  # bad numbers get our message, not numpy's warnings
        rotation = up_rotation(up)
        return reorient(_load_scan(path, point_limit, dense_mesh), rotation)


@contextmanager
def renamed_errors(path: str | Path, display_name: str | None):
    """Messages are built with the path; this puts the user's name of the file in its place (and
    names files beside it, such as an NPZ's .json, by their own name without the folder)."""
    try:
        yield
    except PartslipError as exc:
        folder = str(Path(path).parent) + "/"
        if display_name is None or (str(path) not in str(exc) and folder not in str(exc)):
            raise
        raise type(exc)(str(exc).replace(str(path), display_name).replace(folder, "")) from None


def _load_scan(path: Path, point_limit: int, dense_mesh: bool = False) -> Scan:
    path = Path(path)
    if point_limit < 1:
        raise ScanError(f"{path}: point limit {point_limit} must be at least 1")
    if path.is_dir():
        kind = folder_kind(path)
        if kind is None:
            raise ScanError(f"{path}: is a folder but neither a PartNet-Mobility shape (result.json + textured_objs/) nor a PartNet-Ensembled shape (pc.ply + label.npy)")
        loader, what = FOLDER_LOADERS[kind], f"a {kind} folder"
    else:
        if not path.exists():
            raise ScanError(f"{path}: no such file or folder; check the path")
        suffix = path.suffix.lower()
        if suffix not in LOADERS:
            raise ScanError(f"{path}: unknown extension {suffix or '(none)'!r}; supported: {', '.join(SUPPORTED)} or a shape folder")
        if path.stat().st_size == 0:
            raise ScanError(f"{path}: the file is empty (0 bytes)")
        loader, what = LOADERS[suffix], f"a {suffix[1:].upper()} file"
    try:
        if dense_mesh and loader in (load_ply, _load_mesh, _load_partnet_mobility):
            return loader(path, point_limit, dense_mesh=True)
        return loader(path, point_limit)
    except (PartslipError, ImportError):  # an ImportError is a broken install, not a bad file
        raise
    except MemoryError:
        raise ScanError(f"{path}: too large to load in memory; lower the point limit or split the file") from None
    except Exception as exc:  # noqa: BLE001 - bad bytes must give a ScanError, never a traceback
        raise ScanError(f"{path}: cannot be read as {what} ({type(exc).__name__}: {_one_line(exc)}); check that the file is complete and really is that format") from None
