"""The project's import graph: no cycles among its modules, and the layering holds.

Read from the source with ``ast`` (nothing is imported): every import of every module of
``neuromod``, ``patient_models`` and ``safety``, at module level and inside functions; only
imports under ``if TYPE_CHECKING:`` are left out (they never run). An import names the
module it loads: ``from pkg import sub`` (a submodule) is an edge to ``pkg.sub``,
``from pkg import name`` or ``import pkg`` one to ``pkg`` (its ``__init__``), relative
imports are resolved. A package's ``__init__`` importing its own submodules is normal, and so
is a submodule importing a sibling; a submodule importing its package (``pkg.sub -> pkg``) is
an edge to the ``__init__``, which is what closes a real cycle.

Layering: ``patient_models`` depends on numpy, scipy and the standard library only;
``safety`` never imports ``neuromod`` or torch.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("neuromod", "patient_models", "safety")
STDLIB = frozenset(sys.stdlib_module_names)


@dataclass(frozen=True)
class Import:
    """One import statement's target, as the importing module sees it."""

    importer: str
    target: str
    """The module loaded: a project module's dotted name, or an outside one's full name."""
    path: Path
    line: int

    @property
    def top(self) -> str:
        return self.target.split(".")[0]


def project_modules(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of ``packages`` under ``root``
    (a package is its ``__init__.py``)."""
    mods: dict[str, Path] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if "__pycache__" in parts:
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(node: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import under ``node`` (at any depth), except the bodies of
    ``if TYPE_CHECKING:`` (their ``else`` branches count)."""
    found: list[ast.Import | ast.ImportFrom] = []
    stack = [node]
    while stack:
        n = stack.pop()
        if isinstance(n, ast.Import | ast.ImportFrom):
            found.append(n)
            continue
        if isinstance(n, ast.If) and _is_type_checking(n.test):
            stack.extend(n.orelse)
            continue
        stack.extend(ast.iter_child_nodes(n))
    return sorted(found, key=lambda n: (n.lineno, n.col_offset))


def _owner(name: str, modules: dict[str, Path]) -> str | None:
    """The longest project module ``name`` starts with (``name`` itself if it is one)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in modules:
            return candidate
    return None


def module_imports(module: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """What ``module`` (the file ``path``) imports, project modules resolved."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[Import] = []

    def add(name: str, line: int) -> None:
        target = _owner(name, modules) or name
        if target != module:
            found.append(Import(module, target, path, line))

    for node in _import_nodes(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno)
            continue
        if node.level:  # relative: from the package, up level - 1
            base_parts = package.split(".")
            base_parts = base_parts[: len(base_parts) - (node.level - 1)]
            base = ".".join([*base_parts, *([node.module] if node.module else [])])
        else:
            base = node.module or ""
        for alias in node.names:
            sub = f"{base}.{alias.name}"
            add(sub if alias.name != "*" and sub in modules else base, node.lineno)
    return found


def all_imports(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> list[Import]:
    modules = project_modules(root, packages)
    return [imp for mod, path in modules.items() for imp in module_imports(mod, path, modules)]


def import_graph(imports: list[Import], modules: dict[str, Path]) -> dict[str, set[str]]:
    """Project module -> the project modules it imports."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for imp in imports:
        if imp.target in modules:
            graph[imp.importer].add(imp.target)
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles: for every module on one (a strongly connected component with more
    than one module, or a self-import), the shortest cycle through it, as a path that starts
    and ends at its first module (sorted): ``[a, b, c, a]``; each cycle once."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                if len(comp) > 1 or node in graph.get(node, ()):
                    components.append(sorted(comp))
    cycles = set()
    for comp in components:
        for node in comp:
            cycle = _cycle_in(graph, comp, node)[:-1]
            k = cycle.index(min(cycle))
            cycles.add((*cycle[k:], *cycle[:k], cycle[k]))
    return sorted(list(c) for c in cycles)


def _cycle_in(graph: dict[str, set[str]], comp: list[str], first: str) -> list[str]:
    """A shortest cycle through ``first`` inside its component ``comp`` (breadth first)."""
    members = set(comp)
    came_from: dict[str, str] = {}
    frontier = [first]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph.get(node, ())):
                if child == first:
                    path = [node]
                    while path[-1] != first:
                        path.append(came_from[path[-1]])
                    return [*reversed(path), first]
                if child in members and child not in came_from:
                    came_from[child] = node
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no cycle through {first} in {comp}")  # (a component has one)


def forbidden(imp: Import) -> str | None:
    """Why ``imp`` breaks the layering, or None."""
    layer = imp.importer.split(".")[0]
    if layer in ("patient_models", "safety") and imp.top == "neuromod":
        return f"{layer} must not import neuromod"
    if layer == "safety" and imp.top == "torch":
        return "safety must not import torch"
    if layer == "patient_models" and imp.top not in {"numpy", "scipy", "patient_models"} | STDLIB:
        return "patient_models may import only numpy, scipy and the standard library"
    return None


def _where(imp: Import) -> str:
    return f"{imp.path.relative_to(ROOT) if imp.path.is_relative_to(ROOT) else imp.path}:{imp.line}"


def _describe(cycle: list[str], imports: list[Import]) -> str:
    first: dict[tuple[str, str], Import] = {}
    for imp in imports:
        first.setdefault((imp.importer, imp.target), imp)
    steps = [
        f"  {a} -> {b}  ({_where(first[a, b])})" for a, b in zip(cycle, cycle[1:], strict=False)
    ]
    return " -> ".join(cycle) + "\n" + "\n".join(steps)


# ---- the project ---------------------------------------------------------------------------
def test_no_import_cycles_among_project_modules():
    modules = project_modules()
    imports = all_imports()
    cycles = find_cycles(import_graph(imports, modules))
    assert not cycles, f"{len(cycles)} import cycle(s):\n" + "\n".join(
        _describe(c, imports) for c in cycles
    )


def test_layering_patient_models_and_safety_stand_alone():
    bad = [
        f"{_where(i)}: {i.importer} imports {i.target}: {why}"
        for i in all_imports()
        if (why := forbidden(i))
    ]
    assert not bad, "\n".join(bad)


def test_the_walk_sees_every_package():
    modules = project_modules()
    for pkg in PACKAGES:
        assert pkg in modules
    assert "neuromod.learn.trainer" in modules and "patient_models.base" in modules


# ---- the checker itself --------------------------------------------------------------------
def test_find_cycles_on_hand_made_graphs():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"a", "c"}}) == []
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"a"}, "f": {"f"}}
    assert find_cycles(graph) == [["a", "b", "c", "a"], ["f", "f"]]
    # Two cycles sharing a module are one component: both reported, each once.
    cycles = find_cycles({"x": {"y", "z"}, "y": {"x"}, "z": {"x"}})
    assert cycles == [["x", "y", "x"], ["x", "z", "x"]]
    # The shortest cycle through each module: a -> b -> a and b -> c -> d -> b.
    cycles = find_cycles({"a": {"b"}, "b": {"a", "c"}, "c": {"d"}, "d": {"b"}})
    assert cycles == [["a", "b", "a"], ["b", "c", "d", "b"]]


def test_resolution_on_a_hand_made_package(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "from pkg import a\nfrom .b import thing\n",
        "a.py": "import numpy\n\ndef f():\n    from pkg import helper  # the __init__\n",
        "b.py": (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import a\n"
            "else:\n    import json\nfrom . import c\n"
        ),
        "c.py": "thing = 1\n",
        "sub/__init__.py": "",
        "sub/d.py": "from .. import c\nfrom ..b import thing\nimport pkg.sub\nimport torch\n",
    }
    for name, text in files.items():
        (pkg / name).write_text(text)
    modules = project_modules(tmp_path, ("pkg",))
    assert set(modules) == {"pkg", "pkg.a", "pkg.b", "pkg.c", "pkg.sub", "pkg.sub.d"}
    imports = all_imports(tmp_path, ("pkg",))
    graph = import_graph(imports, modules)
    assert graph["pkg"] == {"pkg.a", "pkg.b"}
    assert graph["pkg.a"] == {"pkg"}  # function level, and to the package __init__
    assert graph["pkg.b"] == {"pkg.c"}  # the TYPE_CHECKING import is left out
    assert graph["pkg.sub.d"] == {"pkg.c", "pkg.b", "pkg.sub"}
    assert {i.target for i in imports if i.target not in modules} == {
        "typing",
        "numpy",
        "json",
        "torch",
    }
    assert find_cycles(graph) == [["pkg", "pkg.a", "pkg"]]


def test_forbidden_directions():
    p = Path("x.py")
    assert forbidden(Import("patient_models.base", "neuromod.loop", p, 1))
    assert forbidden(Import("patient_models.base", "torch", p, 1))
    assert forbidden(Import("patient_models.base", "safety", p, 1))
    assert forbidden(Import("safety.shield", "neuromod", p, 1))
    assert forbidden(Import("safety.shield", "torch.nn", p, 1))
    assert forbidden(Import("patient_models.base", "scipy.signal", p, 1)) is None
    assert forbidden(Import("patient_models.base", "importlib.metadata", p, 1)) is None
    assert forbidden(Import("safety.shield", "numpy", p, 1)) is None
    assert forbidden(Import("neuromod.loop", "torch", p, 1)) is None
