"""`subjects/` sits below protocol/analysis/study and beside controller/rig: it imports none of
them, and it never deserialises policy bytes (no pickle, no torch)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "subjects"
FORBIDDEN = {
    "controller",
    "rig",
    "protocol",
    "analysis",
    "study",
    "torch",
    "pickle",
    "dill",
    "cloudpickle",
    "joblib",
    "shelve",
    "marshal",
}


def top(module: str) -> str:
    """The package a module belongs to: the part after tahsc. for the project's own."""
    parts = module.split(".")
    return parts[1] if parts[0] == "tahsc" and len(parts) > 1 else parts[0]


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {top(alias.name) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(top(node.module))
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "__import__":
            names.add("__import__")
    return names


def test_subjects_imports_nothing_above_or_beside_it_and_nothing_that_unpickles() -> None:
    files = sorted(PACKAGE.glob("*.py"))
    assert len(files) >= 10
    offenders = {f.name: sorted(imported_modules(f) & (FORBIDDEN | {"__import__"})) for f in files}
    assert {k: v for k, v in offenders.items() if v} == {}
