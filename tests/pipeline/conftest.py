"""Fixtures of the pipeline tests: a toy config and the environment for CLI subprocesses."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

TOY_TOML = """\
# toy config: only tables the toy stages read
[sample]
pod_ramps = 23
pod_seed = 7

[simulate]
chunk_steps = 5

[pod]
tolerance = 0.5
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
    env["SOFTROM_STAGES"] = "toy_stages:STAGES"
    for knob in ("TOY_CHUNK_SLEEP", "TOY_LOG", "TOY_FAIL_AT", "SOFTROM_TRACEBACK"):
        env.pop(knob, None)
    return env
