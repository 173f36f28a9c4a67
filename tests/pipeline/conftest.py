"""Fixtures of the pipeline tests: a toy config and the environment for CLI subprocesses."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

TOY_TOML = """\
# toy config: tables of the toy stages
[source]
n = 23
seed = 7

[segments]
chunk_steps = 5

[reduce]
scale = 0.5

[model]
name = "toy"
"""


@pytest.fixture
def toy_config_path(tmp_path: Path) -> Path:
    path = tmp_path / "toy.toml"
    path.write_text(TOY_TOML)
    return path


@pytest.fixture
def toy_env() -> dict[str, str]:
    """Environment that makes ``softrom`` use the toy stages."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")]).rstrip(
        os.pathsep)
    env["TOY_GRAPH"] = "STAGES"
    for knob in ("TOY_CHUNK_SLEEP", "TOY_LOG", "TOY_FAIL_AT", "SOFTROM_TRACEBACK"):
        env.pop(knob, None)
    return env
