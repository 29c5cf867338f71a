"""`analysis/` reads tables, not engine state: it imports none of subjects, protocol, controller,
rig or study, and it never touches pyplot's global state (figures are built as `Figure`s)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "analysis"
FORBIDDEN = {"subjects", "protocol", "controller", "rig", "study", "torch"}
# files of this package written by other parts of the project (not the report pipeline)
NOT_OURS = {"sim_curves.py"}


def imported(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_analysis_imports_only_down():
    files = sorted(PACKAGE.glob("*.py"))
    assert len(files) >= 15
    offenders = {
        f.name: sorted(n for n in imported(f) if n.removeprefix("tahsc.").split(".")[0] in FORBIDDEN) for f in files
    }
    assert {k: v for k, v in offenders.items() if v} == {}


def test_report_pipeline_does_not_use_pyplot():
    users = {f.name for f in PACKAGE.glob("*.py") if f.name not in NOT_OURS and "matplotlib.pyplot" in imported(f)}
    assert users == set()
