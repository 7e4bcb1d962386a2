"""Imports only point down the package table of the architecture (schemas at the bottom)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "schemas": set(),
    "rigs": {"schemas"},
    "recorder": {"schemas", "rigs"},
    "labeling": {"schemas"},
    "training": {"schemas", "labeling"},
    "replay": {"schemas", "rigs", "recorder", "labeling", "training"},
}


def _upward_imports() -> list[str]:
    found = []
    for package, allowed in ALLOWED.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                names: list[str] = []
                if isinstance(node, ast.Import):
                    names = [a.name.split(".")[0] for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module.split(".")[0]]
                for target in names:
                    if target in ALLOWED and target != package and target not in allowed:
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno}: imports {target}")
    return found


def test_imports_point_down_the_package_table() -> None:
    assert _upward_imports() == []


def test_training_uses_only_the_dataset_contract_of_labeling() -> None:
    offenders = []
    for path in sorted((ROOT / "training").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            module = node.module if isinstance(node, ast.ImportFrom) else None
            if (module or "").startswith("labeling") and module != "labeling.contract":
                offenders.append(f"{path.relative_to(ROOT)}: {module}")
    assert offenders == []


# -- one house: the shape every module keeps ------------------------------------------------------

PACKAGES = tuple(ALLOWED)


def _python_files() -> list[Path]:
    roots = [*PACKAGES, "bench", "tests"]
    return sorted(
        p
        for root in roots
        for p in (ROOT / root).rglob("*.py")
        if not p.name.endswith("_pb2.py") and ".venv" not in p.parts
    )


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported_modules(path: Path, known: set[str]) -> set[str]:
    """The project modules ``path`` imports, at module level or inside functions."""
    found: set[str] = set()
    package = _module_name(path).rsplit(".", 1)[0] if path.name != "__init__.py" else None
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        candidates: list[str] = []
        if isinstance(node, ast.Import):
            candidates = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level and package:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            candidates = [base, *(f"{base}.{a.name}" for a in node.names)]
        for name in candidates:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def _cycles() -> list[list[str]]:
    files = {
        _module_name(p): p
        for package in PACKAGES
        for p in (ROOT / package).rglob("*.py")
        if not p.name.endswith("_pb2.py")
    }
    known = set(files)
    graph = {m: _imported_modules(p, known) - {m} for m, p in files.items()}
    # a module importing a package imports its __init__, not its siblings: drop package edges
    # from a package's own modules to the package itself (``from rigs.sim import X`` in rigs/sim/)
    for m in graph:
        graph[m] = {t for t in graph[m] if not m.startswith(t + ".")}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_module_takes_part_in_an_import_cycle() -> None:
    assert _cycles() == []


def test_no_class_name_is_defined_in_two_modules() -> None:
    where: dict[str, list[str]] = {}
    for p in _python_files():
        for node in ast.parse(p.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.ClassDef):
                where.setdefault(node.name, []).append(str(p.relative_to(ROOT)))
    assert {name: files for name, files in where.items() if len(files) > 1} == {}
