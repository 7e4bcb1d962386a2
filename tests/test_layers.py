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
