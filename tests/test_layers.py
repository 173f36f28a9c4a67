"""The import direction of the rooms, checked over every import (lazy ones included).

``fem`` and ``store`` at the bottom, then ``core``, then ``stages`` and ``runtime`` (which
do not import each other), then ``pipeline`` on top.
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


def imported_rooms(source: str, filename: str = "<string>") -> set[tuple[str, int]]:
    """``{(room, line)}`` of every ``softrom.<room>`` import anywhere in ``source``."""
    out = set()
    for node in ast.walk(ast.parse(source, filename)):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "softrom" and len(parts) > 1:
                out.add((parts[1], node.lineno))
    return out


def violations(room: str, folder: Path) -> list[str]:
    """``"file:line imports softrom.X"`` for every import ``room`` may not make."""
    bad = []
    for path in sorted(folder.rglob("*.py")):
        for other, line in sorted(imported_rooms(path.read_text(encoding="utf-8"), str(path))):
            if other != room and other not in ALLOWED[room]:
                bad.append(f"{path.relative_to(folder)}:{line} imports softrom.{other}")
    return bad


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_room_imports_only_what_is_below_it(room):
    assert violations(room, ROOT / room) == []


def test_the_check_sees_lazy_and_aliased_imports():
    source = ("import numpy as np\n"
              "def f():\n"
              "    from softrom.pipeline.store import Store\n"
              "    import softrom.stages.pod as pod\n")
    assert imported_rooms(source) == {("pipeline", 3), ("stages", 4)}


def test_a_runtime_module_importing_the_pipeline_is_a_violation(tmp_path):
    (tmp_path / "bad.py").write_text("def load():\n    from softrom.pipeline import cli\n")
    (tmp_path / "worse.py").write_text("from softrom.stages.tpwl import select_points\n")
    (tmp_path / "fine.py").write_text("from softrom.core.zoh import zoh\n")
    assert violations("runtime", tmp_path) == ["bad.py:2 imports softrom.pipeline",
                                                "worse.py:1 imports softrom.stages"]
