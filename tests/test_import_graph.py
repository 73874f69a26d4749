"""No import cycle among the project's modules, counting every import a module can make: at the top,
inside functions (deferred imports) and under ``if TYPE_CHECKING:``.

import-linter's layer contracts (pyproject.toml) keep the direction inside each package; this test walks
the source itself, so that an import hidden in a function body cannot close a loop unseen.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("orchestrator", "drivers", "procedures", "simulators")

Graph = Mapping[str, set[str]]


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules(root: Path, packages: Iterable[str]) -> dict[str, Path]:
    return {module_name(p, root): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}


def _absolute(node: ast.ImportFrom, importer: str, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _known(name: str, modules: Iterable[str]) -> str | None:
    """The project module ``name`` refers to: itself, or the nearest enclosing one (``a.b.C``: ``a.b``)."""
    known = set(modules)
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in known:
            return candidate
    return None


def imports_of(source: str, importer: str, modules: Iterable[str], *, is_package: bool = False) -> set[str]:
    """Every project module that ``source`` imports anywhere in its syntax tree."""
    modules = set(modules)
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node, importer, is_package)
            # ``from a import b`` names module ``a.b`` when there is one, else something in ``a``.
            names = [f"{base}.{alias.name}" for alias in node.names] or [base]
        for name in names:
            target = _known(name, modules)
            if target is not None and target != importer:
                found.add(target)
    return found


def import_graph(root: Path, packages: Iterable[str]) -> dict[str, set[str]]:
    modules = project_modules(root, packages)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        source = path.read_text(encoding="utf-8")
        graph[name] = imports_of(source, name, modules, is_package=path.name == "__init__.py")
    return graph


def find_cycle(graph: Graph) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None when the graph has none."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return [*path[path.index(target) :], target]
            if target not in state:
                cycle = visit(target)
                if cycle is not None:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            cycle = visit(start)
            if cycle is not None:
                return cycle
    return None


def test_the_project_has_no_import_cycle() -> None:
    graph = import_graph(ROOT, PACKAGES)
    assert len(graph) > 50, "the walk found the project's modules"
    assert "orchestrator.simlab" in graph["orchestrator.cli"], "deferred imports inside functions count"
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle or ())


def test_no_module_imports_the_command_line() -> None:
    graph = import_graph(ROOT, PACKAGES)
    assert sorted(name for name, targets in graph.items() if "orchestrator.cli" in targets) == []


def test_a_cycle_is_found_wherever_it_hides() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"x": {"a"}, "a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]


def test_imports_inside_functions_and_type_checking_blocks_are_edges() -> None:
    modules = {"p", "p.top", "p.low", "p.hidden", "p.typed", "p.sub", "p.sub.leaf"}
    source = """
from typing import TYPE_CHECKING
import os
from p.low import thing
if TYPE_CHECKING:
    from p.typed import Type
def later():
    import p.hidden
    from p import sub
class C:
    def method(self):
        from .sub.leaf import f
"""
    assert imports_of(source, "p.top", modules) == {"p.low", "p.typed", "p.hidden", "p.sub", "p.sub.leaf"}
    graph = {"p.top": imports_of(source, "p.top", modules), "p.hidden": {"p.top"}}
    assert find_cycle(graph) == ["p.hidden", "p.top", "p.hidden"]


def test_the_example_plugin_depends_on_drivers_only() -> None:
    """A plug-in package builds on fogcal's device interfaces, never on its engine or simulators."""
    example = ROOT / "docs" / "examples" / "fogcal-ideal-aerosmith" / "fogcal_ideal_aerosmith"
    ours: set[str] = set()
    for path in sorted(example.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            ours.update(name.split(".")[0] for name in names if name.split(".")[0] in PACKAGES)
    assert ours == {"drivers"}
