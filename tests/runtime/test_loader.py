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
