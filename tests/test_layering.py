"""The pipeline is the library under the app: no pipeline module imports from app (HACKING.md)."""

import ast
from pathlib import Path

PIPELINE = Path(__file__).resolve().parent.parent / "pipeline"


def _imported_modules(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_no_pipeline_module_imports_the_app():
    offenders = {
        str(path.relative_to(PIPELINE.parent)): sorted(m for m in _imported_modules(path) if m == "app" or m.startswith("app."))
        for path in sorted(PIPELINE.rglob("*.py"))
    }
    offenders = {path: mods for path, mods in offenders.items() if mods}
    assert offenders == {}
