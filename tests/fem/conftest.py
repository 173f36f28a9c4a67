"""Fixtures of the fem tests: the paper's robot (skipping when ../shared/data is absent)."""

from __future__ import annotations

import tomllib

import pytest
from femtest_helpers import DIAMOND_MESH, PAPER_CONFIG


@pytest.fixture(scope="session")
def paper_table() -> dict:
    """The [robot] table of diamond-paper with the mesh from ../shared/data."""
    if not DIAMOND_MESH.is_file():
        pytest.skip(f"paper data absent: {DIAMOND_MESH} not found")
    with open(PAPER_CONFIG, "rb") as fh:
        table = tomllib.load(fh)["robot"]
    table["mesh"] = str(DIAMOND_MESH)
    return table


@pytest.fixture(scope="session")
def paper_robot(paper_table):
    from softrom.fem import load_robot

    return load_robot(paper_table, base_dir=PAPER_CONFIG.parent)


@pytest.fixture(scope="session")
def paper_fem(paper_robot):
    from softrom.fem import FEM

    return FEM(paper_robot)
