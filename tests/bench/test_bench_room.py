"""The bench room: where it lives, and the commands that print its measurements."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner
from softrom.pipeline.cli import main

REPO = Path(__file__).resolve().parents[2]


def test_the_room_is_the_bench_folder_with_its_readme():
    import softrom.bench
    import softrom.bench.fem
    import softrom.bench.pipeline
    import softrom.bench.store

    assert Path(softrom.bench.__file__).resolve().parent == REPO / "bench"
    readme = (REPO / "bench" / "README.md").read_text()
    for module in ("fem.py", "store.py", "pipeline.py"):
        assert f"`{module}`" in readme, module


def test_every_bench_command_is_registered():
    result = CliRunner().invoke(main, ["bench", "--help"])
    assert result.exit_code == 0, result.output
    assert {"fem", "scale", "pipeline", "store"} <= set(main.commands["bench"].commands)
