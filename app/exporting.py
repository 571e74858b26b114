"""Export actions, mixed into app.controller.Controller: write a scan's working labels into the
project (label.npy, PLY, label JSON, COCO boxes with their view images) or hand them to the
browser as one file. No GUI code."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.errors import ScanError


class ExportActions:
    """Needs `self.registry` and `self.scene_for` from the Controller."""

    def export(self, out_dir: Path, keys: list[str]) -> list[Path]:
        """Write label.npy, PLY and label JSON (original coordinates) plus the COCO boxes and the
        view images they refer to, for each scan with its current working labels; every file written."""
        from pipeline.boxes import write_coco
        from pipeline.export import export_all

        written: list[Path] = []
        for key in keys:
            scan = self.registry.get(key).labeled_scan()
            stem = Path(key).stem
            written += export_all(scan, out_dir / stem)
            boxes = write_coco(scan, self.scene_for(key).views, out_dir, stem=stem)
            written += [out_dir / image["file_name"] for image in json.loads(boxes.read_text())["images"]]
            written.append(boxes)
        return written

    def download(self, keys: list[str], fmt: str, zip_name: str | None = None) -> tuple[str, bytes, int]:
        """The working labels of `keys` in `fmt` (pipeline.export.FORMATS) as one file for the
        browser: (file name, bytes, files inside). One file stays itself; more become a zip."""
        import io
        import tempfile
        import zipfile

        from pipeline.export import export_scan

        if not keys:
            raise ScanError("no scan loaded: pick a scan first, then Download")
        suffix = {"label.npy": "_label.npy", "ply": ".ply", "json": "_labels.json", "npz": ".npz"}[fmt]
        with tempfile.TemporaryDirectory() as tmp:
            files: list[Path] = []
            for key in keys:
                files += export_scan(self.registry.get(key).labeled_scan(), Path(tmp) / (Path(key).stem + suffix), fmt)
            if len(files) == 1 and zip_name is None:
                return files[0].name, files[0].read_bytes(), 1
            buffer = io.BytesIO()
            with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as z:
                for f in files:
                    z.write(f, f.name)
            name = zip_name or f"{Path(keys[0]).stem}_{fmt.replace('.', '_')}.zip"
            return name, buffer.getvalue(), len(files)
