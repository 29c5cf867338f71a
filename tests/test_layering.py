"""The import structure of the whole project, read from the source (README.md, "Layers").

- Module-level imports only point down the layers: the bottom (tahsc.vocabulary, tahsc.files),
  the rig's interface (rig.interface, rig.camera.task_image), the leaves (controller, subjects,
  analysis), the rig (simulator, devices, assembly), the engines (protocol, simstudy), the faces
  (study).
- No module-level import cycle between the project's modules.
- A function-level import defers something heavy for start-up time (torch, matplotlib,
  statsmodels, scipy, streamlit, tqdm, h5py; and numpy, pandas, SQLAlchemy, OpenCV, which
  `tahsc --help` does not load, so that it answers in about 0.3 s) or optional (a device module,
  pyserial), directly or through the module it imports: checked on the module-level import
  graph, so a deferral that defers nothing fails here.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {
    "tahsc": "tahsc",
    "controller": "tahsc.controller",
    "rig": "tahsc.rig",
    "subjects": "tahsc.subjects",
    "protocol": "tahsc.protocol",
    "analysis": "tahsc.analysis",
    "simstudy": "tahsc.simstudy",
    "study": "tahsc.study",
}
HEAVY = (
    "torch",
    "matplotlib",
    "statsmodels",
    "scipy",
    "streamlit",
    "tqdm",
    "h5py",
    "numpy",
    "pandas",
    "sqlalchemy",
    "cv2",
)
OPTIONAL = (
    "serial",
    "tahsc.rig.touch",
    "tahsc.rig.dobot",
    "tahsc.rig.realtime",
    "tahsc.rig.real",
    "tahsc.rig.emulated",
    "tahsc.rig.camera.webcam",
    "tahsc.rig.camera",
)


def _module_of(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = [FOLDERS[rel.parts[0]], *rel.parts[1:]]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def modules() -> dict[str, Path]:
    return {_module_of(p): p for folder in FOLDERS for p in sorted((ROOT / folder).rglob("*.py"))}


def _resolve(name: str, imported: list[str]) -> list[str]:
    """`from name import a, b`: the submodules name.a when they are modules, else name."""
    subs = [f"{name}.{a}" for a in imported if f"{name}.{a}" in modules()]
    return subs if subs else [name]


def _targets(node: ast.stmt, module: str) -> list[str]:
    """The modules an import statement in `module` names (relative ones resolved)."""
    if isinstance(node, ast.ImportFrom):
        base = node.module or ""
        if node.level:
            package = module if modules()[module].name == "__init__.py" else module.rpartition(".")[0]
            for _ in range(node.level - 1):
                package = package.rpartition(".")[0]
            base = f"{package}.{base}" if base else package
        return _resolve(base, [a.name for a in node.names])
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    return []


def _is_type_checking(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


@cache
def top_level_imports(module: str) -> tuple[str, ...]:
    """What `module` imports when it is imported (its body, try/except included; not under
    `if TYPE_CHECKING:`, not inside functions)."""
    tree = ast.parse(modules()[module].read_text(), filename=str(modules()[module]))
    out: list[str] = []

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if _is_type_checking(node):
                continue
            out.extend(_targets(node, module))
            if isinstance(node, (ast.Try, ast.If)):
                visit(node.body)
                visit(node.orelse)
                for h in getattr(node, "handlers", []):
                    visit(h.body)

    visit(tree.body)
    return tuple(out)


def with_parent(module: str) -> tuple[str, ...]:
    """`top_level_imports` plus the package: importing a submodule runs its package first."""
    parent = module.rpartition(".")[0]
    return top_level_imports(module) + ((parent,) if parent in modules() else ())


def project(name: str) -> str | None:
    """The project module `name` is, or is inside (None for third-party)."""
    while name:
        if name in modules():
            return name
        name = name.rpartition(".")[0]
    return None


def layer(module: str) -> int:
    if module in ("tahsc", "tahsc.vocabulary", "tahsc.files"):
        return 0
    if module in ("tahsc.rig.interface", "tahsc.rig.camera.task_image"):
        return 1
    package = module.split(".")[1]
    if module == "tahsc.rig.camera":  # its body imports only task_image (the webcam on first use)
        return 1
    return {"controller": 2, "subjects": 2, "analysis": 2, "rig": 3, "protocol": 4, "simstudy": 4, "study": 5}[package]


def test_the_scan_sees_the_project() -> None:
    assert len(modules()) > 120
    assert "tahsc.protocol.engine" in modules() and "tahsc.vocabulary" in modules()
    assert "tahsc.rig.interface" in top_level_imports("tahsc.controller.episode")


def test_module_level_imports_only_point_down() -> None:
    up = []
    for module in modules():
        for target in map(project, top_level_imports(module)):
            if target is None or target == module:
                continue
            same_package = target.split(".")[:2] == module.split(".")[:2]
            if not same_package and layer(target) >= layer(module):
                up.append(f"{module} -> {target}")
            if same_package and layer(target) > layer(module):
                up.append(f"{module} -> {target}")
    assert up == []


def test_no_module_level_import_cycle() -> None:
    graph = {m: sorted({t for t in map(project, with_parent(m)) if t and t != m}) for m in modules()}
    # Tarjan's strongly connected components
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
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
            # a package and the submodules its __init__ re-exports form a benign loop
            if len(comp) > 1 and not all(c.startswith(min(comp, key=len)) for c in comp):
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            strong(v)
    assert cycles == []


@cache
def loads_heavy_or_optional(name: str) -> bool:
    """Whether importing `name` loads a heavy or optional module (through module-level imports)."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        n = todo.pop()
        if any(n == h or n.startswith(h + ".") for h in HEAVY + OPTIONAL):
            return True
        m = project(n)
        if m is None or m in seen:
            continue
        seen.add(m)
        todo.extend(with_parent(m))
    return False


def test_every_function_level_import_defers_something_heavy_or_optional() -> None:
    needless = []
    count = 0
    for module, path in modules().items():
        for fn in ast.walk(ast.parse(path.read_text())):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                for target in _targets(node, module) if isinstance(node, (ast.Import, ast.ImportFrom)) else []:
                    count += 1
                    if not loads_heavy_or_optional(target):
                        needless.append(f"{path.relative_to(ROOT)}:{node.lineno} {target}")
    assert count > 10  # the scan sees them
    assert needless == []
