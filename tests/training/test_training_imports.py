"""No training module takes part in an import cycle, counting the imports inside functions
too: a cycle hidden in a function works only while the import order happens to allow it, and
it makes the two modules one concept split across two files."""

from __future__ import annotations

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def imported_modules(path: Path, package: str) -> set[str]:
    """The modules of ``package`` that ``path`` imports anywhere in its body."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            # ``from training import ddp`` imports the module training.ddp
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in found if m.startswith(f"{package}.")}


def import_graph(package: str) -> dict[str, set[str]]:
    modules = {
        ".".join(p.relative_to(ROOT).with_suffix("").parts): p
        for p in sorted((ROOT / package).rglob("*.py"))
        if p.name != "__init__.py"
    }
    return {name: imported_modules(path, package) & set(modules) for name, path in modules.items()}


def cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle of ``graph`` (its modules, the first repeated at the end), or []."""
    try:
        tuple(TopologicalSorter(graph).static_order())
    except CycleError as exc:
        return list(exc.args[1])
    return []


def test_the_cycle_finder_sees_a_function_level_import(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("from pkg.b import f\n")
    (pkg / "b.py").write_text("def f():\n    from pkg import a\n")
    graph = {
        f"pkg.{p.stem}": imported_modules(p, "pkg") & {"pkg.a", "pkg.b"} for p in pkg.glob("*.py")
    }
    assert sorted(set(cycle(graph))) == ["pkg.a", "pkg.b"]


def test_no_training_module_takes_part_in_an_import_cycle() -> None:
    graph = import_graph("training")
    assert graph.get("training.checkpoint")
    assert cycle(graph) == []
