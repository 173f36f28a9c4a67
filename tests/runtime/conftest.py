"""Fixtures of the runtime tests: the paper's one-point ROM and a PWA model built from it."""

from __future__ import annotations

import hashlib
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
    """The ROMPC baseline's model (LQR R = 1e-4, docs/method.md, linear stage)."""
    from softrom.runtime.reference_data import paper_linear_model

    return paper_linear_model(data_dir, r_weight=1e-4)


def replicate(model: ReducedModel, points: np.ndarray) -> ReducedModel:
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
def replicated():
    """:func:`replicate`, for tests that build their models themselves."""
    return replicate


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
    from softrom.fem._blas import single_threaded

    with single_threaded():
        yield


def _key(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _publish(store, stage: str, datasets: dict, attrs: dict, inputs: dict) -> str:
    key = _key(stage + repr(sorted(inputs.items())) + repr(sorted(map(str, attrs.items()))))
    w = store.begin(stage, key)
    for name, data in datasets.items():
        w.write(name, data, units="1", description=name)
        if name.endswith("/A"):
            w.h5()[name.split("/")[0]].attrs["dt"] = float(name.split("/")[0][3:])
    w.attrs.update(attrs)
    w.publish({"code_version": 1, "parameters": {}, "inputs": inputs})
    return key


def _publish_model(store, model, name: str = "toy", digest: str = "robot-a",
                   extra: dict | None = None) -> dict:
    """Write pod/tpwl/discretize/lqr/linear artifacts of ``model`` as the stages do."""
    r = model.n_state // 2
    pod = _publish(store, "pod", {"basis": np.eye(3 * 5, r), "q_ref": np.zeros(15),
                                  "C_z": model.C_z, "z_ref": model.z_ref, "C_y": model.C_y,
                                  "y_ref": model.y_ref},
                   {"snapshot": "velocity_increment", "robot_digest": digest,
                    "end_effector": 1354, "measured_nodes": np.array([1354, 726, 139, 1445,
                                                                      729])}, {})
    tpwl = _publish(store, "tpwl", {"x": model.points, "u": model.point_inputs},
                    {"metric_weights": model.metric_weights}, {"pod": pod})
    disc = {}
    for dt, dm in model.rates.items():
        g = f"dt_{dt:g}"
        disc.update({f"{g}/A": dm.A, f"{g}/B": dm.B, f"{g}/d": dm.d})
    dk = _publish(store, "discretize", disc, {}, {"tpwl": tpwl})
    lk = _publish(store, "lqr", {"gain": model.gains, "Q": np.eye(6), "R": np.eye(4)},
                  {"dt": model.gain_dt}, {"discretize": dk})
    lin = {"x": model.points[0], "u": model.point_inputs[0]}
    for dt, dm in model.rates.items():
        g = f"dt_{dt:g}"
        lin.update({f"{g}/A": dm.A[0], f"{g}/B": dm.B[0], f"{g}/d": dm.d[0]})
    lin["dt_0.01/gain"] = model.gains[0]
    lin["dt_0.01/observer_gain"] = np.zeros((model.n_state, model.C_y.shape[0]))
    ln = _publish(store, "linear", lin, {"feedback_dt": 0.01}, {"pod": pod})
    keys = {"lqr": lk, "linear": ln, **(extra or {})}
    store.write_ref(name, keys)
    return {"pod": pod, "tpwl": tpwl, "discretize": dk, "lqr": lk, "linear": ln}


@pytest.fixture(scope="session")
def publish_model():
    """``publish_model(store, model, name, digest, extra)``: artifacts as the stages write them."""
    return _publish_model


@pytest.fixture(scope="session")
def publish_artifact():
    """``publish_artifact(store, stage, datasets, attrs, inputs) -> key``."""
    return _publish
