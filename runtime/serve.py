"""A robot controller as a server: the robot sends its measurements, the server answers
with the inputs to apply (docs/serve.md has both protocols byte by byte).

:class:`Server` is the transport-free part: it checks each request, asks the controller
(any object with the :class:`RobotController` interface of ``controller_for``), never lets
an exception or a malformed request go unanswered (status ``"error"`` and the safe inputs),
and records every answered measurement (:class:`~softrom.runtime.recording.Recorder`).
Two transports drive it:

- :func:`serve_zmq`: a ZeroMQ REP socket, one JSON object per request
  (``{"t": s, "y": [[x, y, z], ...]}``, ``{"cmd": "reset"}``, ``{"cmd": "stop"}``) and per
  reply (``{"u": [...], "status": ..., "plan_age_s": ..., "message": ...}``);
- :func:`serve_serial`: a serial port speaking SoftRobots' ``SerialPortBridgeGeneric``
  framing to the robot (header 255 254, one byte per input over [0, u_max]) and reading the
  measurement frames of :func:`encode_measurement` from it.

:func:`drive_plant` is the other end of a ZeroMQ server for ``softrom hil``: a simulated
plant paced by the wall clock at the feedback rate.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import math
import signal
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from softrom.runtime.planner import core_split, on_cores, single_core
from softrom.runtime.recording import Recorder

__all__ = ["FrameError", "FrameReader", "HILRun", "Measurement", "ProtocolError", "Reply",
           "RobotController", "ServeError", "Server", "decode_inputs", "drive_plant",
           "encode_inputs", "encode_measurement", "on_signals", "parse_request",
           "serve_serial", "serve_zmq"]

#: SoftRobots' ``SerialPortBridgeGeneric`` header, sent before the inputs.
INPUT_HEADER = bytes((255, 254))
#: The largest input byte: the header's first byte minus one (a value never equals it).
INPUT_FULL_SCALE = 254
#: Header of a measurement frame (robot to server).
MEASUREMENT_HEADER = bytes((255, 253))
#: How long (s) a ZeroMQ server asked to stop by a signal waits for the robot's next
#: request, to answer it with the safe inputs.
STOP_GRACE_S = 1.0
#: How long (ms) a ZeroMQ server leaves the cores to a reply on its way before it records
#: the answered measurement and prepares its next step (a request that comes sooner has
#: them done first).
AFTER_REPLY_MS = 1
#: How long (s) before the robot's next request is due (one feedback period after the last
#: one) a ZeroMQ server rehearses its last answer (:meth:`Server.rehearse`).
REHEARSE_LEAD_S = 0.0015


class ServeError(RuntimeError):
    """A transport cannot run: an endpoint that cannot be bound, a port that cannot be
    opened, a plant whose server stopped answering."""


class ProtocolError(ValueError):
    """A request that cannot be answered as asked; the message names the field."""


class RobotController(Protocol):
    """What the server needs of a controller (``softrom.runtime.controller_for``)."""

    kind: str
    inputs: tuple[str, ...]
    u_min: np.ndarray
    u_max: np.ndarray
    n_measured: int
    dt: float
    status: str
    message: str
    stats: Any

    def reset(self) -> None: ...

    def answer(self, t: float, y: np.ndarray) -> np.ndarray: ...

    def prepare(self) -> None: ...

    def plan_age(self, t: float) -> float: ...

    def safe_inputs(self) -> np.ndarray: ...

    def close(self) -> None: ...


@dataclass
class Reply:
    """One answer to the robot.

    Attributes
    ----------
    u : ndarray, shape (m,)
        Inputs to apply until the next reply, in the inputs' units, within their limits.
    status : str
        ``"ok"``, ``"held"`` (the controller applies its stale or stop inputs) or
        ``"error"`` (the request or the controller failed: ``u`` are the safe inputs).
    plan_age_s : float or None
        Age of the plan in force at the request's time (s); None without a plan.
    message : str
        Why, when the status is not ``"ok"``.
    extra : dict
        Further fields of the reply (the statistics, in the answer to ``stop``).
    """

    u: np.ndarray
    status: str
    plan_age_s: float | None
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> bytes:
        """The reply as one JSON object (UTF-8)."""
        return json.dumps({"u": np.asarray(self.u, dtype=float).tolist(),
                           "status": self.status,
                           "plan_age_s": self.plan_age_s, "message": self.message,
                           **self.extra}).encode()


@dataclass(frozen=True)
class Measurement:
    """A measurement request: time ``t`` (s) and the points ``y`` (k, 3), mm (NaN where a
    coordinate is missing)."""

    t: float
    y: np.ndarray


#: What JSON gives for a coordinate that is a number (``null``: not measured, NaN); a
#: boolean, also an ``int`` to Python, is none.
_NUMBERS = frozenset((int, float, type(None)))


def _number(value: Any, where: str) -> float:
    if value is None:
        return math.nan
    if value.__class__ not in _NUMBERS:
        raise ProtocolError(f"{where}: not a number: {json.dumps(value)[:40]}")
    return float(value)


def parse_request(data: bytes | str, n_points: int) -> Measurement | str:
    """A request of the ZeroMQ protocol: a :class:`Measurement`, or ``"reset"`` / ``"stop"``.

    Parameters
    ----------
    data : bytes or str
        One JSON object: ``{"t": s, "y": [[x, y, z], ...]}`` (``n_points`` points, or a flat
        list of 3 ``n_points`` numbers; ``null`` for a coordinate not measured), or
        ``{"cmd": "reset" | "stop"}``.
    n_points : int
        The points the config measures.

    Raises
    ------
    ProtocolError
        Not JSON, not an object, an unknown key or command, ``t`` not a finite number,
        ``y`` of the wrong shape or with an entry that is no number.
    """
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"request is not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"request must be a JSON object, got {type(obj).__name__}")
    if "cmd" in obj:
        if set(obj) != {"cmd"} or obj["cmd"] not in ("reset", "stop"):
            raise ProtocolError(f"unknown command {json.dumps(obj)[:60]}: the commands are "
                                f'{{"cmd": "reset"}} and {{"cmd": "stop"}}')
        return obj["cmd"]
    unknown = sorted(set(obj) - {"t", "y"})
    if unknown:
        raise ProtocolError(f"unknown key(s) {', '.join(map(repr, unknown))}: a measurement "
                            f'is {{"t": s, "y": [[x, y, z], ...]}}')
    for key in ("t", "y"):
        if key not in obj:
            raise ProtocolError(f"missing key {key!r}: a measurement is "
                                f'{{"t": s, "y": [[x, y, z], ...]}}')
    t = _number(obj["t"], "t")
    if not math.isfinite(t):
        raise ProtocolError(f"t: must be a finite number of seconds, got {obj['t']}")
    y = obj["y"]
    shape = f"{n_points} points [x, y, z] (mm) or {3 * n_points} numbers"
    if not isinstance(y, list):
        raise ProtocolError(f"y: expected a list of {shape}, got {type(y).__name__}")
    nested = bool(y) and all(isinstance(p, list) for p in y)
    if nested:
        if len(y) != n_points:
            raise ProtocolError(f"y: {len(y)} points, expected {shape}")
        for i, p in enumerate(y):
            if len(p) != 3:
                raise ProtocolError(f"y[{i}]: {len(p)} coordinates, expected 3 (x, y, z)")
        values = [v for p in y for v in p]
    else:
        if len(y) != 3 * n_points:
            raise ProtocolError(f"y: {len(y)} numbers, expected {shape}")
        values = y
    # One pass over the types; the entry is named only when one is wrong (the feedback
    # path formats no message for a good measurement).
    for i, v in enumerate(values):
        if v.__class__ not in _NUMBERS:
            _number(v, f"y[{i // 3}][{i % 3}]" if nested else f"y[{i}]")
    return Measurement(t, np.array(values, dtype=float).reshape(n_points, 3))


def _plain(stats: Any) -> dict[str, Any]:
    """A statistics object as a JSON-serialisable dict: numbers as they are, a list of
    numbers (times of every call) as its count, mean and max."""
    if dataclasses.is_dataclass(stats):
        stats = dataclasses.asdict(stats)
    elif not isinstance(stats, dict):
        stats = {k: v for k, v in vars(stats).items() if not k.startswith("_")}
    out: dict[str, Any] = {}
    for key, value in stats.items():
        if isinstance(value, int | float | str | bool | np.generic):
            out[key] = value.item() if isinstance(value, np.generic) else value
        elif isinstance(value, list | tuple | np.ndarray):
            values = np.asarray(value, dtype=float).ravel()
            out[key] = {"n": int(values.size),
                        "mean": float(values.mean()) if values.size else None,
                        "max": float(values.max()) if values.size else None}
    return out


class Server:
    """Answers measurements with a controller's inputs, whatever goes wrong.

    Parameters
    ----------
    controller : RobotController
    recorder : Recorder, optional
        Every answered measurement is appended to it (after the reply is sent).

    Attributes
    ----------
    requests, errors, exceptions : int
        Requests answered; malformed ones (status ``"error"``, safe inputs); controller
        calls that raised (the same).
    stopped : bool
        A ``stop`` was answered.
    interrupted : float or None
        When (``time.monotonic()``) a signal asked the server to stop.
    """

    def __init__(self, controller: RobotController, recorder: Recorder | None = None) -> None:
        self.controller = controller
        self.recorder = recorder
        self.n_points = int(controller.n_measured)
        self.u_min = np.asarray(controller.u_min, dtype=float)
        self.u_max = np.asarray(controller.u_max, dtype=float)
        self.requests = self.errors = self.exceptions = 0
        self.stopped = False
        self._last: tuple[bytes, Reply] | None = None     # what rehearse repeats
        self.interrupted: float | None = None
        self._last_t: float | None = None
        self._pending: tuple[float, np.ndarray] | None = None
        self._prepare = False
        self._safe = np.clip(np.zeros_like(self.u_min), self.u_min, self.u_max)
        self._safe = self.safe_inputs()

    def safe_inputs(self) -> np.ndarray:
        """The controller's safe inputs (m,), within the limits; the last good ones if the
        controller cannot give them."""
        try:
            u = np.asarray(self.controller.safe_inputs(), dtype=float).reshape(self.u_min.shape)
        except Exception:   # the fallback of the fallback: never leave the robot unanswered
            return self._safe.copy()
        if not np.isfinite(u).all():
            return self._safe.copy()
        self._safe = np.clip(u, self.u_min, self.u_max)
        return self._safe.copy()

    def _plan_age(self, t: float | None) -> float | None:
        if t is None:
            return None
        try:
            age = float(self.controller.plan_age(t))
        except Exception:
            return None
        return age if math.isfinite(age) else None

    def fault(self, message: str) -> Reply:
        """The answer to a request that cannot be used: the safe inputs, status error."""
        self.requests += 1
        self.errors += 1
        self._pending = None
        return Reply(self.safe_inputs(), "error", self._plan_age(self._last_t), message)

    def step(self, t: float, y: np.ndarray) -> Reply:
        """Ask the controller for the inputs of measurement ``y`` (k, 3) mm at ``t`` s."""
        if self._last_t is not None and t < self._last_t:
            return self.fault(f"t = {t:g} s is before the previous request's "
                              f"t = {self._last_t:g} s (send reset to restart the clock)")
        self.requests += 1
        self._pending = None
        self._prepare = True
        try:
            u = np.asarray(self.controller.answer(t, y), dtype=float).reshape(self.u_min.shape)
            status, message = str(self.controller.status), str(self.controller.message)
        except Exception as exc:   # the server keeps answering whatever the controller does
            self.exceptions += 1
            return Reply(self.safe_inputs(), "error", self._plan_age(t),
                         f"controller failed: {type(exc).__name__}: {exc}")
        self._last_t = t
        if not np.isfinite(u).all():
            self.exceptions += 1
            return Reply(self.safe_inputs(), "error", self._plan_age(t),
                         f"controller returned non-finite inputs {u.tolist()}")
        u = np.clip(u, self.u_min, self.u_max)
        self._pending = (t, y)
        return Reply(u, status, self._plan_age(t), message)

    def reset(self) -> Reply:
        """Restart the controller's clock (the next request's ``t`` counts from here) and
        the recording's episode; answered with the safe inputs."""
        self.requests += 1
        self._pending = None
        try:
            self.controller.reset()
        except Exception as exc:
            self.exceptions += 1
            return Reply(self.safe_inputs(), "error", None,
                         f"controller reset failed: {type(exc).__name__}: {exc}")
        self._last_t = None
        if self.recorder is not None and self.recorder.episode is not None:
            self.recorder.new_episode()
        return Reply(self.safe_inputs(), "held", None, "reset: t counts from 0 again")

    def stop(self, why: str = "stopped") -> Reply:
        """The last answer: the safe inputs and the run's statistics."""
        self.requests += 1
        self.stopped = True
        self._pending = None
        return Reply(self.safe_inputs(), "held", self._plan_age(self._last_t),
                     f"{why}: the safe inputs", {"stats": self.statistics()})

    def handle(self, data: bytes) -> Reply:
        """Answer one request of the ZeroMQ protocol (:func:`parse_request`)."""
        self._last = None
        try:
            request = parse_request(data, self.n_points)
        except ProtocolError as exc:
            return self.fault(str(exc))
        if request == "reset":
            return self.reset()
        if request == "stop":
            return self.stop()
        reply = self.step(request.t, request.y)
        self._last = (data, reply)
        return reply

    def rehearse(self) -> None:
        """Decode the last measurement answered, let the controller rehearse its answer one
        period later (``controller.rehearse(t, y)``, if it has one) and encode the reply
        again, the results dropped (nothing changes): shortly before the robot's next
        request, this brings the feedback path's code and data back into the caches and its
        core out of idle, which a request otherwise meets cold."""
        if self._last is None:
            return
        data, reply = self._last
        request = parse_request(data, self.n_points)      # it was answered: it parses
        rehearse = getattr(self.controller, "rehearse", None)
        if rehearse is not None and isinstance(request, Measurement):
            rehearse(request.t + float(self.controller.dt), request.y)
        reply.to_json()

    def record(self, applied: np.ndarray | None = None, reply: Reply | None = None) -> None:
        """After a reply is sent: let the controller prepare its next step (what the reply
        did not wait for), then append the measurement it answered to the recording, with
        the inputs the robot was sent (``applied``, default the reply's)."""
        if self._prepare:
            self._prepare = False
            try:
                self.controller.prepare()
            except Exception:   # the next answer runs on what the controller has
                self.exceptions += 1
        if self._pending is None or self.recorder is None:
            return
        t, y = self._pending
        self._pending = None
        u = applied if applied is not None else (reply.u if reply is not None else None)
        if u is not None and self.recorder.row(t, u, y):
            if self.recorder.rows % max(1, int(round(1.0 / self.controller.dt))) == 0:
                self.recorder.flush()

    def poll(self) -> None:
        """Between requests: the controller puts the plans finished meanwhile in force."""
        try:
            self.controller.poll()
        except Exception:   # the next answer reports what the controller has
            self.exceptions += 1

    def statistics(self) -> dict[str, Any]:
        """The controller's statistics and the server's counts."""
        try:
            stats = _plain(self.controller.stats)
        except Exception:
            stats = {}
        return {**stats, "requests": self.requests, "errors": self.errors,
                "exceptions": self.exceptions}

    def interrupt(self) -> None:
        """Ask the server to stop (from a signal handler): it answers once more with the
        safe inputs and returns."""
        if self.interrupted is None:
            self.interrupted = time.monotonic()


@contextlib.contextmanager
def on_signals(server: Server) -> Iterator[None]:
    """SIGINT and SIGTERM interrupt ``server`` (:meth:`Server.interrupt`) instead of raising
    in the middle of an answer; the previous handlers are restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, lambda *_: server.interrupt())
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextlib.contextmanager
def _responsive() -> Iterator[None]:
    """While serving: the objects loaded so far left out of the garbage collector's full
    passes (a pause in the feedback path otherwise), and one thread
    (:func:`~softrom.runtime.planner.single_core`) on a core of its own
    (:func:`~softrom.runtime.planner.core_split`): the planner and the robot's own
    program need the other cores."""
    gc.freeze()
    try:
        with single_core(), on_cores(core_split()[0]):
            yield
    finally:
        gc.unfreeze()


def serve_zmq(server: Server, endpoint: str,
              ready: Callable[[str], None] | None = None, poll_s: float = 0.05) -> str:
    """Answer requests on a ZeroMQ REP socket until ``stop`` or an interrupt.

    Parameters
    ----------
    server : Server
    endpoint : str
        Where to bind, e.g. ``tcp://127.0.0.1:5555`` (``tcp://127.0.0.1:*``: a free port).
    ready : callable(str), optional
        Called with the bound endpoint once requests can be sent.
    poll_s : float
        How often (s) an idle server looks for an interrupt.

    Returns
    -------
    str
        ``"stop"`` (a stop request was answered) or ``"interrupt"`` (a signal; the next
        request within :data:`STOP_GRACE_S` was answered with the safe inputs).

    Raises
    ------
    ServeError
        The endpoint cannot be bound.
    """
    import zmq

    # ZeroMQ's I/O thread starts with the first socket: it shares the feedback's core.
    with _responsive():
        context = zmq.Context()
        socket = context.socket(zmq.REP)
        socket.setsockopt(zmq.LINGER, 1000)
        try:
            try:
                socket.bind(endpoint)
            except zmq.ZMQError as exc:
                raise ServeError(f"--zmq {endpoint}: cannot bind: {exc}") from None
            if ready is not None:
                ready(socket.getsockopt_string(zmq.LAST_ENDPOINT))
            return _zmq_loop(server, socket, max(1, int(poll_s * 1000)))
        finally:
            socket.close()
            context.term()


def _zmq_loop(server: Server, socket: Any, poll_ms: int) -> str:
    import zmq

    poller = zmq.Poller()
    poller.register(socket, zmq.POLLIN)
    # A plan that arrives between two requests is put in force then, not while the robot
    # waits for its reply.
    planner = getattr(server.controller, "planner_fd", None)
    if planner is not None:
        poller.register(planner, zmq.POLLIN)
    sent: Reply | None = None      # answered; its recording and next step still to do
    period = float(server.controller.dt)
    rehearse_at: float | None = None   # when to rehearse before the next request (perf_counter)
    while True:
        if (server.interrupted is not None
                and time.monotonic() - server.interrupted > STOP_GRACE_S):
            return "interrupt"
        timeout = AFTER_REPLY_MS if sent is not None else poll_ms
        if sent is None and rehearse_at is not None:
            ahead = rehearse_at - time.perf_counter()
            if ahead > 1e-3:
                timeout = min(timeout, int(ahead * 1e3))
            else:
                rehearse_at = None
                server.rehearse()
        events = dict(poller.poll(timeout))
        if sent is not None:
            # The reply has had the cores to itself on its way to the robot (this
            # process's ZeroMQ thread and the robot's): now the rest of the step, before
            # whatever woke the loop.
            server.record(reply=sent)
            sent = None
        if planner is not None and planner in events:
            server.poll()
            if getattr(server.controller, "planner_fd", None) is None:   # it stopped
                poller.unregister(planner)
                planner = None
        if socket not in events:
            continue
        data = socket.recv()
        if server.interrupted is not None:
            socket.send(server.stop("interrupted").to_json())
            return "interrupt"
        sent = server.handle(data)
        socket.send(sent.to_json())
        rehearse_at = time.perf_counter() + period - REHEARSE_LEAD_S
        if server.stopped:
            server.record(reply=sent)
            return "stop"


# --- serial: SoftRobots' framing to the robot, measurement frames from it -----------------

def encode_inputs(u: np.ndarray, u_max: np.ndarray) -> bytes:
    """SoftRobots' ``SerialPortBridgeGeneric`` frame of the inputs ``u`` (m,).

    The header 255 254, then one byte per input: ``round(254 u / u_max)``, ``u`` clipped
    to [0, u_max] (an input whose ``u_max`` is 0 is sent as 0).
    """
    u = np.asarray(u, dtype=float)
    top = np.asarray(u_max, dtype=float)
    scaled = np.divide(np.clip(u, 0.0, top), top, out=np.zeros_like(u), where=top > 0)
    return INPUT_HEADER + np.rint(INPUT_FULL_SCALE * scaled).astype(np.uint8).tobytes()


def decode_inputs(frame: bytes, u_max: np.ndarray) -> np.ndarray:
    """The inputs (m,) a frame of :func:`encode_inputs` carries, as the robot scales them."""
    top = np.asarray(u_max, dtype=float)
    if frame[:2] != INPUT_HEADER or len(frame) != 2 + top.size:
        raise ValueError(f"not an input frame of {top.size} inputs: {frame.hex(' ')}")
    return np.frombuffer(frame[2:], dtype=np.uint8) * top / INPUT_FULL_SCALE


def _checksum(body: bytes) -> int:
    return sum(body) & 0xFF


def encode_measurement(t_ms: int, y: np.ndarray | None) -> bytes:
    """A measurement frame (robot to server), as an Arduino sketch writes it.

    Header 255 253; ``n`` (uint8, points); ``t_ms`` (uint32 little-endian, the robot's
    millisecond clock, wrapping); ``3 n`` float32 little-endian (x, y, z of each point, mm);
    a checksum byte, the sum of every byte after the header modulo 256. ``y = None`` (no
    point) is the reset frame.
    """
    values = np.zeros((0, 3)) if y is None else np.asarray(y, dtype=float).reshape(-1, 3)
    body = struct.pack("<BI", values.shape[0], int(t_ms) & 0xFFFFFFFF)
    body += values.astype("<f4").tobytes()
    return MEASUREMENT_HEADER + body + bytes((_checksum(body),))


@dataclass(frozen=True)
class FrameError:
    """A measurement frame that cannot be used, and why."""

    message: str


@dataclass(frozen=True)
class _Frame:
    t_ms: int
    y: np.ndarray | None         # None: the reset frame


class FrameReader:
    """Splits the byte stream from the robot into measurement frames.

    Parameters
    ----------
    n_points : int
        Points a measurement frame must hold (a frame of 0 points is a reset).
    """

    def __init__(self, n_points: int) -> None:
        self.n_points = int(n_points)
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[_Frame | FrameError]:
        """Frames (and unusable frames) completed by ``data``, in order.

        A frame whose count is neither 0 nor ``n_points`` or whose checksum does not match
        is reported and the search for the next header resumes after its first byte.
        """
        buf = self._buffer
        buf += data
        out: list[_Frame | FrameError] = []
        while True:
            start = buf.find(MEASUREMENT_HEADER)
            if start < 0:
                del buf[:-1 if buf[-1:] == MEASUREMENT_HEADER[:1] else len(buf)]
                return out
            del buf[:start]
            if len(buf) < 3:
                return out
            n = buf[2]
            if n not in (0, self.n_points):
                out.append(FrameError(f"measurement frame of {n} points: the config measures "
                                      f"{self.n_points}"))
                del buf[:1]
                continue
            size = 8 + 12 * n
            if len(buf) < size:
                return out
            body = bytes(buf[2:size - 1])
            if _checksum(body) != buf[size - 1]:
                out.append(FrameError(f"measurement frame checksum {buf[size - 1]} does not "
                                      f"match its bytes' sum {_checksum(body)}"))
                del buf[:1]
                continue
            t_ms = struct.unpack_from("<I", body, 1)[0]
            y = (np.frombuffer(body, dtype="<f4", offset=5).astype(float).reshape(n, 3)
                 if n else None)
            out.append(_Frame(t_ms, y))
            del buf[:size]


def serve_serial(server: Server, port: Any, baud: int = 115200,
                 ready: Callable[[str], None] | None = None, poll_s: float = 0.05) -> str:
    """Answer the robot's measurement frames on a serial port until an interrupt.

    Every frame is answered with one SoftRobots input frame (:func:`encode_inputs`; an
    unusable frame with the safe inputs). The ``t`` of a measurement is the robot's clock
    since the first frame after the start or a reset frame. On an interrupt one last frame
    of the safe inputs is sent. The recording holds the inputs as the robot decodes them.

    Parameters
    ----------
    server : Server
    port : str or serial-port-like
        A device (``/dev/ttyACM0``) or an open port (``read``, ``write``, ``in_waiting``).
    baud : int
    ready : callable(str), optional
        Called with the port's name once frames are read.
    poll_s : float
        Read timeout (s): how often an idle server looks for an interrupt.

    Returns
    -------
    str
        ``"interrupt"``.

    Raises
    ------
    ServeError
        The port cannot be opened.
    """
    import serial

    opened = isinstance(port, str)
    if opened:
        try:
            port = serial.Serial(port, baud, timeout=poll_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ServeError(f"--serial {port}: cannot open: {exc}") from None
    u_max = server.u_max
    reader = FrameReader(server.n_points)
    name = str(getattr(port, "port", None) or getattr(port, "name", port))
    try:
        if ready is not None:
            ready(name)
        with _responsive():
            return _serial_loop(server, port, reader, u_max)
    except (serial.SerialException, OSError) as exc:
        raise ServeError(f"--serial {name}: the port failed: {exc}") from None
    finally:
        if opened:
            port.close()


def _serial_loop(server: Server, port: Any, reader: FrameReader, u_max: np.ndarray) -> str:
    first_ms: int | None = None
    while server.interrupted is None:
        data = port.read(max(1, port.in_waiting))
        for item in reader.feed(data):
            if isinstance(item, FrameError):
                reply = server.fault(item.message)
            elif item.y is None:
                reply = server.reset()
                first_ms = None
            else:
                if first_ms is None:
                    first_ms = item.t_ms
                t = ((item.t_ms - first_ms) & 0xFFFFFFFF) / 1000.0
                reply = server.step(t, item.y)
            frame = encode_inputs(reply.u, u_max)
            port.write(frame)
            server.record(applied=decode_inputs(frame, u_max))
    port.write(encode_inputs(server.stop("interrupted").u, u_max))
    port.flush()
    return "interrupt"


# --- the plant's side, for `softrom hil` ---------------------------------------------------

@dataclass
class HILRun:
    """What a plant driven over ZeroMQ saw, one row per feedback step.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Plant time of each request (s).
    z : ndarray, shape (K, 6)
        True end effector [v; q] at each request (mm/s, mm).
    u : ndarray, shape (K, m)
        The inputs of each reply.
    sent_s : ndarray, shape (K,)
        When each request was sent, wall clock from the first step's start (s).
    latency_s : ndarray, shape (K,)
        Request sent to reply received, wall clock (s).
    plan_age_s : ndarray, shape (K,)
        The replies' plan ages (NaN without a plan).
    status : list of str
    behind : int
        Steps that started later than their wall-clock time by more than a period (the
        plant was slower than real time).
    wall_s : float
    stats : dict
        The server's statistics (its answer to ``stop``).
    """

    t: np.ndarray
    z: np.ndarray
    u: np.ndarray
    sent_s: np.ndarray
    latency_s: np.ndarray
    plan_age_s: np.ndarray
    status: list[str]
    behind: int
    wall_s: float
    stats: dict[str, Any]


def drive_plant(plant: Any, endpoint: str, steps: int, timeout_s: float = 10.0) -> HILRun:
    """Run ``plant`` against the server at ``endpoint``, paced by the wall clock.

    Step k starts at ``start + k plant.dt``: the plant's measured positions (the position
    half of ``plant.measure()``) are sent with ``t = k dt``, the reply's inputs applied over
    the step. The server is reset first and stopped after.

    Parameters
    ----------
    plant : Plant
        ``reset``, ``step(u)``, ``measure() -> [v (3k); q (3k)]``, ``end_effector()``, ``dt``.
    endpoint : str
        The server's ZeroMQ endpoint.
    steps : int
        Feedback steps K.
    timeout_s : float
        A reply later than this is a failure.

    Raises
    ------
    ServeError
        The server did not answer in time, or answered with no inputs of the right size.
    """
    import zmq

    context = zmq.Context()
    socket = context.socket(zmq.REQ)
    socket.setsockopt(zmq.LINGER, 0)
    socket.setsockopt(zmq.RCVTIMEO, int(timeout_s * 1000))
    socket.connect(endpoint)

    def ask(request: dict[str, Any]) -> tuple[dict[str, Any], float, float]:
        """The reply to ``request``, when it was sent and how long its reply took (s)."""
        data = json.dumps(request).encode()
        sent = time.perf_counter()
        socket.send(data)
        # Blocked, not awake in a loop: the message leaves through ZeroMQ's I/O thread,
        # which a waiting loop would keep from its core on a small machine.
        try:
            raw = socket.recv()
        except zmq.Again:
            raise ServeError(f"the server at {endpoint} did not answer within "
                             f"{timeout_s:g} s") from None
        took = time.perf_counter() - sent
        return json.loads(raw), sent, took

    try:
        plant.reset()
        ask({"cmd": "reset"})
        dt = float(plant.dt)
        K = int(steps)
        t = np.arange(K) * dt
        z = np.empty((K, 6))
        latency = np.empty(K)
        sent_at = np.empty(K)
        age = np.empty(K)
        status: list[str] = []
        u_rows: list[list[float]] = []
        behind = 0
        start = time.perf_counter()
        for k in range(K):
            due = start + k * dt
            now = time.perf_counter()
            if now < due:
                time.sleep(due - now)
            elif now - due > dt:
                behind += 1
            z[k] = plant.end_effector()
            y = np.asarray(plant.measure(), dtype=float)
            points = y[y.size // 2:].reshape(-1, 3)
            reply, sent, latency[k] = ask({"t": float(t[k]), "y": points.tolist()})
            sent_at[k] = sent - start
            u = reply.get("u")
            if not isinstance(u, list) or (u_rows and len(u) != len(u_rows[0])):
                raise ServeError(f"step {k}: the server answered without inputs: {reply}")
            u_rows.append(u)
            status.append(str(reply.get("status")))
            a = reply.get("plan_age_s")
            age[k] = math.nan if a is None else float(a)
            if k < K - 1:
                plant.step(np.asarray(u, dtype=float))
        wall = time.perf_counter() - start
        final = ask({"cmd": "stop"})[0]
        return HILRun(t, z, np.asarray(u_rows, dtype=float), sent_at, latency, age, status,
                      behind, wall, dict(final.get("stats", {})))
    finally:
        socket.close()
        context.term()
