"""The controller server: requests and replies over a real ZeroMQ socket and over a
pseudo-terminal pair speaking SoftRobots' serial framing, every fault answered with the safe
inputs, every run recorded in the ``[log]`` format and read back by ``read_log``.

The controller is a small double of ``controller_for``'s interface whose inputs are an exact
function of the request, so every reply can be checked number by number.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zmq
from softrom.core.schema import validate_table
from softrom.runtime.recording import LOG_SNIPPET, Recorder
from softrom.runtime.serve import (
    FrameError,
    FrameReader,
    Server,
    decode_inputs,
    encode_inputs,
    encode_measurement,
    on_signals,
    parse_request,
    serve_serial,
    serve_zmq,
)
from softrom.stages.log import LOG_TABLE, read_log

U_MAX = np.array([100.0, 200.0])


@dataclass
class Stats:
    calls: int = 0
    solve_s: float = 0.0
    fallbacks: int = 0
    deadline_misses: int = 0
    rejected: int = 0
    replans: int = 0


class Double:
    """u = clip(t + x of point j, limits); NaN measurements rejected with the last inputs."""

    kind = "double"
    inputs = ("c1", "c2")
    n_measured = 2
    dt = 0.01

    def __init__(self, fail_at: float | None = None) -> None:
        self.u_min = np.zeros(2)
        self.u_max = U_MAX.copy()
        self.fail_at = fail_at
        self.times: list[float] = []
        self.resets = 0
        self.closed = False
        self.prepared = 0
        self.reset()

    def reset(self) -> None:
        self.resets += 1
        self.stats = Stats()
        self.u = np.zeros(2)
        self.status, self.message = "ok", ""
        self.plan_t = 0.0

    def answer(self, t, y):
        y = np.asarray(y, dtype=float).reshape(self.n_measured, 3)
        self.times.append(t)
        self.stats.calls += 1
        if self.fail_at is not None and t >= self.fail_at:
            raise RuntimeError("planner exploded")
        if not np.isfinite(y).all():
            self.stats.rejected += 1
            self.status, self.message = "error", "measurement rejected: NaN"
            return self.u.copy()
        self.status, self.message = "ok", ""
        if t - self.plan_t >= 0.05:
            self.plan_t = t
            self.stats.replans += 1
        self.u = np.clip(t + y[:, 0], self.u_min, self.u_max)
        return self.u.copy()

    def prepare(self):
        self.prepared += 1

    def plan_age(self, t):
        return t - self.plan_t

    def safe_inputs(self):
        return np.array([1.0, 2.0])

    def close(self):
        self.closed = True


def points(k: int) -> np.ndarray:
    """The measurement of step k: two points, x = 10 k and 20 + k (mm)."""
    return np.array([[10.0 * k, -3.5, 1.25], [20.0 + k, 0.5, -7.0]])


class ZmqServer:
    """``serve_zmq`` on a free port in a thread, and a REQ client."""

    def __init__(self, server: Server) -> None:
        self.server = server
        self.endpoint: str | None = None
        ready = threading.Event()

        def on_ready(endpoint: str) -> None:
            self.endpoint = endpoint
            ready.set()

        self.result: list[str] = []
        self.thread = threading.Thread(
            target=lambda: self.result.append(serve_zmq(server, "tcp://127.0.0.1:*",
                                                        ready=on_ready)), daemon=True)
        self.thread.start()
        assert ready.wait(10)
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.REQ)
        self.socket.setsockopt(zmq.RCVTIMEO, 5000)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(self.endpoint)

    def ask(self, request) -> dict:
        raw = request if isinstance(request, bytes) else json.dumps(request).encode()
        self.socket.send(raw)
        return json.loads(self.socket.recv())

    def close(self) -> str:
        self.thread.join(5)
        self.socket.close()
        self.context.term()
        assert not self.thread.is_alive()
        return self.result[0]


def test_the_server_answers_on_the_feedback_core_and_gives_it_back():
    from softrom.runtime.planner import core_split

    class Where(Double):
        def answer(self, t, y):
            self.cores = os.sched_getaffinity(0)
            return super().answer(t, y)

    where = Where()
    before = os.sched_getaffinity(0)
    srv = ZmqServer(Server(where))
    srv.ask({"t": 0.0, "y": points(0).tolist()})
    srv.ask({"cmd": "stop"})
    assert srv.close() == "stop"
    assert where.cores == set(core_split()[0])
    assert os.sched_getaffinity(0) == before


def test_a_rehearsal_repeats_the_last_answers_decoding_and_changes_nothing():
    server = Server(Double())
    server.rehearse()                                   # nothing answered yet: nothing to do
    data = json.dumps({"t": 0.0, "y": points(0).tolist()}).encode()
    reply = server.handle(data)
    before = (server.requests, server.errors, server.exceptions, list(server.controller.times))
    server.rehearse()
    assert (server.requests, server.errors, server.exceptions,
            list(server.controller.times)) == before
    assert server.handle(json.dumps({"t": 0.01, "y": points(1).tolist()}).encode()).u == \
        pytest.approx(np.clip(0.01 + points(1)[:, 0], 0, U_MAX), abs=0, rel=1e-15)
    assert reply.status == "ok"


def test_the_zmq_server_rehearses_before_each_request_at_the_robots_rate():
    class Counting(Server):
        rehearsals = 0

        def rehearse(self):
            Counting.rehearsals += 1
            super().rehearse()

    srv = ZmqServer(Counting(Double()))
    for k in range(6):                      # at the controller's rate, 10 ms apart
        srv.ask({"t": 0.01 * k, "y": points(k).tolist()})
        time.sleep(0.01)
    srv.ask({"cmd": "stop"})
    assert srv.close() == "stop"
    assert Counting.rehearsals >= 4


def test_request_reply_over_zmq_reset_and_stop():
    double = Double()
    srv = ZmqServer(Server(double))
    for k in range(6):
        reply = srv.ask({"t": 0.01 * k, "y": points(k).tolist()})
        assert reply["status"] == "ok" and reply["message"] == ""
        assert reply["u"] == pytest.approx(np.clip(0.01 * k + points(k)[:, 0], 0, U_MAX),
                                           abs=0, rel=1e-15)
    assert reply["plan_age_s"] == pytest.approx(0.05 - 0.05, abs=1e-12)
    # A flat list is the same measurement.
    flat = srv.ask({"t": 0.06, "y": points(6).ravel().tolist()})
    assert flat["u"] == [0.06 + 60.0, 0.06 + 26.0]
    reset = srv.ask({"cmd": "reset"})
    assert reset["status"] == "held" and reset["u"] == [1.0, 2.0] and double.resets == 2
    again = srv.ask({"t": 0.0, "y": points(1).tolist()})    # the clock restarts after reset
    assert again["status"] == "ok" and again["u"] == [10.0, 21.0]
    stop = srv.ask({"cmd": "stop"})
    assert stop["status"] == "held" and stop["u"] == [1.0, 2.0]
    assert stop["stats"]["calls"] == 1 and stop["stats"]["requests"] == 10
    assert stop["stats"]["errors"] == 0 and stop["stats"]["exceptions"] == 0
    assert srv.close() == "stop"
    assert double.prepared == 8                 # after each answered measurement's reply


def test_the_rest_of_a_step_comes_after_its_reply_and_before_the_next_answer():
    """The server sends the reply first; the controller's next-step work follows it, and
    precedes the next answer however soon the next request comes."""
    double = Double()
    events: list[str] = []
    answer, prepare = double.answer, double.prepare
    double.answer = lambda t, y: events.append("answer") or answer(t, y)
    double.prepare = lambda: events.append("prepare") or prepare()
    srv = ZmqServer(Server(double))
    replies = [srv.ask({"t": 0.01 * k, "y": points(k).tolist()}) for k in range(20)]
    srv.ask({"cmd": "stop"})
    assert srv.close() == "stop"
    assert [r["u"] for r in replies] == [
        np.clip(0.01 * k + points(k)[:, 0], 0, U_MAX).tolist() for k in range(20)]
    assert events == ["answer", "prepare"] * 20


MALFORMED = [
    (b"{not json", "not JSON"),
    (b"\xff\xfe", "not JSON"),
    (b"[1, 2]", "JSON object"),
    ({"t": 0.1}, "missing key 'y'"),
    ({"y": points(0).tolist()}, "missing key 't'"),
    ({"t": 0.1, "y": points(0).tolist(), "seq": 3}, "unknown key(s) 'seq'"),
    ({"t": "0.1", "y": points(0).tolist()}, "t: not a number"),
    ({"t": True, "y": points(0).tolist()}, "t: not a number"),
    (b'{"t": NaN, "y": [[0,0,0],[0,0,0]]}', "t: must be a finite number"),
    ({"t": 0.1, "y": points(0)[:1].tolist()}, "y: 1 points, expected 2 points"),
    ({"t": 0.1, "y": [[0, 0], [0, 0, 0]]}, "y[0]: 2 coordinates, expected 3"),
    ({"t": 0.1, "y": [[0, 0, 0], [0, "a", 0]]}, "y[1][1]: not a number"),
    ({"t": 0.1, "y": [0, 0, 0, 0, 0]}, "y: 5 numbers, expected 2 points"),
    ({"t": 0.1, "y": 3}, "y: expected a list"),
    ({"cmd": "pause"}, "unknown command"),
]


def test_malformed_requests_get_the_safe_inputs_and_the_server_keeps_answering():
    double = Double()
    srv = ZmqServer(Server(double))
    assert srv.ask({"t": 0.5, "y": points(1).tolist()})["u"] == [10.5, 21.5]
    for request, problem in MALFORMED:
        reply = srv.ask(request)
        assert reply["status"] == "error", request
        assert problem in reply["message"], (request, reply["message"])
        assert reply["u"] == [1.0, 2.0]
    back = srv.ask({"t": 0.4, "y": points(1).tolist()})
    assert back["status"] == "error" and "before the previous request's t = 0.5" in \
        back["message"]
    ok = srv.ask({"t": 0.6, "y": points(2).tolist()})
    assert ok["status"] == "ok" and ok["u"] == [20.6, 22.6]
    # A coordinate sent as null reaches the controller as NaN: its own rejection, counted.
    missing = srv.ask({"t": 0.7, "y": [[None, 0, 0], [0, 0, 0]]})
    assert missing["status"] == "error" and "rejected" in missing["message"]
    assert missing["u"] == [20.6, 22.6] and double.stats.rejected == 1
    stats = srv.ask({"cmd": "stop"})["stats"]
    assert stats["errors"] == len(MALFORMED) + 1 and stats["calls"] == 3
    assert srv.close() == "stop"


def test_a_controller_that_raises_is_answered_with_the_safe_inputs_every_time():
    double = Double(fail_at=0.02)
    srv = ZmqServer(Server(double))
    replies = [srv.ask({"t": 0.01 * k, "y": points(k).tolist()}) for k in range(5)]
    assert [r["status"] for r in replies] == ["ok", "ok", "error", "error", "error"]
    assert all(r["u"] == [1.0, 2.0] for r in replies[2:])
    assert "controller failed: RuntimeError: planner exploded" in replies[2]["message"]
    assert srv.ask({"cmd": "stop"})["stats"]["exceptions"] == 3
    assert srv.close() == "stop"


def test_an_interrupt_answers_the_next_request_with_the_safe_inputs_then_returns():
    srv = ZmqServer(Server(Double()))
    assert srv.ask({"t": 0.0, "y": points(3).tolist()})["u"] == [30.0, 23.0]
    srv.server.interrupt()
    last = srv.ask({"t": 0.01, "y": points(4).tolist()})
    assert last["status"] == "held" and last["u"] == [1.0, 2.0]
    assert last["message"].startswith("interrupted")
    assert srv.close() == "interrupt"


def test_signals_interrupt_the_server_instead_of_raising():
    server = Server(Double())
    before = signal.getsignal(signal.SIGINT)
    with on_signals(server):
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
    assert server.interrupted is not None
    assert signal.getsignal(signal.SIGINT) is before


def test_an_interrupted_server_without_a_robot_returns_after_the_grace_period():
    server = Server(Double())
    server.interrupt()
    server.interrupted -= 10.0          # long past
    assert serve_zmq(server, "tcp://127.0.0.1:*") == "interrupt"


def test_an_endpoint_that_cannot_be_bound_is_named():
    from softrom.runtime.serve import ServeError

    with pytest.raises(ServeError, match=r"--zmq tcp://nowhere:1: cannot bind"):
        serve_zmq(Server(Double()), "tcp://nowhere:1")


# --- serial ----------------------------------------------------------------------------

def test_input_frames_are_softrobots_bytes():
    assert encode_inputs(np.array([50.0, 200.0]), U_MAX) == bytes([255, 254, 127, 254])
    assert encode_inputs(np.array([-3.0, 1e9]), U_MAX) == bytes([255, 254, 0, 254])
    assert encode_inputs(np.array([5.0]), np.array([0.0])) == bytes([255, 254, 0])
    frame = encode_inputs(np.array([33.3, 77.7]), U_MAX)
    assert frame == bytes([255, 254, 85, 99])
    assert decode_inputs(frame, U_MAX) == pytest.approx([85 * 100 / 254, 99 * 200 / 254])


def test_measurement_frames_byte_by_byte_and_their_faults():
    y = np.array([[1.5, -2.0, 0.25], [4.0, 8.0, -16.0]])
    frame = encode_measurement(70000, y)
    assert frame[:2] == bytes([255, 253]) and frame[2] == 2
    assert frame[3:7] == (70000).to_bytes(4, "little") and len(frame) == 8 + 24
    assert frame[-1] == sum(frame[2:-1]) % 256
    reader = FrameReader(2)
    # Garbage before a header, a frame split over reads, two frames in one read.
    got = reader.feed(b"\x00\x13\xff" + frame[:5]) + reader.feed(frame[5:] + frame)
    assert [f.t_ms for f in got] == [70000, 70000]
    assert np.array_equal(got[0].y, y) and got[1].y.dtype == float
    bad = bytearray(frame)
    bad[10] ^= 0x40
    out = reader.feed(bytes(bad) + encode_measurement(5, None) + frame)
    assert isinstance(out[0], FrameError) and "checksum" in out[0].message
    assert out[1].y is None and out[1].t_ms == 5          # the reset frame
    assert out[2].t_ms == 70000
    wrong = reader.feed(encode_measurement(1, y[:1]) + frame)
    assert isinstance(wrong[0], FrameError) and "1 points: the config measures 2" in \
        wrong[0].message
    assert np.array_equal(wrong[-1].y, y)


class Arduino:
    """The robot's end of a pseudo-terminal pair: writes measurement frames, reads the
    SoftRobots input frames back."""

    def __init__(self, m: int) -> None:
        import tty

        self.master, slave = os.openpty()
        tty.setraw(slave)               # no echo even before the server configures it
        # Opened by its descriptor: in a container the slave's /dev/pts name may not be
        # reachable.
        self.port = f"/proc/self/fd/{slave}"
        self._slave = slave
        self.m = m

    def read_frame(self, timeout: float = 5.0) -> bytes:
        import select

        data = b""
        while len(data) < 2 + self.m:
            ready, _, _ = select.select([self.master], [], [], timeout)
            assert ready, f"no input frame within {timeout} s (got {data.hex(' ')})"
            data += os.read(self.master, 2 + self.m - len(data))
        return data

    def send(self, frame: bytes) -> bytes:
        os.write(self.master, frame)
        return self.read_frame()

    def close(self) -> None:
        os.close(self.master)
        os.close(self._slave)


def test_serial_round_trip_over_a_pty_pair(tmp_path):
    double = Double()
    recorder = Recorder(tmp_path / "rec", double.inputs, 2, tip=1, rate_hz=100.0)
    server = Server(double, recorder)
    robot = Arduino(2)
    result: list[str] = []
    opened = threading.Event()
    thread = threading.Thread(target=lambda: result.append(
        serve_serial(server, robot.port, 115200, ready=lambda _: opened.set())), daemon=True)
    thread.start()
    assert opened.wait(10)
    try:
        sent = []
        for k in range(4):
            # The robot's clock starts at 123456 ms; t counts from its first frame.
            frame = robot.send(encode_measurement(123456 + 10 * k, points(k)))
            expected = np.clip(0.01 * k + points(k)[:, 0].astype(np.float32), 0, U_MAX)
            assert frame == encode_inputs(expected, U_MAX)
            sent.append(decode_inputs(frame, U_MAX))
        assert double.times == pytest.approx([0.0, 0.01, 0.02, 0.03], abs=1e-12)
        corrupt = bytearray(encode_measurement(123496, points(4)))
        corrupt[-1] ^= 1
        assert robot.send(bytes(corrupt)) == encode_inputs(np.array([1.0, 2.0]), U_MAX)
        assert robot.send(encode_measurement(0, None)) == encode_inputs(
            np.array([1.0, 2.0]), U_MAX)                       # reset: safe inputs
        frame = robot.send(encode_measurement(999, points(2)))  # t = 0 again
        assert double.times[-1] == 0.0
        quantised = decode_inputs(frame, U_MAX) - np.clip(points(2)[:, 0], 0, U_MAX)
        assert np.all(np.abs(quantised) <= 0.5 * U_MAX / 254)
        server.interrupt()
        last = robot.read_frame()
        assert last == encode_inputs(np.array([1.0, 2.0]), U_MAX)   # the one last frame
        thread.join(5)
        assert result == ["interrupt"] and server.errors == 1
    finally:
        robot.close()
    recorder.close(server.statistics())
    first = np.loadtxt(tmp_path / "rec" / "episode-000.csv", delimiter=",", skiprows=1)
    assert np.array_equal(first[:, 1:3], np.array(sent))   # what the robot decodes


def test_serial_port_that_cannot_be_opened_is_named(tmp_path):
    from softrom.runtime.serve import ServeError

    with pytest.raises(ServeError, match="--serial .*nothing: cannot open"):
        serve_serial(Server(Double()), str(tmp_path / "nothing"))


# --- recordings ------------------------------------------------------------------------

def read_back(folder: Path):
    table = tomllib.loads((folder / LOG_SNIPPET).read_text())["log"]
    return read_log(validate_table("log", LOG_TABLE, table, folder), folder)


def test_a_served_run_reads_back_as_log_episodes_with_the_same_numbers(tmp_path):
    double = Double()
    folder = tmp_path / "run"
    recorder = Recorder(folder, double.inputs, 2, tip=1, rate_hz=100.0,
                        info={"controller": "double"})
    srv = ZmqServer(Server(double, recorder))
    u, y = [], []
    for k in range(8):
        meas = points(k) + 0.1 * np.sin(k)             # not round numbers
        reply = srv.ask({"t": 0.01 * k, "y": meas.tolist()})
        u.append(reply["u"])
        y.append(meas.ravel())
    srv.ask({"t": 0.08, "y": [[0, 0, 0]]})             # malformed: not recorded
    srv.ask({"cmd": "reset"})
    second = [srv.ask({"t": 0.01 * k, "y": points(k).tolist()})["u"] for k in range(3)]
    srv.ask({"cmd": "stop"})
    srv.close()
    recorder.close({"stats": srv.server.statistics()})
    log = read_back(folder)
    assert log.dt == 0.01 and log.input_names == ("c1", "c2")
    assert log.tip_names == ("x2", "y2", "z2")
    assert [e.name for e in log.runs] == ["episode-000.csv", "episode-001.csv"]
    first = log.runs[0]
    assert np.array_equal(first.u, np.array(u)) and np.array_equal(first.y, np.array(y))
    assert np.array_equal(first.tip, np.array(y)[:, 3:])
    assert np.array_equal(log.runs[1].u, np.array(second))
    info = json.loads((folder / "run.json").read_text())
    assert info["controller"] == "double" and info["rows"] == 11
    assert info["episodes"] == ["episode-000.csv", "episode-001.csv"]
    assert info["stats"]["errors"] == 1


def test_a_measurement_with_a_missing_point_is_a_gap_in_the_recording(tmp_path):
    double = Double()
    recorder = Recorder(tmp_path / "gap", double.inputs, 2, tip=0, rate_hz=100.0)
    server = Server(double, recorder)
    for k in range(6):
        y = points(k) if k != 3 else np.full((2, 3), np.nan)
        server.record(reply=server.step(0.01 * k, y))
    recorder.close()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = read_back(tmp_path / "gap")
    assert any("gap of 0.02 s after t = 0.02 s" in str(w.message) for w in caught)
    assert [e.y.shape[0] for e in log.runs] == [3, 2]
    assert np.array_equal(log.runs[1].y[0], points(4).ravel())


def test_a_recording_refuses_an_existing_one_and_clashing_names(tmp_path):
    Recorder(tmp_path / "a", ("c1",), 1, 0, 100.0).close()
    with pytest.raises(FileExistsError, match="holds a recording already"):
        Recorder(tmp_path / "a", ("c1",), 1, 0, 100.0)
    with pytest.raises(ValueError, match="x1 used twice"):
        Recorder(tmp_path / "b", ("x1",), 1, 0, 100.0)
    with pytest.raises(ValueError, match="tip point 2 out of range 0..1"):
        Recorder(tmp_path / "c", ("c1",), 2, 2, 100.0)


def test_parse_request_shapes():
    m = parse_request(b'{"t": 1, "y": [[1, 2, 3]]}', 1)
    assert m.t == 1.0 and m.y.shape == (1, 3) and m.y.dtype == float
    assert parse_request('{"cmd": "stop"}', 1) == "stop"


def test_a_port_that_fails_while_serving_is_named():
    from softrom.runtime.serve import ServeError

    class Unplugged:
        port = "/dev/ttyACM7"
        in_waiting = 0

        def read(self, n):
            raise OSError(5, "Input/output error")

    with pytest.raises(ServeError, match=r"--serial /dev/ttyACM7: the port failed: .*"
                                         r"Input/output error"):
        serve_serial(Server(Double()), Unplugged())
