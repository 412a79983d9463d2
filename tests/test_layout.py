"""The package's layout: no import cycle, and the command line imported by no library module.

The import graph is read from the source (``ast``), not by importing: an edge A -> B is any
``import`` or ``from ... import`` in module A that names module B of ``calm_viz`` (a name imported
from a package counts as its submodule when one has that name), at module level **or inside a
function** (a lazy import is still a dependency: ``cli -> sweep`` at module level and ``sweep -> cli``
inside a function was a cycle). Imports under ``if TYPE_CHECKING:`` never run and are left out; so
is the implicit import of a module's parent package.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "calm_viz"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def _targets(module: str, node: ast.AST, is_package: bool) -> set[str]:
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = module.split(".") if is_package else module.split(".")[:-1]
        if node.level:
            base = base[:len(base) - node.level + 1]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        names = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in MODULES else prefix for a in node.names]
    out = set()
    for name in names:
        while name and name not in MODULES:
            name = name.rpartition(".")[0]
        if name and name != module:
            out.add(name)
    return out


def import_graph() -> dict[str, set[str]]:
    graph = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skipped = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and "TYPE_CHECKING" in
                   ast.unparse(block.test) for n in ast.walk(block)}
        graph[module] = set().union(*[_targets(module, n, path.name == "__init__.py") for n in ast.walk(tree)
                                      if isinstance(n, (ast.Import, ast.ImportFrom)) and id(n) not in skipped])
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (a list of modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state and (cycle := visit(n)):
                return cycle
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            return cycle
    return None


def test_the_graph_sees_lazy_imports_and_finds_a_cycle():
    graph = import_graph()
    assert "calm_viz.train" in graph["calm_viz.cli.train"]  # imported inside the handler
    assert "calm_viz.tasks" in graph["calm_viz.pretrained"]  # imported inside rebuild_all
    assert "calm_viz.scenarios" not in graph["calm_viz.specs"]  # under TYPE_CHECKING only
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle_in_calm_viz():
    assert find_cycle(import_graph()) is None


COMMAND_LINE = ("calm_viz.cli", "calm_viz.__main__")
"""The command line: the package calm_viz.cli and ``python -m calm_viz``, its other entry point."""


def test_no_library_module_imports_the_command_line():
    graph = import_graph()
    offenders = {m: sorted(n for n in deps if n.startswith("calm_viz.cli")) for m, deps in graph.items()
                 if not m.startswith(COMMAND_LINE)}
    assert {m: d for m, d in offenders.items() if d} == {}
