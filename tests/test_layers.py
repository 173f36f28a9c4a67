"""The import direction of the rooms, and no import cycles inside a room.

``fem`` and ``store`` at the bottom, then ``core``, then ``stages`` and ``runtime`` (which
do not import each other), then ``bench``, then ``pipeline`` on top. Every import counts:
module-level and lazy (inside functions), absolute and relative (``from .x import y`` is
resolved to the module it names).

Cycles are looked for between the modules of one room, over the same imports: a lazy
import only postpones the cycle to the first call, and the two modules still cannot be
understood (or their cache keys computed) one without the other. An import of
``softrom.a.b`` is an edge to the module ``softrom.a.b`` (``from softrom.a import b``
names the module ``softrom.a.b`` when there is one); the package ``__init__`` that Python
runs first on the way is not an edge, or every package with re-exports would be a cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Which rooms each room may import (besides itself).
ALLOWED = {
    "fem": set(),
    "store": set(),
    "core": {"fem", "store"},
    "stages": {"fem", "store", "core"},
    "runtime": {"fem", "store", "core"},
    "bench": {"fem", "store", "core", "stages", "runtime"},
    "pipeline": {"fem", "store", "core", "stages", "runtime", "bench"},
}


def module_name(room: str, folder: Path, path: Path) -> str:
    """Dotted name of the module in ``path`` of ``room``'s ``folder`` (a package is its name)."""
    parts = ["softrom", room, *path.relative_to(folder).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_names(source: str, filename: str = "<string>", module: str = "",
                   is_package: bool = False) -> set[tuple[str, int]]:
    """``{(dotted name, line)}`` of every import anywhere in ``source``.

    ``from X import a, b`` gives ``X.a`` and ``X.b`` (each may be a module or a name in
    module ``X``: :func:`resolve` tells). Relative imports are made absolute against
    ``module`` (the dotted name of the importing module; ``is_package`` for an
    ``__init__``).
    """
    out = set()
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            out.update((a.name, node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = module.split(".") if is_package else module.split(".")[:-1]
                if node.level - 1 > len(package) - 1:
                    raise ValueError(f"{filename}:{node.lineno}: relative import beyond "
                                     f"the top-level package")
                package = package[:len(package) - (node.level - 1)]
                base = ".".join(package + ([base] if base else []))
            out.update((f"{base}.{a.name}" if base else a.name, node.lineno)
                       for a in node.names)
    return out


def imported_rooms(source: str, filename: str = "<string>", module: str = "",
                   is_package: bool = False) -> set[tuple[str, int]]:
    """``{(room, line)}`` of every ``softrom.<room>`` import anywhere in ``source``."""
    out = set()
    for name, line in imported_names(source, filename, module, is_package):
        parts = name.split(".")
        if parts[0] == "softrom" and len(parts) > 1:
            out.add((parts[1], line))
    return out


def violations(room: str, folder: Path) -> list[str]:
    """``"file:line imports softrom.X"`` for every import ``room`` may not make."""
    bad = []
    for path in sorted(folder.rglob("*.py")):
        found = imported_rooms(path.read_text(encoding="utf-8"), str(path),
                               module_name(room, folder, path), path.name == "__init__.py")
        for other, line in sorted(found):
            if other != room and other not in ALLOWED[room]:
                bad.append(f"{path.relative_to(folder)}:{line} imports softrom.{other}")
    return bad


def resolve(name: str, modules: set[str]) -> str | None:
    """The module of ``modules`` an imported dotted ``name`` is, or is a name in, if any."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def import_graph(room: str, folder: Path) -> dict[str, set[str]]:
    """``{module: modules of the same room it imports}`` over ``folder``'s files."""
    paths = {module_name(room, folder, p): p for p in sorted(folder.rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        names = imported_names(path.read_text(encoding="utf-8"), str(path), module,
                               path.name == "__init__.py")
        targets = {resolve(name, set(paths)) for name, _ in names}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one module, each sorted, sorted.

    Tarjan's algorithm: a component of several modules is a set in which every module
    reaches every other one, i.e. the union of the import cycles through them.
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_room_imports_only_what_is_below_it(room):
    assert violations(room, ROOT / room) == []


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_no_import_cycles_inside_a_room(room):
    assert cycles(import_graph(room, ROOT / room)) == []


def test_the_check_sees_lazy_and_aliased_imports():
    source = ("import numpy as np\n"
              "def f():\n"
              "    from softrom.pipeline.store import Store\n"
              "    import softrom.stages.pod as pod\n")
    assert imported_rooms(source) == {("pipeline", 3), ("stages", 4)}


def test_relative_imports_are_resolved_to_their_room():
    source = ("from . import cli\n"
              "from .graph import Graph\n"
              "def f():\n"
              "    from ..stages import pod\n"
              "    from ...softrom.runtime import load\n")
    with pytest.raises(ValueError, match="beyond the top-level package"):
        imported_rooms(source, module="softrom.pipeline.commands")
    source = source.rsplit("    from ...", 1)[0]
    assert imported_names(source, module="softrom.pipeline.commands.build") == {
        ("softrom.pipeline.commands.cli", 1), ("softrom.pipeline.commands.graph.Graph", 2),
        ("softrom.pipeline.stages.pod", 4)}
    assert imported_names(source, module="softrom.runtime", is_package=True) == {
        ("softrom.runtime.cli", 1), ("softrom.runtime.graph.Graph", 2),
        ("softrom.stages.pod", 4)}
    assert imported_rooms(source, module="softrom.runtime", is_package=True) == {
        ("runtime", 1), ("runtime", 2), ("stages", 4)}


def test_a_runtime_module_importing_the_pipeline_is_a_violation(tmp_path):
    (tmp_path / "bad.py").write_text("def load():\n    from softrom.pipeline import cli\n")
    (tmp_path / "worse.py").write_text("from softrom.stages.tpwl import select_points\n")
    (tmp_path / "relative.py").write_text("def f():\n    from ..bench import timing\n")
    (tmp_path / "fine.py").write_text("from softrom.core.zoh import zoh\nfrom . import fine\n")
    assert violations("runtime", tmp_path) == ["bad.py:2 imports softrom.pipeline",
                                                "relative.py:2 imports softrom.bench",
                                                "worse.py:1 imports softrom.stages"]


def test_cycles_are_found_through_lazy_relative_and_package_imports(tmp_path):
    (tmp_path / "__init__.py").write_text("from softrom.runtime.a import A\n")
    (tmp_path / "a.py").write_text("def f():\n    from .b import g\n")
    (tmp_path / "b.py").write_text("from softrom.runtime import c\n")
    (tmp_path / "c.py").write_text("import softrom.runtime.a\nfrom softrom.runtime import D\n")
    (tmp_path / "d.py").write_text("from softrom.runtime.a import A\n")   # into, not around
    graph = import_graph("runtime", tmp_path)
    assert graph["softrom.runtime.c"] == {"softrom.runtime", "softrom.runtime.a"}
    assert graph["softrom.runtime.d"] == {"softrom.runtime.a"}
    assert cycles(graph) == [["softrom.runtime", "softrom.runtime.a", "softrom.runtime.b",
                              "softrom.runtime.c"]]
    (tmp_path / "c.py").write_text("import numpy\n")
    assert cycles(import_graph("runtime", tmp_path)) == []
