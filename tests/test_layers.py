"""The layout shows the layers (issue 20): no import circle, solvers and matchers below peng_geo, no reach into
another package's private modules. Read from the source with ``ast`` (nothing is imported), so it takes well under
a second.

What is read: every ``.py`` file under ``peng_geo/``, ``solvers/``, ``matchers/`` and ``benchmarks/``, and every
``import`` / ``from ... import`` statement anywhere in it -- at module level, inside functions and methods (the
"lazy" imports that hide a circle from the interpreter until the function runs), under ``if TYPE_CHECKING:`` and in
``try`` blocks alike. Imports by string (``importlib.import_module("...")``) are not seen.

The graph: one node per module (``pkg/__init__.py`` is the node ``pkg``). An import statement is an edge from the
module that holds it to the module it names, resolved like this:

* ``import a.b.c`` -> ``a.b.c`` (the longest prefix that is a module of the project; outside modules are dropped);
* ``from a.b import c`` -> ``a.b.c`` when that is a module (a submodule imported by name), else ``a.b`` (a name
  that ``a/b.py`` or ``a/b/__init__.py`` defines or re-exports);
* relative imports (``from .x import y``, ``from .. import z``) are resolved against the importing module's package
  first, then as above.

Only the module named is an edge, **not the packages above it**, although Python runs ``a/__init__.py`` and
``a/b/__init__.py`` before ``a.b.c``. That is what makes a package's ``__init__`` re-exporting its submodules fine:
``pkg/__init__`` -> ``pkg.sub`` -> ``pkg.sub2`` is a chain, not a circle through ``pkg``, because ``pkg.sub``
importing ``pkg.sub2`` is not read as importing ``pkg``. A submodule that imports a *name* from its own package
(``from pkg import thing`` inside ``pkg/sub.py``, ``thing`` not a submodule) does import ``pkg``'s ``__init__``,
and that is a circle when the ``__init__`` imports the submodule back: counted. A module importing itself (``from
pkg import name`` inside ``pkg/__init__.py`` for a name it defines) is no circle.

A circle is a strongly connected component of more than one module; each one found is listed in the failure.
"""
from __future__ import annotations

import ast
import functools
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("peng_geo", "solvers", "matchers", "benchmarks")


def module_files(root: Path, packages: tuple[str, ...] = PACKAGES) -> dict[str, Path]:
    """{dotted module name: file} of every .py file under the packages (``pkg/__init__.py`` -> ``pkg``)."""
    out: dict[str, Path] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imported_names(path: Path, module: str, is_package: bool) -> list[tuple[str, str | None, int]]:
    """(absolute module named, name imported from it or None, line) for every import statement in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if is_package else module.rpartition(".")[0]
    out: list[tuple[str, str | None, int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, None, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".") if package else []
                anchor = anchor[:len(anchor) - (node.level - 1)] if node.level > 1 else anchor
                base = ".".join([*anchor, *([base] if base else [])])
            out += [(base, alias.name, node.lineno) for alias in node.names]
    return out


def resolve(name: str, imported: str | None, modules: set[str]) -> str | None:
    """The project module an import statement names (see the module docstring), None for an outside module."""
    if imported is not None and imported != "*" and f"{name}.{imported}" in modules:
        return f"{name}.{imported}"
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def import_graph(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES):
    """({module: {module it imports: first line}}, {module: [(raw name, imported name, line)]})."""
    files = module_files(root, packages)
    modules = set(files)
    graph: dict[str, dict[str, int]] = {m: {} for m in files}
    raw: dict[str, list[tuple[str, str | None, int]]] = {}
    for module, path in files.items():
        raw[module] = imported_names(path, module, path.name == "__init__.py")
        for name, imported, line in raw[module]:
            target = resolve(name, imported, modules)
            if target is not None and target != module:
                graph[module].setdefault(target, line)
    return graph, raw


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in graph:
                    continue
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found)


def describe(component: list[str], graph: dict[str, dict[str, int]]) -> str:
    members = set(component)
    edges = [f"{a} -> {b} (line {line})" for a in component for b, line in sorted(graph[a].items()) if b in members]
    return "circle of " + ", ".join(component) + ": " + "; ".join(edges)


@functools.lru_cache(maxsize=1)
def project_graph():
    """The project's graph, read once per session (:func:`import_graph`)."""
    return import_graph()


# ---------------------------------------------------------------------------------------------------- the rules
def test_no_import_circle_anywhere() -> None:
    start = time.process_time()          # CPU time: what the check costs, whatever else shares the cores
    graph, _ = import_graph()
    found = cycles(graph)
    assert time.process_time() - start < 2.0
    assert len(graph) > 100 and sum(map(len, graph.values())) > 300      # it did read the project
    assert not found, "\n".join(describe(c, graph) for c in found)


def test_solvers_and_matchers_sit_below_peng_geo() -> None:
    """solvers imports nothing of peng_geo, matchers or benchmarks; matchers nothing of peng_geo or benchmarks;
    peng_geo nothing of benchmarks (the benchmarks measure the product, never the other way round)."""
    _, raw = project_graph()
    forbidden = {"solvers": {"peng_geo", "matchers", "benchmarks"}, "matchers": {"peng_geo", "benchmarks"},
                 "peng_geo": {"benchmarks"}}
    wrong = [f"{module} (line {line}) imports {name}" for module, names in raw.items()
             for layer, banned in forbidden.items() if module.split(".")[0] == layer
             for name, _, line in names if name.split(".")[0] in banned]
    assert not wrong, "\n".join(wrong)


def test_no_reach_into_another_package_private_modules() -> None:
    """Outside ``solvers`` nothing imports ``solvers._*`` (by ``import solvers._x``, ``from solvers._x import y`` or
    ``from solvers import _x``); the same for ``matchers``. Their public names are in their ``__init__``."""
    _, raw = project_graph()
    wrong = []
    for module, names in raw.items():
        for name, imported, line in names:
            full = name.split(".") + ([imported] if imported else [])
            top = full[0]
            if top in ("solvers", "matchers") and module.split(".")[0] != top \
                    and any(part.startswith("_") for part in full[1:]):
                wrong.append(f"{module} (line {line}) imports {'.'.join(full)}")
    assert not wrong, "\n".join(wrong)


def _package(module: str) -> str:
    """The package a module belongs to for the layer rules: ``peng_geo.<sub>`` inside peng_geo, else the top."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "peng_geo" and len(parts) > 1 else parts[0]


def test_the_library_never_imports_the_command_line() -> None:
    """The command line sits on top (docs/architecture.md): no library module imports ``peng_geo.cli``,
    ``peng_geo.cliutil`` or a ``peng_geo.commands`` module; a command returns an exit code without importing the CLI
    that dispatches to it. (Benchmarks are scripts with command lines of their own: they may use the CLI helpers.)"""
    graph, _ = project_graph()
    top = {"peng_geo.cli", "peng_geo.cliutil", "peng_geo.commands", "peng_geo.__main__"}
    wrong = [f"{module} (line {line}) imports {target}" for module, targets in graph.items()
             for target, line in targets.items()
             if _package(target) in top and module.startswith("peng_geo") and _package(module) not in top]
    wrong += [f"{module} (line {line}) imports {target}" for module, targets in graph.items()
              for target, line in targets.items()
              if _package(module) == "peng_geo.commands" and target == "peng_geo.cli"]
    assert not wrong, "\n".join(wrong)


#: Package-level circles that are no circle between modules (each a function-level import, documented in
#: docs/architecture.md). Listed so that a new one fails here: fix it, or argue for it in the architecture doc.
KNOWN_PACKAGE_CIRCLES = [["peng_geo.crossview", "peng_geo.retrieval"], ["peng_geo.refine", "peng_geo.synth"]]


def test_package_level_circles_are_only_the_known_ones() -> None:
    graph, _ = project_graph()
    packages: dict[str, dict[str, int]] = {}
    for module, targets in graph.items():
        edges = packages.setdefault(_package(module), {})
        for target, line in targets.items():
            if _package(target) != _package(module):
                edges.setdefault(_package(target), line)
                packages.setdefault(_package(target), {})
    assert sorted(cycles(packages)) == KNOWN_PACKAGE_CIRCLES


# ---------------------------------------------------------------------------------------------------- the checker
def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checker_finds_a_circle_hidden_in_a_function(tmp_path: Path) -> None:
    """A planted circle (one side a function-level, relative import) is found; a package's ``__init__`` re-exporting
    its submodules, which import each other, is not a circle."""
    _write(tmp_path, {
        "pkg/__init__.py": "from pkg.a import A\nfrom pkg.b import B\nfrom . import c\n",
        "pkg/a.py": "import os\nfrom pkg.b import B\nA = 1\n",
        "pkg/b.py": "B = 2\n",
        "pkg/c.py": "from pkg.sub.d import D\n",
        "pkg/sub/__init__.py": "",
        "pkg/sub/d.py": "D = 3\n\ndef later():\n    from ..c import later_too\n    return later_too\n",
    })
    graph, _ = import_graph(tmp_path, ("pkg",))
    assert graph["pkg"] == {"pkg.a": 1, "pkg.b": 2, "pkg.c": 3} and graph["pkg.a"] == {"pkg.b": 2}
    assert graph["pkg.sub.d"] == {"pkg.c": 4}
    assert cycles(graph) == [["pkg.c", "pkg.sub.d"]]
    _write(tmp_path, {"pkg/sub/d.py": "D = 3\n"})                # the circle removed: the re-exports are fine
    assert cycles(import_graph(tmp_path, ("pkg",))[0]) == []
    _write(tmp_path, {"pkg/b.py": "def f():\n    from pkg import A\n    return A\n"})   # a name from its own package
    assert cycles(import_graph(tmp_path, ("pkg",))[0]) == [["pkg", "pkg.a", "pkg.b"]]
