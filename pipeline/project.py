"""A project folder: project.json settings, the scans to label, and where everything else lives.

project.json holds {"name", "detector", "categories": {category: [parts]}, "up", "rotations"}:
"up" is the scans' up axis (default "y", see pipeline.orientation) and "rotations" the per-scan
overrides {scan file name: 3x3 rotation to y-up}. It is created with defaults when absent and
rewritten atomically, so the app and the worker can read it at any time.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from pipeline.atomic import atomic_write_bytes
from pipeline.detectors import DEFAULT_SPEC
from pipeline.errors import ScanError, StoreError
from pipeline.orientation import UP_AXES, check_rotation, reorient, up_rotation
from pipeline.scan import Scan

SETTINGS_FILE = "project.json"
SKIPPED_SCAN_SUFFIXES = {".tmp", ".lock"}
CATEGORY_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 _.+-]{0,63}$")


def check_category(category: str) -> str:
    """Categories name folders (prompts/<category>/), so they must be plain, short names."""
    if not isinstance(category, str) or not CATEGORY_PATTERN.match(category) or category.endswith("."):
        raise StoreError(
            f"category {category!r} is not a valid name: use letters, digits, space, _ . + - (at most 64 characters)"
        )
    return category


def check_parts(parts: Sequence[str], where: str) -> tuple[str, ...]:
    cleaned = tuple(str(p).strip() for p in parts)
    if not cleaned or any(not p for p in cleaned):
        raise StoreError(f"{where}: the part list must name at least one part and hold no empty names")
    if len(set(cleaned)) != len(cleaned):
        raise StoreError(f"{where}: the part list {list(cleaned)} names a part twice; give each part once")
    return cleaned


def _validate(settings: object, path: Path) -> dict:
    fix = "fix or delete it (it is recreated with defaults)"
    if not isinstance(settings, dict):
        raise StoreError(f"{path}: must hold a JSON object; {fix}")
    name, detector, categories = settings.get("name"), settings.get("detector"), settings.get("categories")
    if not isinstance(name, str) or not name:
        raise StoreError(f"{path}: \"name\" must be a non-empty string; {fix}")
    if not isinstance(detector, str) or not detector:
        raise StoreError(f"{path}: \"detector\" must be a detector spec string such as \"prototype\"; {fix}")
    if not isinstance(categories, dict) or not all(
        isinstance(c, str) and isinstance(p, list) and all(isinstance(x, str) for x in p) for c, p in categories.items()
    ):
        raise StoreError(f"{path}: \"categories\" must map category names to lists of part names; {fix}")
    if settings.get("up", "y") not in UP_AXES:
        raise StoreError(f"{path}: \"up\" must be one of {', '.join(UP_AXES)}; {fix}")
    rotations = settings.get("rotations", {})
    if not isinstance(rotations, dict):
        raise StoreError(f"{path}: \"rotations\" must map scan file names to 3x3 rotations; {fix}")
    for name, r in rotations.items():
        try:
            check_rotation(r, f"{path}: the rotation of {name!r}")
        except ScanError as exc:
            raise StoreError(f"{exc}; {fix}") from None
    return settings


class Project:
    """One project folder. `settings` is the parsed project.json as of the last read or write."""

    def __init__(self, folder: Path, settings: dict) -> None:
        self.folder = folder
        self.settings = settings

    @classmethod
    def open(cls, folder: str | Path) -> Project:
        """Open `folder`, creating it and a default project.json when they are absent."""
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise StoreError(f"{folder}: is a file, not a project folder; pass the folder that holds project.json")
        path = folder / SETTINGS_FILE
        if not path.exists():
            settings = {"name": folder.resolve().name or "project", "detector": DEFAULT_SPEC, "categories": {}}
            _write(path, settings)
            return cls(folder, settings)
        return cls(folder, _read(path))

    @property
    def settings_path(self) -> Path:
        return self.folder / SETTINGS_FILE

    @property
    def name(self) -> str:
        return self.settings["name"]

    @property
    def detector(self) -> str:
        return self.settings["detector"]

    @property
    def categories(self) -> dict[str, tuple[str, ...]]:
        return {c: tuple(p) for c, p in self.settings["categories"].items()}

    def parts(self, category: str) -> tuple[str, ...] | None:
        """The category's part list as the user last set it, or None when never set."""
        parts = self.settings["categories"].get(category)
        return None if parts is None else tuple(parts)

    @property
    def scans_dir(self) -> Path:
        return self.folder / "scans"

    @property
    def store_path(self) -> Path:
        return self.folder / "store.db"

    @property
    def labels_dir(self) -> Path:
        return self.folder / "labels"

    @property
    def prompts_dir(self) -> Path:
        return self.folder / "prompts"

    @property
    def autosave_dir(self) -> Path:
        return self.folder / "autosave"

    def reload(self) -> Project:
        self.settings = _read(self.settings_path)
        return self

    def scan_paths(self) -> list[Path]:
        """Every scan under scans/: files and scan folders, sorted; sidecar .json files of NPZs skipped."""
        if not self.scans_dir.is_dir():
            return []
        paths = []
        for p in sorted(self.scans_dir.iterdir()):
            if p.name.startswith(".") or p.suffix.lower() in SKIPPED_SCAN_SUFFIXES:
                continue
            if p.suffix.lower() == ".json" and p.with_suffix(".npz").exists():
                continue
            paths.append(p)
        return paths

    def set_parts(self, category: str, parts: Sequence[str]) -> tuple[str, ...]:
        """Remember the part list of `category`; re-reads project.json first so other edits survive."""
        check_category(category)
        cleaned = check_parts(parts, f"{self.settings_path} category {category!r}")
        settings = _read(self.settings_path) if self.settings_path.exists() else dict(self.settings)
        settings["categories"] = {**settings["categories"], category: list(cleaned)}
        _write(self.settings_path, settings)
        self.settings = settings
        return cleaned

    @property
    def up(self) -> str:
        """The up axis of the project's scan files ("y" unless set)."""
        return self.settings.get("up", "y")

    def set_up(self, up: str) -> None:
        if up not in UP_AXES:
            raise StoreError(f"{self.settings_path}: up axis {up!r} is not one of {', '.join(UP_AXES)}")
        self._update(lambda settings: settings.__setitem__("up", up))

    def scan_rotation(self, name: str | Path) -> np.ndarray:
        """The rotation that turns scan `name` (its file name under scans/) y-up: the scan's own
        override when one was set, else the project's up axis."""
        r = self.settings.get("rotations", {}).get(Path(name).name)
        return up_rotation(self.up) if r is None else np.asarray(r, np.float64)

    def set_scan_rotation(self, name: str | Path, rotation: np.ndarray | None) -> None:
        """Remember the rotation of one scan (None: back to the project's up axis); atomic."""
        key = Path(name).name
        if rotation is not None:
            try:
                rotation = np.rint(check_rotation(rotation, f"rotation of {key!r}") * 1e9) / 1e9
            except ScanError as exc:
                raise StoreError(str(exc)) from None

        def change(settings: dict) -> None:
            rotations = dict(settings.get("rotations", {}))
            if rotation is None:
                rotations.pop(key, None)
            else:
                rotations[key] = rotation.tolist()
            settings["rotations"] = rotations

        self._update(change)

    def load_scan(self, path: str | Path, **kwargs) -> Scan:
        """pipeline.formats.load_scan, then the scan's rotation (scan_rotation) applied."""
        from pipeline.formats import load_scan

        return reorient(load_scan(path, **kwargs), self.scan_rotation(path))

    def _update(self, change) -> None:
        """Re-read project.json, apply `change` to it, write it atomically (other edits survive)."""
        settings = _read(self.settings_path) if self.settings_path.exists() else dict(self.settings)
        change(settings)
        _write(self.settings_path, settings)
        self.settings = settings

    def set_detector(self, spec: str) -> None:
        if not isinstance(spec, str) or not spec:
            raise StoreError(f"{self.settings_path}: a detector spec must be a non-empty string such as \"prototype\"")
        settings = _read(self.settings_path) if self.settings_path.exists() else dict(self.settings)
        settings["detector"] = spec
        _write(self.settings_path, settings)
        self.settings = settings


def _read(path: Path) -> dict:
    try:
        settings = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StoreError(f"{path}: is not valid JSON ({exc}); fix or delete it (it is recreated with defaults)") from None
    except OSError as exc:
        raise StoreError(f"{path}: cannot be read ({exc.strerror}); check its permissions") from None
    return _validate(settings, path)


def _write(path: Path, settings: dict) -> None:
    try:
        atomic_write_bytes(path, (json.dumps(settings, indent=1) + "\n").encode())
    except OSError as exc:
        raise StoreError(f"{path}: cannot be written ({exc.strerror}); check the folder's permissions") from None
