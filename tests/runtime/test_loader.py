"""Loading models from a store: the design's artifact layout, digests, bad artifacts."""

from __future__ import annotations

import time

import numpy as np
import pytest
from softrom.runtime.experiment import ModelMismatch, build_controller
from softrom.runtime.loader import LoadError, load, load_linear
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import make_task
from softrom.store import Store


@pytest.fixture()
def store(tmp_path, linear_pwa, publish_model):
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


def test_koopman_round_trip_keeps_the_fit_errors(tmp_path, publish_artifact):
    from softrom.runtime.loader import load_koopman

    s = Store(tmp_path / "store")
    p, m = 11, 4
    exps = np.zeros((p, 10), dtype=np.int64)
    for i in range(1, 11):
        exps[i, i - 1] = 1
    arrays = {"A": 0.5 * np.eye(p), "B": np.full((p, m), 1e-6), "exponents": exps,
              "scale_center": np.zeros(10), "scale_half_range": np.ones(10),
              "position_index": np.arange(1, 4)}
    attrs = {"dt": 0.05, "robot_digest": "robot-a", "one_step_rms_mm": 0.12,
             "open_loop_max_mm": 3.4, "open_loop_horizon_s": 1.0, "n_train": 800, "n_test": 200}
    key = publish_artifact(s, "koopman", arrays, attrs, {})
    model = load_koopman(s, key)
    np.testing.assert_array_equal(model.A, arrays["A"])
    assert model.dt == 0.05
    assert model.errors == {"one_step_rms_mm": 0.12, "open_loop_max_mm": 3.4,
                            "open_loop_horizon_s": 1.0, "n_train": 800.0, "n_test": 200.0}


def test_gc_waits_for_a_reader(store):
    """The loader holds the store's reader lock: gc cannot remove what is being read."""
    import threading

    s, _ = store
    waited, done = [], threading.Event()

    def collect():
        s.gc(on_wait=waited.append)
        done.set()

    with s.reading():
        worker = threading.Thread(target=collect)
        worker.start()
        for _ in range(200):
            if waited:
                break
            time.sleep(0.01)
        assert waited and "exclusive store lock" in waited[0]
        assert not done.is_set()                      # gc is blocked while we read
    worker.join(10)
    assert done.is_set()


def test_loading_from_a_missing_store_creates_nothing(tmp_path):
    with pytest.raises(LoadError):
        load(tmp_path / "no-store", "toy")
    assert not (tmp_path / "no-store").exists()


def _republish(s, publish_artifact, keys, stage, drop=(), attrs=None, **replace):
    """The model's artifacts with ``stage`` re-published from its own data file, without the
    datasets ``drop``, with ``replace`` arrays and root attrs ``attrs`` (default: its own)."""
    import h5py

    with h5py.File(s.artifact_dir(stage, keys[stage]) / "data.h5") as f:
        arrays = {}
        f.visititems(lambda p, o: arrays.__setitem__(p, o[()]) if hasattr(o, "shape") else None)
        own = dict(f.attrs)
    for p in drop:
        del arrays[p]
    arrays.update(replace)
    key = publish_artifact(s, stage, arrays, own if attrs is None else attrs, {"drop": drop})
    return {**keys, stage: key}


def test_a_missing_dataset_is_named_with_its_artifact(store, publish_artifact):
    s, keys = store
    broken = _republish(s, publish_artifact, keys, "lqr", drop=("gain",))
    with pytest.raises(LoadError, match=rf"^lqr/{broken['lqr'][:12]} \(.*data.h5\): no dataset "
                                        r"'gain', which the lqr contract declares "
                                        r"\(N, m, 2r\); rebuild it with `softrom run lqr`$"):
        load(s, broken)
    broken = _republish(s, publish_artifact, keys, "linear", drop=("dt_0.01/observer_gain",))
    with pytest.raises(LoadError, match=rf"^linear/{broken['linear'][:12]} .*no dataset "
                                        r"'dt_0.01/observer_gain'"):
        load_linear(s, broken)


def test_a_dataset_of_the_wrong_rank_is_named(store, publish_artifact):
    s, keys = store
    broken = _republish(s, publish_artifact, keys, "lqr", gain=np.zeros((120, 4)))
    with pytest.raises(LoadError, match=r"lqr/.*dataset 'gain' has 2 dimension\(s\) \(120, 4\), "
                                        r"the contract declares \(N, m, 2r\)"):
        load(s, broken)
    broken = _republish(s, publish_artifact, keys, "pod", C_z=np.zeros((5, 42)))
    with pytest.raises(LoadError, match=r"pod/.*dataset 'C_z' has length 5 along axis 0"):
        load(s, broken)


@pytest.mark.parametrize(("stage", "attr", "loader"), [
    ("lqr", "dt", load),                       # was 0.01
    ("tpwl", "metric_weights", load),          # was the paper's W
    ("pod", "robot_digest", load),
    ("linear", "feedback_dt", load_linear),
])
def test_a_missing_attribute_is_an_error_not_a_default(store, publish_artifact, stage, attr,
                                                       loader):
    import h5py

    s, keys = store
    with h5py.File(s.artifact_dir(stage, keys[stage]) / "data.h5") as f:
        attrs = {k: v for k, v in f.attrs.items() if k != attr}
    broken = _republish(s, publish_artifact, keys, stage, attrs=attrs)
    with pytest.raises(LoadError, match=rf"^{stage}/{broken[stage][:12]} \(.*data.h5\): no "
                                        rf"attribute '{attr}', which the {stage} contract "
                                        rf"declares"):
        loader(s, broken)


def test_a_rate_group_without_its_dt_is_named(store, publish_artifact):
    import h5py

    s, keys = store
    w = s.begin("discretize", "d" * 64)
    with h5py.File(s.artifact_dir("discretize", keys["discretize"]) / "data.h5") as f:
        for g in f:
            for k in f[g]:
                w.write(f"{g}/{k}", f[g][k][()], units="1", description=k)
            if g != "dt_0.05":
                w.h5()[g].attrs["dt"] = f[g].attrs["dt"]
    w.publish({"code_version": 1, "parameters": {}, "inputs": {}})
    with pytest.raises(LoadError, match=r"discretize/dddddddddddd .*no attribute 'dt' of group "
                                        r"'dt_0.05'"):
        load(s, {**keys, "discretize": "d" * 64})


def _ssm_artifact(s, publish_artifact, **attrs):
    r, p, n_y = 2, 5, 3
    arrays = {"V": np.eye(n_y, r), "W": np.zeros((n_y, p)), "R": np.zeros((r, p)),
              "B": np.zeros((r, 4)), "exponents": np.zeros((p, r), dtype=np.int64),
              "y_eq": np.zeros(n_y), "ee_equilibrium": np.zeros(3), "ee_range": np.zeros((2, 3))}
    return publish_artifact(s, "ssm", arrays, attrs, {})


def test_ssm_metadata_has_no_defaults(tmp_path, publish_artifact):
    from softrom.runtime.loader import load_koopman, load_ssm

    s = Store(tmp_path / "store")
    key = _ssm_artifact(s, publish_artifact, dt=0.01, delays=0, n_out=3, state_bound=1.0,
                        robot_digest="robot-a", inputs=["c0", "c1", "c2", "c3"])
    with pytest.raises(LoadError, match=rf"ssm/{key[:12]} .*no attribute 'end_effector'"):
        load_ssm(s, key)          # was -1
    koop = {"A": np.eye(11), "B": np.zeros((11, 4)), "exponents": np.zeros((11, 10), int),
            "scale_center": np.zeros(10), "scale_half_range": np.ones(10),
            "position_index": np.arange(1, 4)}
    key = publish_artifact(s, "koopman", koop, {"dt": 0.05}, {})
    with pytest.raises(LoadError, match=rf"koopman/{key[:12]} .*no attribute 'robot_digest'"):
        load_koopman(s, key)      # was None
