"""Copies of labeled scans as real users bring them: z-up, arbitrarily rotated, without normals, 10k points.

Used by the tests and to measure the detector's robustness (issue 11):

    python -m tests.copies --data ../shared/data/fused --split dev --kind zup --out /tmp/zup
    partslip eval --split dev --train ../shared/data/fused --data /tmp/zup --detector prototype --shots 8 --seeds 0 1 2

Each copy is a labeled-scan NPZ + JSON with the same stem, so the dev split's ids still name it.
"""

from __future__ import annotations

import argparse
import json
import zlib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

KINDS = ("canonical", "zup", "rotated", "nonormals", "10k")
Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # y (PartNet's up) -> z


def random_rotation(seed: int) -> np.ndarray:
    """A uniformly random rotation (3, 3), seeded."""
    return Rotation.random(random_state=seed).as_matrix()


def copy_arrays(arrays: dict[str, np.ndarray], kind: str, seed: int = 0) -> dict[str, np.ndarray]:
    """The NPZ arrays (xyz, rgb, normal, sem, ins) of one copy of `kind`."""
    out = {k: v for k, v in arrays.items() if k in ("xyz", "rgb", "normal", "sem", "ins")}
    if kind in ("zup", "rotated"):
        rot = Z_UP if kind == "zup" else random_rotation(seed)
        out["xyz"] = (out["xyz"].astype(np.float64) @ rot.T).astype(np.float32)
        if "normal" in out:
            out["normal"] = (out["normal"].astype(np.float64) @ rot.T).astype(np.float32)
    elif kind == "nonormals":
        out.pop("normal", None)
    elif kind == "10k":
        n = out["xyz"].shape[0]
        keep = np.sort(np.random.default_rng(seed).choice(n, size=min(10_000, n), replace=False))
        out = {k: v[keep] for k, v in out.items()}
    elif kind != "canonical":
        raise ValueError(f"unknown copy kind {kind!r}; one of {', '.join(KINDS)}")
    return out


def write_copy(src: Path, out_dir: Path, kind: str) -> Path:
    """Copy one labeled-scan NPZ (+ JSON) into `out_dir`, seeded by its stem."""
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    target = out_dir / src.name
    np.savez(target, **copy_arrays(arrays, kind, seed=zlib.crc32(src.stem.encode())))
    meta = json.loads(src.with_suffix(".json").read_text())
    meta["source"] = f"{meta.get('source', src.name)} ({kind} copy)"
    target.with_suffix(".json").write_text(json.dumps(meta))
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--kind", required=True, choices=KINDS)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--split", choices=("dev",), default=None, help="only the dev split's test ids")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    stems = None
    if args.split:
        from pipeline.protocol import load_dev_split

        stems = {i for v in load_dev_split().values() for i in v["test"]}
    files = [p for p in sorted(args.data.glob("*.npz")) if stems is None or p.stem in stems]
    for src in files:
        write_copy(src, args.out, args.kind)
    print(f"wrote {len(files)} {args.kind} copies to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
