"""Loading models from a store: the design's artifact layout, digests, bad artifacts."""

from __future__ import annotations

import hashlib
import time

import numpy as np
import pytest
from softrom.pipeline.store import Store
from softrom.runtime.experiment import ModelMismatch, build_controller
from softrom.runtime.loader import LoadError, load, load_linear
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task


def _key(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _publish(store: Store, stage: str, datasets: dict, attrs: dict, inputs: dict) -> str:
    key = _key(stage + repr(sorted(inputs.items())))
    w = store.begin(stage, key)
    for name, data in datasets.items():
        w.write(name, data, units="1", description=name)
        if name.endswith("/A"):
            w.h5()[name.split("/")[0]].attrs["dt"] = float(name.split("/")[0][3:])
    w.attrs.update(attrs)
    w.publish({"code_version": 1, "parameters": {}, "inputs": inputs})
    return key


def publish_model(store: Store, model, name: str = "toy", digest: str = "robot-a") -> dict:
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
    ln = _publish(store, "linear", lin, {}, {"pod": pod})
    keys = {"lqr": lk, "linear": ln}
    store.write_ref(name, keys)
    return {"pod": pod, "tpwl": tpwl, "discretize": dk, "lqr": lk, "linear": ln}


@pytest.fixture()
def store(tmp_path, linear_pwa):
    s = Store(tmp_path / "store")
    keys = publish_model(s, linear_pwa)
    return s, keys


def test_load_round_trip(store, linear_pwa):
    s, keys = store
    t = time.perf_counter()
    model = load(s.root, "toy")
    assert time.perf_counter() - t < 1.0
    np.testing.assert_array_equal(model.points, linear_pwa.points)
    for dt in (0.05, 0.01):
        np.testing.assert_array_equal(model.rate(dt).A, linear_pwa.rate(dt).A)
    np.testing.assert_array_equal(model.gains, linear_pwa.gains)
    np.testing.assert_array_equal(model.metric_weights, linear_pwa.metric_weights)
    assert model.metadata["robot_digest"] == "robot-a"
    assert model.metadata["measured_nodes"] == [1354, 726, 139, 1445, 729]
    assert model.provenance["tpwl"] == keys["tpwl"]
    # By key prefix as well as by ref.
    assert load(s, keys["lqr"][:10]).n_points == linear_pwa.n_points
    lin, L = load_linear(s, "toy")
    assert lin.n_points == 1 and L.shape == (42, 30)


def test_corrupt_artifact_is_named(store):
    s, keys = store
    path = s.artifact_dir("discretize", keys["discretize"]) / "data.h5"
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(LoadError, match=rf"discretize/{keys['discretize'][:12]}.*data.h5"):
        load(s, "toy")


def test_missing_stage_and_ref(tmp_path, store):
    s, keys = store
    with pytest.raises(LoadError, match=r"'nope'.*refs: toy"):
        load(s, "nope")
    with pytest.raises(LoadError, match=r"no 'tpwl' artifact.*softrom run tpwl"):
        load(s, keys["linear"])  # the linear model's closure has no tpwl


def test_model_of_another_robot_is_refused(store):
    s, _ = store
    with pytest.raises(ModelMismatch, match=r"built for robot robot-a.*plant is robot robot-b"):
        build_controller("tpwl", s, "toy", ControlSettings(), make_task("figure8"),
                         plant_digest="robot-b")
