"""Helpers of the pipeline tests that run the ``softrom`` CLI in subprocesses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any


def _command(env: dict[str, str]) -> list[str]:
    # The toy graph's CLI when the environment asks for it (see conftest.toy_env).
    return [sys.executable, "-m", "toy_cli" if "TOY_GRAPH" in env else "softrom.pipeline.cli"]


def softrom(*args: str, env: dict[str, str], cwd: Path | None = None,
            timeout: float = 60) -> subprocess.CompletedProcess[str]:
    """Run the softrom CLI in a subprocess."""
    return subprocess.run([*_command(env), *args], env=env, cwd=cwd, capture_output=True,
                          text=True, timeout=timeout)


def softrom_popen(*args: str, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([*_command(env), *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def statuses(stdout: str) -> dict[str, str]:
    """``{stage: "ran"|"cached"|"repaired"}`` from the lines ``softrom run`` prints."""
    out = {}
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1] in ("ran", "cached", "repaired"):
            out[parts[0]] = parts[1]
    return out


def contents(manifest: dict) -> dict[str, tuple[str, int]]:
    """``{file: (sha256, size)}`` of a manifest: what two equal artifacts share (their files'
    modification times differ)."""
    return {rel: (f["sha256"], f["size"]) for rel, f in manifest["files"].items()}


def edited_code(module: str, edit) -> Any:  # noqa: ANN001 - edit(text) -> text
    """A :class:`~softrom.pipeline.keys.CodeIndex` that sees ``module``'s source edited."""
    from softrom.pipeline.keys import CodeIndex

    plain = CodeIndex()

    def source(name: str) -> tuple[str, str]:
        text, file = plain._source(name)
        return (edit(text) if name == module else text), file

    return CodeIndex(source)


#: A small build of the tiny robot: its sample table shrunk, few ECSW training states.
SMALL_TINY = """
[sample]
pod_ramps = 6
pod_steps = 20
tpwl_ramps = 4
tpwl_steps = 20
interpolation_points = 4
hold_steps = 10
settle_steps = 20
segment_steps = 400

[ecsw]
snapshots = 40
"""


def small_tiny_config(folder: Path, extra: str = "") -> Path:
    """``folder/small.toml``: the built-in tiny config with :data:`SMALL_TINY` for its
    ``[sample]`` table, without its ``[model]`` table (the ref is named after the file), and
    ``extra`` appended."""
    tiny = Path(__file__).resolve().parents[2] / "pipeline" / "configs" / "tiny.toml"
    head, _, rest = tiny.read_text().partition("[sample]")
    text = head + "[" + rest.split("\n[", 1)[1]
    text = text[:text.index("[model]")]
    path = folder / "small.toml"
    path.write_text(text + SMALL_TINY + extra)
    return path
