"""`softrom serve` and `softrom hil` end to end on the tiny robot's real model: a server
process answering over ZeroMQ, stopped by a request and by SIGINT, its recording read back
by the ``[log]`` reader, and a short hardware-in-the-loop run against the FEM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import zmq
from click.testing import CliRunner
from softrom.core.schema import validate_table
from softrom.pipeline.cli import main
from softrom.pipeline.commands.serve import HIL_KEYS, hil_report
from softrom.pipeline.config import load_config
from softrom.pipeline.graph import default_graph
from softrom.runtime.serve import HILRun
from softrom.stages.log import LOG_TABLE, read_log

ROOT = Path(__file__).resolve().parents[2]


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("serve") / "store"
    res = cli("run", "lqr", "--config", "tiny", "--store", root, "--jobs", "2", "--quiet")
    assert res.exit_code == 0, res.output
    return root


def rest_points(store: Path) -> np.ndarray:
    """The tiny robot's measured points at rest (k, 3), mm: a plausible measurement."""
    from softrom.runtime.loader import load

    cfg = load_config("tiny")
    keys = {s: k.key for s, k in default_graph().for_config(cfg).keys(cfg).items()}
    model = load(store, {s: keys[s] for s in ("pod", "tpwl", "discretize", "lqr")})
    k = model.y_ref.size // 6
    return model.y_ref[3 * k:].reshape(k, 3)


class Serve:
    """``softrom serve`` as a process on a free port, and a REQ client."""

    def __init__(self, store: Path, record: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "softrom.pipeline.cli", "serve", "--config", "tiny",
             "--store", str(store), "--zmq", "tcp://127.0.0.1:*", "--record", str(record),
             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        line = self.proc.stdout.readline()
        assert line, self.proc.stderr.read()
        ready = json.loads(line)
        assert ready["recording"] == str(record)
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.REQ)
        self.socket.setsockopt(zmq.RCVTIMEO, 20000)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(ready["ready"])

    def planner(self) -> int:
        """The process id of the server's planner process (its one child)."""
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        pids = [int(p) for p in children.split()
                if "softrom.runtime.planner" in Path(f"/proc/{p}/cmdline").read_text()]
        assert len(pids) == 1, children
        return pids[0]

    def ask(self, request) -> dict:
        self.socket.send(json.dumps(request).encode())
        return json.loads(self.socket.recv())

    def wait(self) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=30)
        self.socket.close()
        self.context.term()
        return self.proc.returncode, out, err


def read_back(folder: Path):
    table = tomllib.loads((folder / "softrom.toml").read_text())["log"]
    return read_log(validate_table("log", LOG_TABLE, table, folder), folder)


def test_serve_answers_records_and_stops_on_request(store, tmp_path, gone):
    y0 = rest_points(store)
    serve = Serve(store, tmp_path / "rec")
    planner = serve.planner()
    info = json.loads((tmp_path / "rec" / "run.json").read_text())
    lo, hi = np.array(info["u_min"]), np.array(info["u_max"])
    sent, points = [], []
    for k in range(30):
        y = y0 + 0.2 * np.sin(0.3 * k)
        reply = serve.ask({"t": 0.01 * k, "y": y.tolist()})
        assert reply["status"] in ("ok", "held"), reply
        u = np.array(reply["u"])
        assert u.shape == lo.shape and np.all((u >= lo) & (u <= hi))
        sent.append(u)
        points.append(y.ravel())
    bad = serve.ask({"t": 0.3, "y": y0[:1].tolist()})
    assert bad["status"] == "error" and f"expected {len(y0)} points" in bad["message"]
    stop = serve.ask({"cmd": "stop"})
    assert stop["status"] == "held" and stop["stats"]["requests"] == 32
    assert stop["stats"]["errors"] == 1
    code, out, _ = serve.wait()
    assert code == 0 and json.loads(out.splitlines()[-1])["ended"] == "stop"
    assert gone(planner, within=0.1)         # shut down before the server exited
    log = read_back(tmp_path / "rec")
    assert log.input_names == tuple(info["inputs"]) and log.dt == pytest.approx(0.01)
    assert np.array_equal(log.runs[0].u, np.array(sent))
    assert np.array_equal(log.runs[0].y, np.array(points))


def test_serve_sends_the_safe_inputs_on_sigint_and_exits_130(store, tmp_path, gone):
    y0 = rest_points(store)
    serve = Serve(store, tmp_path / "rec")
    planner = serve.planner()
    assert serve.ask({"t": 0.0, "y": y0.tolist()})["status"] in ("ok", "held")
    serve.proc.send_signal(signal.SIGINT)
    # The signal reaches the server's handler asynchronously: a request that crosses it is
    # still answered as usual (and recorded); the first one after it is the last, held.
    answered = 1
    for k in range(1, 50):
        last = serve.ask({"t": 0.01 * k, "y": y0.tolist()})
        if last["message"].startswith("interrupted"):
            break
        answered += 1
        time.sleep(0.05)
    assert last["status"] == "held" and last["message"].startswith("interrupted")
    code, out, _ = serve.wait()
    assert code == 130 and json.loads(out.splitlines()[-1])["ended"] == "interrupt"
    assert gone(planner, within=0.1)
    info = json.loads((tmp_path / "rec" / "run.json").read_text())
    assert info["ended"] == "interrupt" and info["rows"] == answered


def test_a_killed_server_leaves_no_planner_process_behind(store, tmp_path, gone):
    """SIGKILL gives the server no chance to stop its planner: the planner sees its socket
    closed and ends by itself."""
    serve = Serve(store, tmp_path / "rec")
    planner = serve.planner()
    assert serve.ask({"t": 0.0, "y": rest_points(store).tolist()})["status"] in ("ok", "held")
    serve.proc.kill()
    assert serve.wait()[0] == -signal.SIGKILL
    assert gone(planner)


def test_hil_runs_the_fem_against_the_served_controller(store, tmp_path):
    res = cli("hil", "--config", "tiny", "--store", store, "--duration", "3", "--json",
              "--record", tmp_path / "hil")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout[res.stdout.index("{"):])
    assert tuple(out) == HIL_KEYS and out["steps"] == 301
    assert set(out["latency_ms"]) == {"p50", "p99", "max"}
    assert 0 < out["latency_ms"]["p50"] <= out["latency_ms"]["p99"] <= out["latency_ms"]["max"]
    assert np.isfinite(out["mse_mm2"]) and out["rate_hz"] > 0
    info = json.loads((tmp_path / "hil" / "run.json").read_text())
    assert info["ended"] == "stop" and info["rows"] == 301
    log = read_back(tmp_path / "hil")
    u = log.runs[0].u
    assert u.shape == (301, len(info["inputs"]))
    assert np.all(u >= np.array(info["u_min"])) and np.all(u <= np.array(info["u_max"]))


def test_serve_refuses_what_it_cannot_do(tmp_path):
    both = cli("serve", "--config", "tiny", "--store", tmp_path / "s", "--zmq",
               "tcp://127.0.0.1:*", "--serial", "/dev/null")
    assert both.exit_code == 2 and "give --zmq or --serial, not both" in both.output
    missing = cli("serve", "--config", "tiny", "--store", tmp_path / "s")
    assert missing.exit_code == 2 and "is not up to date" in missing.output
    assert "pod is missing" in missing.output
    hil = cli("hil", "--config", "tiny", "--store", tmp_path / "s", "--duration", "3")
    assert hil.exit_code == 2 and "softrom run --config tiny" in hil.output


def test_hil_report_figures():
    K = 11
    t = np.arange(K) * 0.01
    z = np.zeros((K, 6))
    z[:, 3] = 1.0                                   # x off the target by 1 mm
    latency = np.r_[np.full(9, 0.5e-3), 2e-3, 20e-3]
    age = np.r_[np.nan, np.full(K - 1, 0.02)]
    run = HILRun(t, z, np.zeros((K, 2)), 0.01 * np.arange(K) * 1.25, latency, age,
                 ["ok"] * K, 0, 0.125, {"replans": 5})

    class Settings:
        settle_time = startup_time = 0.0
        duration = 0.1
        feedback_dt = 0.01
        box = (np.array([-50.0, -50.0]), np.array([50.0, 50.0]))
        axes = np.array([0, 1])

    out = hil_report(run, Settings(), lambda t: np.zeros((t.size, 2)))
    assert tuple(out) == HIL_KEYS
    assert out["mse_mm2"] == pytest.approx(1.0)     # 10 samples in [0, 0.1), each 1 mm²
    assert out["deadline_misses"] == 1 and out["steps"] == K
    assert out["latency_ms"]["p50"] == pytest.approx(0.5)
    assert out["latency_ms"]["max"] == pytest.approx(20.0)
    assert out["latency_ms"]["p99"] == pytest.approx(2.0 + 0.9 * 18.0)
    assert out["replans_per_s"] == pytest.approx(40.0)
    assert out["plan_age_ms"] == {"mean": pytest.approx(20.0), "max": pytest.approx(20.0)}
    assert out["rate_hz"] == pytest.approx(80.0)


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_serve_names_a_serial_port_it_cannot_open(store, tmp_path):
    res = cli("serve", "--config", "tiny", "--store", store, "--serial", tmp_path / "nothing",
              "--record", tmp_path / "rec")
    assert res.exit_code == 2 and "cannot open" in res.output


def test_serve_over_a_serial_pty_sends_one_last_safe_frame_on_sigint(store, tmp_path):
    import select
    import tty

    from softrom.runtime.serve import decode_inputs, encode_measurement

    y0 = rest_points(store)
    master, slave = os.openpty()
    tty.setraw(slave)
    proc = subprocess.Popen(
        [sys.executable, "-m", "softrom.pipeline.cli", "serve", "--config", "tiny", "--store",
         str(store), "--serial", f"/proc/self/fd/{slave}", "--record", str(tmp_path / "rec"),
         "--json"], stdout=subprocess.PIPE, text=True, cwd=ROOT, pass_fds=(slave,))

    def frame(m: int) -> bytes:
        data = b""
        while len(data) < 2 + m:
            assert select.select([master], [], [], 20)[0], "no input frame"
            data += os.read(master, 2 + m - len(data))
        return data

    try:
        assert "ready" in json.loads(proc.stdout.readline())
        info = json.loads((tmp_path / "rec" / "run.json").read_text())
        m, hi = len(info["inputs"]), np.array(info["u_max"])
        got = []
        for k in range(5):
            os.write(master, encode_measurement(5000 + 10 * k, y0 + 0.1 * k))
            reply = frame(m)
            assert reply[:2] == bytes([255, 254]) and max(reply[2:]) <= 254
            got.append(decode_inputs(reply, hi))
        proc.send_signal(signal.SIGINT)
        safe = frame(m)
        assert proc.wait(20) == 130
    finally:
        os.close(master)
        os.close(slave)
        if proc.poll() is None:
            proc.kill()
    assert safe[:2] == bytes([255, 254])
    log = read_back(tmp_path / "rec")
    assert np.array_equal(log.runs[0].u, np.array(got))
    sent = (y0 + 0.1 * np.arange(5)[:, None, None]).reshape(5, -1)
    assert np.array_equal(log.runs[0].y, sent.astype(np.float32).astype(float))
    assert json.loads(proc.stdout.read().splitlines()[-1])["ended"] == "interrupt"
