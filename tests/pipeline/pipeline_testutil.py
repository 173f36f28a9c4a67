"""Helpers of the pipeline tests that run the ``softrom`` CLI in subprocesses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def softrom(*args: str, env: dict[str, str], cwd: Path | None = None,
            timeout: float = 60) -> subprocess.CompletedProcess[str]:
    """Run the softrom CLI in a subprocess."""
    return subprocess.run([sys.executable, "-m", "softrom.pipeline.cli", *args], env=env,
                          cwd=cwd, capture_output=True, text=True, timeout=timeout)


def softrom_popen(*args: str, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "softrom.pipeline.cli", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def statuses(stdout: str) -> dict[str, str]:
    """``{stage: "ran"|"cached"}`` from the lines ``softrom run`` prints."""
    out = {}
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1] in ("ran", "cached"):
            out[parts[0]] = parts[1]
    return out
