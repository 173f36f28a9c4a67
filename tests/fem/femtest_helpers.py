"""Helpers of the fem tests: paths of the paper's data, a structured beam mesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / ".." / "shared" / "data"
DIAMOND_MESH = SHARED / "meshes" / "diamond.vtu"
SOFA = SHARED / "sofa"
PAPER_CONFIG = REPO / "pipeline" / "configs" / "diamond-paper.toml"


def beam_mesh(length: float, width: float, height: float, nx: int, ny: int, nz: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Structured tet mesh of the box [0, L] × [−W/2, W/2] × [−H/2, H/2], 6 tets per cell.

    Returns points (N, 3) and positively oriented tets (E, 4).
    """
    xs = np.linspace(0, length, nx + 1)
    ys = np.linspace(-width / 2, width / 2, ny + 1)
    zs = np.linspace(-height / 2, height / 2, nz + 1)
    gx, gy, gz = np.meshgrid(xs, ys, zs, indexing="ij")
    points = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    idx = np.arange(len(points)).reshape(nx + 1, ny + 1, nz + 1)
    c = np.array([idx[:-1, :-1, :-1], idx[1:, :-1, :-1], idx[1:, 1:, :-1], idx[:-1, 1:, :-1],
                  idx[:-1, :-1, 1:], idx[1:, :-1, 1:], idx[1:, 1:, 1:], idx[:-1, 1:, 1:]])
    c = c.reshape(8, -1).T                                   # (cells, 8) hex corners
    # Kuhn split of each cube along its 0–6 diagonal: a conforming mesh
    kuhn = [(0, 1, 2, 6), (0, 2, 3, 6), (0, 3, 7, 6), (0, 7, 4, 6), (0, 4, 5, 6), (0, 5, 1, 6)]
    tets = np.concatenate([c[:, list(k)] for k in kuhn])
    p = points[tets]
    vol = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))
    tets[vol < 0] = tets[vol < 0][:, [0, 1, 3, 2]]
    return points, tets


def beam_table(mesh_path: str, length: float = 100.0, **overrides) -> dict:
    """A [robot] table for a beam mesh clamped at x = 0 with one cable at the tip."""
    table = {
        "mesh": mesh_path, "young_modulus": 50_000.0, "poisson_ratio": 0.3, "total_mass": 0.05,
        "rayleigh_mass": 0.1, "rayleigh_stiffness": 0.05, "gravity": [0.0, 0.0, -9810.0],
        "dt": 0.01, "fixed_box": [-1e-6, -100.0, -100.0, 1e-6, 100.0, 100.0],
        "cables": [{"name": "tip", "attachment": [length, 0.0, 0.0],
                    "pull_point": [length, 0.0, -1e6], "max_tension": 100.0}],
        "end_effector": 0, "measured_nodes": [0],
    }
    table.update(overrides)
    return table


def sofa_file(name: str) -> Path:
    path = SOFA / name
    if not path.is_file():
        pytest.skip(f"SOFA reference data absent: {path} not found")
    return path
