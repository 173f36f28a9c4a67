"""Fixtures of the runtime tests: the paper's one-point ROM and a PWA model built from it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from softrom.runtime.model import DiscreteModel, ReducedModel

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def need_data() -> Path:
    """The shared reference data folder, or skip."""
    if not (DATA / "sofa" / "pod_basis.npz").is_file():
        pytest.skip(f"reference data not found at {DATA.resolve()} (../shared/data beside "
                    f"the checkout)")
    return DATA


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return need_data()


@pytest.fixture(scope="session")
def paper_model(data_dir):
    """The paper's linearisation at the unactuated equilibrium, R = 1e-5 gains."""
    from softrom.runtime.reference_data import paper_linear_model

    return paper_linear_model(data_dir)


@pytest.fixture(scope="session")
def rompc_model(data_dir):
    """The ROMPC baseline's model (LQR R = 1e-4, method.md §8)."""
    from softrom.runtime.reference_data import paper_linear_model

    return paper_linear_model(data_dir, r_weight=1e-4)


def replicate(model: ReducedModel, points: np.ndarray, gain_scale=None) -> ReducedModel:
    """A PWA model whose points all carry ``model``'s (single) affine model.

    Its dynamics are exactly linear, so anything the SCP does on it must agree with one QP
    on the linear model.
    """
    N = len(points)
    rates = {dt: DiscreteModel(dt, np.repeat(dm.A, N, 0), np.repeat(dm.B, N, 0),
                               np.repeat(dm.d, N, 0)) for dt, dm in model.rates.items()}
    gains = np.repeat(model.gains, N, 0)
    return ReducedModel(points, np.zeros((N, model.n_inputs)), rates, gains, model.gain_dt,
                        model.C_z, model.z_ref, model.C_y, model.y_ref, model.metric_weights)


@pytest.fixture(scope="session")
def linear_pwa(paper_model):
    """40 × 3 points along a random-input rollout of the paper's linear ROM."""
    rng = np.random.default_rng(0)
    u = np.repeat(rng.uniform(0, 6000, (40, 4)), 3, axis=0)
    X, _ = paper_model.rollout(np.zeros(42), u, 0.05)
    return replicate(paper_model, X)


@pytest.fixture(autouse=True)
def _single_threaded_blas():
    """Tests call the online kernels directly: keep BLAS single-threaded as the loop does."""
    from softrom.runtime.threads import single_threaded_blas

    with single_threaded_blas():
        yield
