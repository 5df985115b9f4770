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
    f.write_text("def f():\n    from hil.run.config import RunConfig\n    import plant_emulator\n")
    assert project_imports(f) == [(2, "hil"), (3, "plant_emulator")]


# ---------------------------------------------------------------------------- no import cycle
SOURCE_ROOTS = (*PROJECT, "tools")


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph(root: Path, tops: tuple[str, ...]) -> dict[str, set[str]]:
    """Module -> the project modules it imports, every import statement counted (module level
    and inside functions: a function-local import is a cycle put off, not removed). An import
    is an edge to the module it names (``from a.b import c``: ``a.b.c`` if that is a module,
    else ``a.b``); the packages Python runs on the way (``a``) are not edges, as in every
    import-graph tool."""
    files = {module_name(p, root): p for top in tops for p in sorted((root / top).rglob("*.py"))}
    packages = {m for m, p in files.items() if p.name == "__init__.py"}

    def resolve(name: str) -> list[str]:
        parts = name.split(".")
        found = [".".join(parts[:i]) for i in range(len(parts), 0, -1)
                 if ".".join(parts[:i]) in files]
        return found[:1]

    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        base = mod.split(".") if mod in packages else mod.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    anchor = base[:len(base) - node.level + 1]
                    stem = ".".join(anchor + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                # `from pkg import mod` imports the module pkg.mod; `from mod import name` mod
                targets = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in files else stem
                           for a in node.names]
            for t in targets:
                graph[mod].update(m for m in resolve(t) if m != mod)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_anywhere_in_the_project() -> None:
    import sys

    sys.setrecursionlimit(10_000)
    assert cycles(import_graph(REPO, SOURCE_ROOTS)) == []


def test_the_cycle_check_finds_a_cycle_through_a_function_local_import(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..c import g\n")
    (pkg / "c.py").write_text("import pkg.a\n")
    (pkg / "d.py").write_text("from pkg import c\n")
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg.d"] == {"pkg.c"}
    assert cycles(graph) == [["pkg.a", "pkg.c", "pkg.sub.b"]]


# ---------------------------------------------------------------------------- target names
def target_literals(path: Path, names: set[str]) -> list[int]:
    """Lines of ``path`` holding a string literal that is a built-in target's name."""
    return sorted({n.lineno for n in ast.walk(ast.parse(path.read_text(), filename=str(path)))
                   if isinstance(n, ast.Constant) and isinstance(n.value, str)
                   and n.value in names})


def target_rooms(names: set[str]) -> set[Path]:
    rooms = {REPO / top / t for top in ("firmware", "plant_emulator", "hil") for t in names}
    return rooms | {REPO / "hil" / "targets.py"}


def test_no_target_is_named_outside_its_own_folders_and_the_target_table() -> None:
    """The platform knows targets only through the table: a new target touches its own
    folders and the table, nothing else."""
    from hil.targets import BUILTIN

    names = set(BUILTIN)
    rooms = target_rooms(names)
    bad = [f"{p.relative_to(REPO)}:{line}"
           for top in SOURCE_ROOTS for p in sorted((REPO / top).rglob("*.py"))
           if not any(p == r or r in p.parents for r in rooms)
           for line in target_literals(p, names)]
    assert bad == []


def test_the_target_name_check_sees_a_literal(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text('A = {"etb": 1}\nB = "etbx"\ndef f(t="winch"):\n    return t\n')
    assert target_literals(f, {"etb", "winch"}) == [1, 3]
