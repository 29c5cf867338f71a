"""The rig's layering (docs/rig.md, "Rig assembly"): protocol/ loads no device module (the
devices are optional dependencies: libHD, a serial port, a webcam), and rig/ imports nothing of
the layers above it (protocol/, simstudy/, analysis/, study/)."""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import tahsc.protocol
import tahsc.rig

DEVICE_MODULES = (
    "tahsc.rig.touch",
    "tahsc.rig.dobot",
    "tahsc.rig.realtime",
    "tahsc.rig.real",
    "tahsc.rig.emulated",
    "tahsc.rig.camera.webcam",
    "tahsc.rig.check",
    "serial",
)
"""Module name prefixes that drive or open a device (or the driver's pyserial). rig.camera itself is
not one: its task_image module is file handling, and the webcam loads on first use."""

ABOVE_RIG = ("tahsc.protocol", "tahsc.simstudy", "tahsc.analysis", "tahsc.study")


def _is_device(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in DEVICE_MODULES)


def test_the_device_prefixes_name_real_modules():
    """A renamed device module would make the import test below pass vacuously."""
    import importlib.util

    for name in DEVICE_MODULES:
        assert importlib.util.find_spec(name) is not None, name


def test_no_protocol_module_loads_a_device_module():
    modules = sorted(f"tahsc.protocol.{m.name}" for m in pkgutil.iter_modules(tahsc.protocol.__path__))
    assert "tahsc.protocol.participant" in modules and "tahsc.protocol.engine" in modules
    code = (
        "import importlib, json, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert "tahsc.rig.assembly" in loaded  # the participant's rig is assembled in rig/ ...
    assert [m for m in loaded if _is_device(m)] == []  # ... without loading a device


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            names.append("." * node.level + (node.module or ""))
    return names


def test_rig_imports_nothing_from_the_layers_above():
    root = Path(tahsc.rig.__file__).parent
    files = sorted(root.rglob("*.py"))
    assert root / "assembly.py" in files and root / "dobot" / "slave.py" in files
    bad = []
    for path in files:
        for name in _imports(path):
            generic = name.split(".")[0] in ("protocol", "simstudy", "analysis", "study")
            if generic or name.startswith(".") or any(name == m or name.startswith(m + ".") for m in ABOVE_RIG):
                bad.append(f"{path.relative_to(root)}: {name}")
    assert bad == []
