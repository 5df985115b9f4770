"""The import rule: the shared CAN layer imports nothing of the project above it; the firmware
and the plant emulator import only that layer and themselves; hil orchestrates. Checked on the
source (every import statement, also inside functions)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PROJECT = ("canlayer", "firmware", "plant_emulator", "hil")
ALLOWED = {
    "canlayer": {"canlayer"},
    "firmware": {"firmware", "canlayer"},
    "plant_emulator": {"plant_emulator", "canlayer"},
    "hil": set(PROJECT),
}


def project_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, top-level package)`` of every import of a project package in ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif isinstance(node, ast.ImportFrom):  # relative: stays inside its own package
            continue
        else:
            continue
        out += [(node.lineno, n.split(".")[0]) for n in names if n.split(".")[0] in PROJECT]
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_packages_import_only_downwards(package: str) -> None:
    bad = [f"{p.relative_to(REPO)}:{line}: imports {top}"
           for p in sorted((REPO / package).rglob("*.py"))
           for line, top in project_imports(p) if top not in ALLOWED[package]]
    assert bad == []


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("def f():\n    from hil.config import RunConfig\n    import plant_emulator\n")
    assert project_imports(f) == [(2, "hil"), (3, "plant_emulator")]
