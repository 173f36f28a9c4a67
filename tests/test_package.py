"""The package as a whole: the CLI entry point, its commands and the room layout."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_cli_reports_version():
    out = subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", "--version"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "softrom, version" in out.stdout


def test_pipeline_commands_are_registered():
    from softrom.pipeline.cli import main

    for name in ("run", "status", "show", "verify", "gc"):
        assert name in main.commands, name
    out = subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", "run", "--help"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    for option in ("--config", "--mesh", "--store", "--jobs", "--backend", "--scheduler",
                   "--json", "--quiet"):
        assert option in out.stdout, option


def test_rooms_are_visible_in_the_layout():
    import softrom.fem
    import softrom.pipeline
    import softrom.runtime
    import softrom.stages

    for folder, module in (("fem", softrom.fem), ("stages", softrom.stages),
                           ("pipeline", softrom.pipeline), ("runtime", softrom.runtime)):
        assert (REPO / folder / "README.md").read_text().strip(), folder
        assert Path(module.__file__).resolve().parent == REPO / folder
    assert (REPO / "artifacts" / "README.md").is_file()
