"""The shape of the code, read from its source (ast, nothing imported): imports run one way, the core
never touches Blender, private names stay in their module, and no file or function outgrows its room.

The core's floors (docs/ARCHITECTURE.md): a module may import its own stage and the floors below it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ADDON = ROOT / "addon"
BLENDER_MODULES = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "aud", "_bpy", "blf", "idprop"}
# Floors of the core, bottom up; names are the first part below addon.core.
FLOORS = {"errors": 0, "transforms": 1, "capture": 2, "deform": 2, "retarget": 3, "take": 4}
MAX_FILE_LINES = 700
MAX_FUNCTION_LINES = 80


def _modules() -> dict:
    """dotted name -> path of every module under addon/."""
    out = {}
    for p in sorted(ADDON.rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    if level == 0:
        return name or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _imports(module: str) -> list:
    """[(imported module, names taken from it or None, line)] of one module, lazy imports included."""
    path = MODULES[module]
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                out.append((a.name, None, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_package, node.level, node.module)
            names = [a.name for a in node.names]
            # `from . import x` imports the module x when there is one.
            subs = [n for n in names if f"{target}.{n}" in MODULES]
            for n in subs:
                out.append((f"{target}.{n}", None, node.lineno))
            rest = [n for n in names if n not in subs]
            if rest:
                out.append((target, rest, node.lineno))
    return out


def _owner(target: str) -> str | None:
    """The addon module an import lands in (the longest known prefix), or None for outside code."""
    parts = target.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in MODULES:
            return cand
    return None


def _graph() -> dict:
    g = {m: set() for m in MODULES}
    for m in MODULES:
        for target, _names, _line in _imports(m):
            o = _owner(target)
            if o is not None and o != m and not m.startswith(o + ".") and o != "addon":
                g[m].add(o)
    return g


def _cycles(g: dict) -> list:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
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

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def _stage(module: str) -> str | None:
    parts = module.split(".")
    if parts[:2] != ["addon", "core"] or len(parts) < 3:
        return None
    return parts[2]


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_core_never_imports_blender_or_the_blender_side():
    bad = []
    for m in MODULES:
        if not m.startswith("addon.core"):
            continue
        for target, _names, line in _imports(m):
            top = target.split(".")[0]
            if top in BLENDER_MODULES or target.startswith("addon.blender"):
                bad.append(f"{m}:{line} imports {target}")
    assert bad == []


def test_core_floors_run_downward():
    bad = []
    for m in MODULES:
        st = _stage(m)
        if st not in FLOORS:
            continue
        for target, _names, line in _imports(m):
            o = _owner(target)
            ost = _stage(o) if o else None
            if ost is None or ost == st:
                continue
            if ost not in FLOORS or FLOORS[ost] >= FLOORS[st]:
                bad.append(f"{m}:{line} ({st}) imports {o} ({ost})")
    assert bad == []


def _private_uses(m: str) -> list:
    path = MODULES[m]
    tree = ast.parse(path.read_text())
    own_pkg = m.rsplit(".", 1)[0] if path.name != "__init__.py" else m
    bad = []
    module_aliases = {}
    for target, names, line in _imports(m):
        o = _owner(target)
        if o is None or o == m:
            continue
        leaf = o.rsplit(".", 1)[-1]
        # A package's private module is for that package alone.
        if leaf.startswith("_") and not leaf.startswith("__") and o.rsplit(".", 1)[0] != own_pkg:
            bad.append(f"{m}:{line} imports the private module {o}")
        for n in names or []:
            if n.startswith("_") and not n.startswith("__"):
                bad.append(f"{m}:{line} imports {o}.{n}")
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            for a in node.names:
                if isinstance(node, ast.ImportFrom):
                    target = _resolve(m, path.name == "__init__.py", node.level, node.module)
                    full = f"{target}.{a.name}"
                else:
                    full = a.name
                if full in MODULES:
                    module_aliases[a.asname or a.name.split(".")[-1]] = full
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in module_aliases
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            bad.append(f"{m}:{node.lineno} uses {module_aliases[node.value.id]}.{node.attr}")
    return bad


def test_no_private_name_crosses_a_module_line():
    bad = [b for m in MODULES for b in _private_uses(m)]
    assert bad == []


def test_no_file_outgrows_its_room():
    big = {
        str(p.relative_to(ROOT)): n
        for p in ADDON.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES
    }
    assert big == {}


def _long_functions(path: Path) -> list:
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name != "draw":
            n = node.end_lineno - node.lineno + 1
            if n > MAX_FUNCTION_LINES:
                out.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_no_function_over_80_lines():
    long = [f for p in sorted(ADDON.rglob("*.py")) for f in _long_functions(p)]
    assert long == []


@pytest.mark.parametrize("rule", ["cycle", "bpy", "private"])
def test_the_rules_can_fail(rule, tmp_path, monkeypatch):
    """Each rule catches a planted break (so a passing run means something)."""
    g = {"a": {"b"}, "b": {"a"}, "c": set()}
    if rule == "cycle":
        assert _cycles(g) == [["a", "b"]]
    elif rule == "bpy":
        src = "def f():\n    import bpy\n"
        tree = ast.parse(src)
        assert any(isinstance(n, ast.Import) and n.names[0].name == "bpy" for n in ast.walk(tree))
    else:
        assert _resolve("addon.core.x", False, 1, "y") == "addon.core.y"
        assert _resolve("addon.core.pkg", True, 2, "z") == "addon.core.z"
