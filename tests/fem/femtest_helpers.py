"""Helpers of the fem tests: paths of the paper's data, a structured beam mesh."""

from __future__ import annotations

import math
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


# ----------------------------------------------------------------- SoftRobots scenes

TRUNK_MESH = SHARED / "meshes" / "trunk.vtk"
FINGER_MESH = SHARED / "meshes" / "finger.vtk"
PNEUNET_VOLUME_MESH = SHARED / "meshes" / "pneunet.vtk"
PNEUNET_CAVITY = SHARED / "meshes" / "pneunet_cavity.stl"
TRUNK_CONFIG = REPO / "pipeline" / "configs" / "trunk.toml"
PNEUNET_CONFIG = REPO / "pipeline" / "configs" / "pneunet.toml"
FINGER_CONFIG = REPO / "pipeline" / "configs" / "finger.toml"


def _quat_product(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """splib3's ``Quat.product`` (x, y, z, w), operation for operation."""
    ra, rb = float(qa[3]), float(qb[3])
    ia, ib = np.array(qa[:3]), np.array(qb[:3])
    return np.hstack((ra * ib + rb * ia + np.cross(ia, ib), [ra * rb - np.dot(ia, ib)]))


def _rotate_from_quat(v: np.ndarray, q: np.ndarray) -> np.ndarray:
    """splib3's ``Vec3.rotateFromQuat``: the imaginary part of q (v, 0) q⁻¹."""
    conj = np.array([-q[0], -q[1], -q[2], q[3]])
    inverse = conj / np.linalg.norm(q) ** 2
    return _quat_product(q, _quat_product(np.hstack((v, [0.0])), inverse))[:3]


def trunk_cable_points() -> dict[str, np.ndarray]:
    """The 8 cable paths of SoftRobots' Trunk scene, in the scene's order L0–L3, S0–S3.

    The scene's construction (a = 10, b = 2, length 195, d = normalise(0, b − a, 195), cable
    i rotated about z by θ = 1.57 i rad through splib3's quaternions) evaluated with the
    scene's own floating-point operations. Long cables have 21 points, short ones 10; the
    first point is on the body (no pull point).

    Returns
    -------
    dict of name → ndarray, shape (n, 3), mm
    """
    a, b, length = 10.0, 2.0, 195.0
    first = [[0.0, a, 0.0], [-a, 0.0, 0.0], [0.0, -a, 0.0], [a, 0.0, 0.0]]
    d = np.array([0.0, b - a, length])
    d = d / math.sqrt(float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))
    cables: dict[str, np.ndarray] = {}
    for kind, count in (("L", 20), ("S", 9)):
        for i in range(4):
            theta = 1.57 * i
            q = np.array([0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0)])
            path = []
            for k in range(0, 20, 2):
                for z0 in (21, 27):
                    v = np.array([d[0], d[1] * 17.5 * (k / 2) + a, d[2] * 17.5 * (k / 2) + z0])
                    path.append(_rotate_from_quat(v, q))
            cables[f"cable{kind}{i}"] = np.vstack([first[i], *path[:count]])
    return cables
