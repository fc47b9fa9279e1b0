"""The core is pure Python + numpy/scipy/OpenCV: every module under addon/core imports with Blender's
modules blocked, so scripts, the CLI's checks and the tests can use it without bpy."""

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
CORE = ROOT / "addon" / "core"
BLOCKED = ("bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "aud", "_bpy")

# Walks the package (every module, not a chosen few) in a fresh interpreter where importing
# any of Blender's modules raises ImportError.
_PROBE = """
import importlib, json, pkgutil, sys
for name in {blocked!r}:
    sys.modules[name] = None
sys.path.insert(0, {root!r})
import addon.core
seen, failed = [], {{}}
for info in pkgutil.walk_packages(addon.core.__path__, "addon.core."):
    try:
        importlib.import_module(info.name)
        seen.append(info.name)
    except Exception as err:
        failed[info.name] = f"{{type(err).__name__}}: {{err}}"
leaked = sorted(m for m in {blocked!r} if sys.modules.get(m) is not None)
print(json.dumps({{"seen": seen, "failed": failed, "leaked": leaked}}))
"""


def _module_names() -> set:
    out = set()
    for p in CORE.rglob("*.py"):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.add(".".join(parts))
    return out


def test_every_core_module_imports_without_blender():
    code = _PROBE.format(blocked=BLOCKED, root=str(ROOT))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["failed"] == {}, got["failed"]
    assert got["leaked"] == []
    expected = _module_names() - {"addon.core"}
    # The walk reached every file of the package, so nothing was left untried.
    assert set(got["seen"]) == expected
    assert len(expected) >= 20
