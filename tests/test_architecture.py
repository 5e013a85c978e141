"""The project's import graph, read from the source (AST, nothing imported): layers run one way.

* ``lapose/`` (the bpy-free core) never imports ``pipeline/`` or ``addon/``;
* ``addon/`` imports Blender, numpy, the standard library, itself and the core modules that
  ``lapose addon build`` vendors into it (``_lapose``), and those vendored modules are bpy-free;
* no import cycle between modules, nor between sub-packages (``lapose.model``, ``pipeline.run``, …);
* argparse only in the command line (``pipeline/cli``);
* imports sit at module top, except those of the heavy modules (torch & co, Blender, Ray, …)
  and of project modules that load one of them at import time; and the command line
  (``pipeline/cli``) imports each command's implementation inside the command, so that building
  the parser (every ``lapose`` start, ``lapose --help``) loads no numpy (docs/architecture.md).

Every import counts, also the ones inside functions.
"""
from __future__ import annotations

import ast
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from pipeline.extension import VENDORED

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lapose", "pipeline", "addon")
#: Third-party modules imported where they are used: slow to import (measured on the 2-core dev
#: machine: torch 2.6 s, ray 0.8 s, bpy 0.7 s, trimesh and matplotlib.figure 0.5 s, pycolmap 0.3 s)
#: or only present in Blender / with an optional extra.
#: pandas/pyarrow come with Ray (the optional ``ray`` extra); scipy.optimize adds 0.2 s to every command.
HEAVY = frozenset({"torch", "torchvision", "timm", "safetensors", "bpy", "bpy_extras", "mathutils", "addon_utils",
                   "ray", "pandas", "pyarrow", "pycolmap", "matplotlib", "trimesh", "pxr", "scipy"})
#: Modules whose import must stay light by contract, so they import their workers in each function.
LIGHT_BY_CONTRACT = {"pipeline.api": "``import pipeline.api`` loads no torch, bpy or cv2 (tests/test_api.py)"}
#: Modules Blender's Python offers the add-on besides the standard library.
BLENDER_MODULES = frozenset({"bpy", "bpy_extras", "mathutils", "addon_utils", "numpy"})


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module (project module resolved to the deepest existing one, else the name)
    top: bool  # runs at import time (module level or class body, not inside a function)
    where: str  # file:line
    type_only: bool = False  # under ``if TYPE_CHECKING:`` (never runs)


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES: dict[str, Path] = {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _project_module(name: str) -> str | None:
    """The deepest project module ``name`` denotes (``a.b.func`` → ``a.b``), or None."""
    if name.startswith("addon._lapose"):  # the vendored copy of a core module
        name = "lapose" + name[len("addon._lapose"):]
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports_of(module: str, path: Path) -> list[Import]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    top_level = set()  # ids of the nodes that run at import time (not inside a function body)
    todo = [tree]
    while todo:
        node = todo.pop()
        top_level.add(id(node))
        todo += [c for c in ast.iter_child_nodes(node) if not isinstance(c, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                                              ast.Lambda))]
    type_only = {id(n) for node in tree.body if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
                 for n in ast.walk(node)}
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = module.split(".")[: len(module.split(".")) - (node.level - 1) - (0 if is_package else 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            # ``from pkg import sub`` imports the sub-module; ``from mod import name`` the module
            names = [f"{base}.{a.name}" if _project_module(f"{base}.{a.name}") == f"{base}.{a.name}" or
                     f"{base}.{a.name}".startswith("addon._lapose") else base for a in node.names]
        else:
            continue
        for name in dict.fromkeys(names):
            target = _project_module(name) if name.split(".")[0] in PACKAGES else name
            found.append(Import(module, target or name, id(node) in top_level, f"{path.relative_to(ROOT)}:{node.lineno}",
                                id(node) in type_only))
    return found


IMPORTS: list[Import] = [imp for mod, path in MODULES.items() for imp in _imports_of(mod, path)]


def _root(name: str) -> str:
    return name.split(".")[0]


def _unit(module: str) -> str:
    """The sub-package a module belongs to (``lapose.model.network`` → ``lapose.model``); the
    add-on (one flat package) is one unit, top-level modules (``lapose.device``) are their own."""
    if module.startswith("addon"):
        return "addon"
    parts = module.split(".")
    return ".".join(parts[:2])


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index, low, on_stack, stack, result, counter = {}, {}, set(), [], [], [0]
    for start in sorted(edges):
        if start in index:
            continue
        work = [(start, iter(sorted(edges.get(start, ()))))]
        index[start] = low[start] = counter[0]; counter[0] += 1; stack.append(start); on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter[0]; counter[0] += 1; stack.append(child); on_stack.add(child)
                    work.append((child, iter(sorted(edges.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop(); on_stack.discard(member); component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    result.append(sorted(component))
    return result


def _project_edges(unit=lambda m: m) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = defaultdict(set)
    for imp in IMPORTS:
        if _root(imp.target) in PACKAGES and imp.target in MODULES:
            a, b = unit(imp.source), unit(imp.target)
            # a module importing a sibling through its own package (``from . import x``) is no cycle
            if a != b and not b == imp.source.rpartition(".")[0]:
                edges[a].add(b)
    return edges


def _vendored_modules() -> set[str]:
    found = set()
    for rel in VENDORED:
        if rel.endswith(".json"):
            continue
        name = "lapose." + rel.removesuffix(".py").replace("/", ".")
        found |= {m for m in MODULES if m == name or m.startswith(name + ".")}
    return found


def test_the_graph_was_read():
    assert len(MODULES) > 100 and "pipeline.cli.main" in MODULES and "lapose.model.network" in MODULES
    assert any(i.source == "pipeline.run.runner" and i.target == "lapose.formats.poses" for i in IMPORTS)


def test_the_core_never_imports_the_application_or_the_addon():
    upward = [f"{i.where}: {i.source} imports {i.target}" for i in IMPORTS
              if _root(i.source) == "lapose" and _root(i.target) in ("pipeline", "addon")]
    assert upward == []


def test_the_addon_imports_only_blender_numpy_stdlib_and_vendored_core_modules():
    vendored, stdlib = _vendored_modules(), set(sys.stdlib_module_names)
    bad = []
    for i in IMPORTS:
        if _root(i.source) == "addon":
            if _root(i.target) == "lapose" and i.target not in vendored:
                bad.append(f"{i.where}: {i.target} is not vendored by `lapose addon build`")
            elif _root(i.target) not in stdlib | BLENDER_MODULES | {"addon", "lapose"}:
                bad.append(f"{i.where}: imports {i.target}")
        elif i.source in vendored:  # the copies run in Blender without the rest of the core
            if _root(i.target) in ("lapose", "pipeline", "addon") and i.target not in vendored:
                bad.append(f"{i.where}: vendored {i.source} imports {i.target}, which is not vendored")
            elif _root(i.target) in HEAVY:
                bad.append(f"{i.where}: vendored {i.source} imports {i.target}")
            elif i.top and _root(i.target) not in stdlib | {"numpy", "lapose"}:
                bad.append(f"{i.where}: vendored {i.source} imports {i.target} at module level (Blender lacks it)")
    assert bad == []


def test_no_import_cycle_between_modules():
    assert _cycles(_project_edges()) == []


def test_no_import_cycle_between_sub_packages():
    assert _cycles(_project_edges(_unit)) == []


def test_argparse_only_in_the_command_line():
    outside = [f"{i.where}: {i.source}" for i in IMPORTS if i.target == "argparse"
               and not i.source.startswith("pipeline.cli")]
    assert outside == []


def _heavy_modules() -> set[str]:
    """Project modules that load a :data:`HEAVY` module when imported (directly or through another)."""
    heavy = set()
    changed = True
    while changed:
        changed = False
        for i in IMPORTS:
            if i.top and not i.type_only and i.source not in heavy and (_root(i.target) in HEAVY or i.target in heavy):
                heavy.add(i.source)
                changed = True
    return heavy


def test_imports_sit_at_module_top_unless_heavy():
    """The exceptions: :data:`HEAVY` modules, project modules that load one, and in the modules the
    add-on vendors, what Blender's Python lacks (cv2, jsonschema: only the pipeline calls those parts)."""
    heavy, vendored, stdlib = _heavy_modules(), _vendored_modules(), set(sys.stdlib_module_names)
    lazy = [f"{i.where}: {i.target}" for i in IMPORTS if not i.top and _root(i.target) not in HEAVY
            and i.target not in heavy and i.target != "__future__" and i.source not in LIGHT_BY_CONTRACT and not i.source.startswith("pipeline.cli")
            and not (i.source in vendored and _root(i.target) not in stdlib | BLENDER_MODULES | {"lapose"})]
    assert lazy == []


def test_nothing_below_the_command_line_imports_it():
    assert [f"{i.where}: {i.target}" for i in IMPORTS if i.target.startswith("pipeline.cli")
            and not i.source.startswith(("pipeline.cli", "pipeline.__main__"))] == []


def test_the_command_line_loads_no_heavy_module_at_start():
    """``lapose --help`` imports every ``pipeline.cli`` module (the sub-commands register themselves)."""
    heavy = _heavy_modules()
    reachable, todo = set(), [m for m in MODULES if m.startswith("pipeline.cli")]
    while todo:
        module = todo.pop()
        if module in reachable:
            continue
        reachable.add(module)
        todo += [i.target for i in IMPORTS if i.source == module and i.top and i.target in MODULES]
    assert sorted(reachable & heavy) == []
    assert not [i for i in IMPORTS if i.source in reachable and i.top and not i.type_only and _root(i.target) in HEAVY]


def test_building_the_parser_loads_no_numpy():
    """``lapose --help`` and every command's start: the sub-commands register without their implementations."""
    import subprocess

    code = ("import sys; from pipeline.cli.main import build_parser; build_parser(); "
            "print(sorted(m for m in ('numpy', 'cv2', 'torch', 'bpy', 'pipeline.run.runner', 'lapose.formats.poses') "
            "if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert proc.stdout.strip() == "[]"
