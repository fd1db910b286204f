"""Issue 15's structure, kept: no function over 60 lines in the filter core, the vision code,
the pipeline and the offline run (a long function there hid equations and stages before)."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "fiducial_ins_ros"
CHECKED = [PACKAGE / "core", PACKAGE / "vision", PACKAGE / "pipeline.py", PACKAGE / "offline.py"]
MAX_LINES = 60


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


def test_no_function_over_60_lines():
    files = [f for p in CHECKED for f in (sorted(p.rglob("*.py")) if p.is_dir() else [p])]
    assert len(files) > 20
    long = [f"{f.relative_to(PACKAGE)}:{line} {name} ({n} lines)"
            for f in files for name, line, n in _functions(f) if n > MAX_LINES]
    assert not long, "functions over 60 lines: " + ", ".join(long)
