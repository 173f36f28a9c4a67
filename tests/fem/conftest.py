"""Fixtures of the fem tests: the paper's robot and the SoftRobots scenes (skipping when
../shared/data is absent)."""

from __future__ import annotations

import tomllib

import pytest
from femtest_helpers import (
    DIAMOND_MESH,
    FINGER_CONFIG,
    FINGER_MESH,
    PAPER_CONFIG,
    PNEUNET_CAVITY,
    PNEUNET_CONFIG,
    PNEUNET_VOLUME_MESH,
    TRUNK_CONFIG,
    TRUNK_MESH,
)


@pytest.fixture(scope="session")
def paper_table() -> dict:
    """The [robot] table of diamond-paper with the mesh from ../shared/data."""
    return _robot_table(PAPER_CONFIG, DIAMOND_MESH)


@pytest.fixture(scope="session")
def paper_robot(paper_table):
    from softrom.core.robot_table import load_robot

    return load_robot(paper_table, base_dir=PAPER_CONFIG.parent)


@pytest.fixture(scope="session")
def paper_fem(paper_robot):
    from softrom.fem import FEM

    return FEM(paper_robot)


def _robot_table(config, mesh) -> dict:
    """A config's [robot] table with its mesh from ../shared/data; skip when it is absent."""
    if not mesh.is_file():
        pytest.skip(f"reference mesh absent: {mesh} not found")
    with open(config, "rb") as fh:
        table = tomllib.load(fh)["robot"]
    table["mesh"] = str(mesh)
    return table


@pytest.fixture(scope="session")
def trunk_table() -> dict:
    """The [robot] table of pipeline/configs/trunk.toml with the mesh from ../shared/data."""
    return _robot_table(TRUNK_CONFIG, TRUNK_MESH)


@pytest.fixture(scope="session")
def finger_table() -> dict:
    """The [robot] table of pipeline/configs/finger.toml with the mesh from ../shared/data."""
    return _robot_table(FINGER_CONFIG, FINGER_MESH)


@pytest.fixture(scope="session")
def pneunet_table() -> dict:
    """The [robot] table of pipeline/configs/pneunet.toml with the mesh from ../shared/data
    (the cavity surface is read beside it)."""
    if not PNEUNET_CAVITY.is_file():
        pytest.skip(f"reference cavity surface absent: {PNEUNET_CAVITY} not found")
    return _robot_table(PNEUNET_CONFIG, PNEUNET_VOLUME_MESH)
