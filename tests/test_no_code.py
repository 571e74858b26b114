"""No file runs code: every .npy/.npz goes through pipeline.formats.read_arrays, which unpickles
numpy arrays and plain containers only. Each entry point gets a crafted file whose pickle would
create a marker file; the marker must never appear and the error must be one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.demo import generate
from pipeline.errors import ScanError
from pipeline.formats import PickleRefused, apply_labels, load_scan, read_arrays, read_label_npy

ROOT = Path(__file__).resolve().parents[1]


class Evil:
    """Unpickling this writes `marker`: what a crafted file would do if it were ever unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


def _evil_npy(path: Path, marker: Path, as_dict: bool = True) -> Path:
    value = {"semantic_seg": Evil(marker), "instance_seg": np.zeros(3, np.int32)} if as_dict else [Evil(marker)]
    with open(path, "wb") as f:
        np.lib.format.write_array(f, np.array(value, dtype=object), allow_pickle=True)
    return path


def _evil_npz(path: Path, marker: Path, **plain: np.ndarray) -> Path:
    np.savez(path, xyz=np.array([Evil(marker)], dtype=object), **plain)
    return path


def _one_line_naming(exc: BaseException, name: str) -> None:
    text = str(exc)
    assert "\n" not in text and name in text, text


def test_the_marker_really_is_what_unpickling_would_do(tmp_path):
    """The crafted file is a real exploit: numpy's own loader with pickles allowed runs it."""
    marker = tmp_path / "marker"
    _evil_npy(tmp_path / "x.npy", marker)
    np.load(tmp_path / "x.npy", allow_pickle=True)
    assert marker.exists()


@pytest.mark.parametrize("suffix", [".npy", ".npz"])
def test_read_arrays_refuses_pickled_objects(tmp_path, suffix):
    marker = tmp_path / "marker"
    path = _evil_npy(tmp_path / "x.npy", marker) if suffix == ".npy" else _evil_npz(tmp_path / "x.npz", marker)
    with pytest.raises(PickleRefused) as info:
        read_arrays(path, display_name="mine" + suffix)
    _one_line_naming(info.value, "mine" + suffix)
    assert str(tmp_path) not in str(info.value)
    assert not marker.exists()


def test_read_arrays_reads_plain_arrays_and_label_dicts(tmp_path):
    np.savez(tmp_path / "a.npz", xyz=np.ones((4, 3), np.float32), sem=np.arange(4))
    np.save(tmp_path / "b.npy", np.arange(5, dtype=np.int16))
    np.save(tmp_path / "label.npy", {"semantic_seg": np.arange(3), "instance_seg": np.zeros(3, np.int64)})
    assert set(read_arrays(tmp_path / "a.npz", keys=("xyz",))) == {"xyz"}  # only the keys asked for
    a = read_arrays(tmp_path / "a.npz")
    assert a["xyz"].shape == (4, 3) and a["sem"].tolist() == [0, 1, 2, 3]
    assert read_arrays(tmp_path / "b.npy")["arr_0"].dtype == np.int16
    assert read_arrays(tmp_path / "label.npy")["semantic_seg"].tolist() == [0, 1, 2]
    fortran = np.asfortranarray(np.arange(12, dtype=">f8").reshape(3, 4))
    np.save(tmp_path / "f.npy", fortran)
    np.testing.assert_array_equal(read_arrays(tmp_path / "f.npy")["arr_0"], fortran)
    with pytest.raises(ScanError, match="has no 'rgb'"):
        read_arrays(tmp_path / "a.npz", keys=("rgb",))


def test_load_scan_npz_and_partnete_folder(tmp_path):
    marker = tmp_path / "marker"
    with pytest.raises(ScanError) as info:
        load_scan(_evil_npz(tmp_path / "evil.npz", marker), display_name="upload.npz")
    _one_line_naming(info.value, "upload.npz")
    assert str(tmp_path) not in str(info.value)

    chair = generate("Chair", 0, points=2000)
    folder = tmp_path / "shape"
    from pipeline.export import export_ply

    export_ply(chair, folder / "pc.ply", label_colored=False)
    _evil_npy(folder / "label.npy", marker)
    with pytest.raises(ScanError) as info:
        load_scan(folder)
    _one_line_naming(info.value, "label.npy")
    assert not marker.exists()


def test_label_reading(tmp_path):
    marker = tmp_path / "marker"
    chair = generate("Chair", 0, points=2000)
    for as_dict in (True, False):
        path = _evil_npy(tmp_path / f"labels_{as_dict}.npy", marker, as_dict)
        with pytest.raises(ScanError) as info:
            apply_labels(chair, path)
        _one_line_naming(info.value, path.name)
        with pytest.raises(ScanError):
            read_label_npy(path)
    assert not marker.exists()


def test_store_label_file(tmp_path):
    from pipeline.store import Store

    marker = tmp_path / "marker"
    store = Store(tmp_path / "project")
    shape_id = store.push(generate("Chair", 0, points=2000), "Chair")
    label_path = store.folder / store.shape(shape_id).label_file
    label_path.unlink()
    np.savez(label_path, sem=np.array([Evil(marker)], dtype=object), ins=np.zeros(1), parts=np.array(["a"]))
    with pytest.raises(ScanError) as info:
        store.load_shape(shape_id)
    _one_line_naming(info.value, "refused")
    store.close()
    assert not marker.exists()


def test_cli_import_gives_one_error_line_and_exit_2(tmp_path):
    marker = tmp_path / "marker"
    evil = _evil_npz(tmp_path / "evil.npz", marker)
    proc = subprocess.run([sys.executable, "-m", "app.cli", "import", str(evil), "--out", str(tmp_path / "out.npz")],
                          capture_output=True, text=True, cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "evil.npz" in lines[0], proc.stderr
    assert not marker.exists() and not (tmp_path / "out.npz").exists()
