"""Convert any supported scan (PLY, PCD, XYZ/TXT, NPZ, mesh, PartNet folder) to the labeled-scan NPZ.

Writes DST.npz (unit-sphere xyz turned y-up, rgb, normal, sem/ins when labeled, center/scale and
the rotation back to the original coordinates) and DST.json (category, parts) beside it; prints
one summary line. `--up z` reads a z-up file (the glTF/Blender turn: (x, y, z) -> (x, z, -y)).
SRC may also be a folder of scans: each becomes DST/<name>.npz, with a progress bar on stderr.
"""

from __future__ import annotations

import argparse
from pathlib import Path

UP_AXES = ("y", "-y", "z", "-z", "x", "-x")  # pipeline.orientation.UP_AXES, kept import-free here


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", type=Path, help="a scan file or shape folder, or a folder of them")
    parser.add_argument("--out", type=Path, required=True,
                        help="the .npz to write (its .json goes beside it); a folder when SRC is a folder of scans")
    parser.add_argument("--point-limit", type=int, default=None,
                        help="downsample larger scans to this many points, with a notice (default: pipeline.scan.DEFAULT_POINT_LIMIT);"
                             " a mesh or PartNet-Mobility shape is scanned at this many points (views as large as that needs;"
                             " default: a 50,000-point virtual scan)")
    parser.add_argument("--up", choices=UP_AXES, default="y", help="the file's up axis; it becomes +y (default: %(default)s; write --up=-z for a negative axis)")


def run(args: argparse.Namespace) -> int:
    from pipeline.errors import ScanError
    from pipeline.evaluate import scan_files
    from pipeline.formats import folder_kind
    from pipeline.scan import DEFAULT_POINT_LIMIT

    limit = DEFAULT_POINT_LIMIT if args.point_limit is None else args.point_limit
    dense = args.point_limit is not None  # a mesh is scanned at the asked-for density
    if args.src.is_dir() and folder_kind(args.src) is None:
        from tqdm import tqdm

        if args.out.suffix.lower() == ".npz":
            raise ScanError(f"{args.out}: {args.src} is a folder of scans, so --out must be a folder (one .npz per scan)")
        sources = [p for p in scan_files(args.src) if p.is_file() or folder_kind(p) is not None]
        for src in tqdm(sources, desc="import", unit="scan"):
            _import_one(src, args.out / f"{src.stem if src.is_file() else src.name}.npz", limit, args.up, tqdm.write, dense)
        return 0
    if args.out.suffix.lower() != ".npz":
        raise ScanError(f"{args.out}: the output must end in .npz (the labeled-scan NPZ); use `partslip export` for other formats")
    _import_one(args.src, args.out, limit, args.up, print, dense)
    return 0


def _import_one(src: Path, out: Path, limit: int, up: str, say, dense: bool = False) -> None:
    from pipeline.export import export_npz
    from pipeline.formats import load_scan

    scan = load_scan(src, point_limit=limit, up=up, dense_mesh=dense)
    written = export_npz(scan, out)
    for notice in scan.notices:
        say(f"notice: {notice}")
    labels = f"labeled ({len(scan.parts)} parts: {', '.join(scan.parts)})" if scan.labeled else "unlabeled"
    turned = "" if up == "y" else f", turned {up}-up to y-up"
    say(f"{src} -> {' + '.join(str(p) for p in written)}: {scan.n:,} points, {labels}, category {scan.category or '-'}{turned}")
