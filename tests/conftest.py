"""Fixtures shared by the rooms' tests."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest


def process_gone(pid: int, within: float = 10.0) -> bool:
    """Whether process ``pid`` has ended within ``within`` s (a zombie not yet reaped by
    its parent has)."""
    end = time.monotonic() + within
    while True:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        except (FileNotFoundError, ProcessLookupError):
            return True
        if state in ("Z", "X"):
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.02)


@pytest.fixture
def gone() -> Callable[..., bool]:
    """:func:`process_gone`: ``gone(pid, within=10.0)``, whether a process has ended."""
    return process_gone
