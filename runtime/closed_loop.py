"""The closed loop, its metrics (docs/method.md, Metrics) and its stored form."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from softrom.fem._blas import single_threaded
from softrom.runtime.controller import CallRecord, Plan
from softrom.runtime.settings import ControlSettings
from softrom.runtime.tasks import Reference

__all__ = ["Run", "load_run", "run_closed_loop", "save_run", "summarize", "tracking_error"]

SUMMARY_KEYS = ("mse_mm2", "max_violation_mm", "violation_fraction", "qp_ms", "controller_ms",
                "calls", "scp_iterations_mean", "fallbacks", "realtime_factor")


@dataclass
class Run:
    """One closed-loop run, sampled at the feedback rate.

    Attributes
    ----------
    controller : str
    t : ndarray, shape (K,)
        Times (s); samples are taken at the start of each step.
    z : ndarray, shape (K, 6)
        True end effector [v; q] (mm/s, mm).
    z_hat : ndarray, shape (K, e)
        The controller's estimate (6 for TPWL/ROMPC, 3 for Koopman's measured position).
    u : ndarray, shape (K, m)
        Applied tensions over [t_k, t_k + dt] (mN).
    target : ndarray, shape (K, k)
        Reference of the tracked coordinates (mm, ``settings.track``), unclipped.
    calls : list of CallRecord
    plans : list of Plan
    wall_seconds : float
        Whole loop, plant included.
    settings : ControlSettings
    """

    controller: str
    t: np.ndarray
    z: np.ndarray
    z_hat: np.ndarray
    u: np.ndarray
    target: np.ndarray
    calls: list[CallRecord]
    plans: list[Plan]
    wall_seconds: float
    settings: ControlSettings
    info: dict[str, Any] = field(default_factory=dict)


def run_closed_loop(plant: Any, controller: Any, settings: ControlSettings,
                    reference: Reference,
                    progress: Callable[[int, int], None] | None = None) -> Run:
    """Run the controller against the plant for ``settings.duration``.

    Every feedback step: measure, ask the controller, step the plant. The plant starts
    from its reset state (the FEM: undeformed, at rest) and settles under zero input until
    ``settle_time``.

    Parameters
    ----------
    plant : Plant
    controller : MPCController or KoopmanController
    settings : ControlSettings
    reference : Reference
    progress : callable(step, total), optional
    """
    if abs(plant.dt - settings.feedback_dt) > 1e-12:
        raise ValueError(f"plant step {plant.dt:g} s differs from control.feedback_dt = "
                         f"{settings.feedback_dt:g} s")
    K = int(round(settings.duration / settings.feedback_dt)) + 1
    t = np.arange(K) * settings.feedback_dt
    plant.reset()
    controller.reset()
    z = np.empty((K, 6))
    u = np.empty((K, controller.m))
    z_hat = None
    start = time.perf_counter()
    # Small dense kernels: threads only add latency (the FEM's sparse solves do not use BLAS
    # threads either).
    plant_s = control_s = 0.0
    with single_threaded():
        for k in range(K):
            z[k] = plant.end_effector()
            y = plant.measure()
            t0 = time.perf_counter()
            u[k] = controller(t[k], y)
            control_s += time.perf_counter() - t0
            est = controller.estimate
            if z_hat is None:
                z_hat = np.empty((K, est.size))
            z_hat[k] = est
            if k < K - 1:
                t0 = time.perf_counter()
                plant.step(u[k])
                plant_s += time.perf_counter() - t0
            if progress is not None:
                progress(k + 1, K)
    wall = time.perf_counter() - start
    # Where the loop's time went: the plant (FEM) versus everything the controller does
    # (estimator and feedback every step, the OCP solves).
    info = {"plant_seconds": plant_s, "controller_seconds": control_s,
            "steps": K}
    return Run(controller.name, t, z, z_hat, u, reference(t), list(controller.calls),
               list(controller.plans), wall, settings, info)


def tracking_error(run: Run) -> dict[str, np.ndarray | float]:
    """The metrics of docs/method.md (Metrics) over t in [settle_time + startup_time, duration).

    MSE of the end effector's tracked coordinates (``settings.track``) against the target
    clipped to the constraint box; violation = the largest excess of a tracked coordinate
    outside its bounds.
    """
    s = run.settings
    eps = 1e-9
    win = (run.t >= s.settle_time + s.startup_time - eps) & (run.t < s.duration - eps)
    lo, hi = s.box
    p = run.z[win][:, 3 + s.axes]
    target = np.clip(run.target[win], lo, hi)
    err2 = np.sum((p - target) ** 2, axis=1)
    excess = np.maximum(np.maximum(lo - p, p - hi), 0.0).max(axis=1)
    return {"mse_mm2": float(err2.mean()), "max_violation_mm": float(excess.max()),
            "violation_fraction": float(np.mean(excess > 1e-9)), "samples": int(win.sum())}


def summarize(run: Run) -> dict[str, Any]:
    """The ``--json`` summary of a run: exactly the keys of :data:`SUMMARY_KEYS`."""
    err = tracking_error(run)
    qp = np.array([c.qp_seconds for c in run.calls]) * 1e3
    wall = np.array([c.wall_seconds for c in run.calls]) * 1e3
    its = np.array([c.scp_iterations for c in run.calls], dtype=float)
    simulated = run.settings.duration
    out = {
        "mse_mm2": err["mse_mm2"],
        "max_violation_mm": err["max_violation_mm"],
        "violation_fraction": err["violation_fraction"],
        "qp_ms": {"mean": float(qp.mean()) if qp.size else 0.0,
                  "min": float(qp.min()) if qp.size else 0.0,
                  "max": float(qp.max()) if qp.size else 0.0},
        "controller_ms": {"mean": float(wall.mean()) if wall.size else 0.0,
                          "max": float(wall.max()) if wall.size else 0.0},
        "calls": len(run.calls),
        "scp_iterations_mean": float(its.mean()) if its.size else 0.0,
        "fallbacks": int(sum(c.fallback for c in run.calls)),
        "realtime_factor": float(simulated / run.wall_seconds) if run.wall_seconds > 0 else 0.0,
    }
    assert tuple(out) == SUMMARY_KEYS
    return out


def _ds(group: h5py.Group, name: str, data: Any, units: str, description: str) -> None:
    d = group.create_dataset(name, data=np.asarray(data))
    d.attrs["units"] = units
    d.attrs["description"] = description


def save_run(run: Run, path: Path, attrs: dict[str, Any] | None = None) -> Path:
    """Write a run as HDF5 (readable with plain h5py: every dataset has units/description).

    Layout: ``t z z_hat u target`` at the feedback rate (``target`` (K, k): the tracked
    coordinates, named by its ``columns`` attribute); group ``calls`` with one dataset per
    statistic; group ``plans`` with ``t0`` (C,), ``position`` (C, T+1, k), ``u`` (C, T, m),
    ``x`` (C, T+1, n); attributes ``controller``, ``track`` (the tracked coordinates, e.g.
    ``"x,y"``), ``settings`` (JSON), ``summary`` (JSON).
    """
    track = ",".join(run.settings.track)
    named = ", ".join(run.settings.track)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        _ds(f, "t", run.t, "s", "sample times (start of each feedback step)")
        _ds(f, "z", run.z, "mm/s, mm", "true end effector [v; q]")
        _ds(f, "z_hat", run.z_hat, "mm/s, mm", "controller's end-effector estimate")
        _ds(f, "u", run.u, "mN", "applied cable tensions")
        _ds(f, "target", run.target, "mm", f"reference ({named}), unclipped")
        f["target"].attrs["columns"] = track
        g = f.create_group("calls")
        names = list(CallRecord.__dataclass_fields__)
        for name in names:
            vals = np.array([getattr(c, name) for c in run.calls])
            unit = "s" if name in ("t", "qp_seconds", "wall_seconds") else (
                "mm" if name == "predicted_violation" else "1")
            _ds(g, name, vals, unit, f"per controller call: {name.replace('_', ' ')}")
        if run.plans:
            p = f.create_group("plans")
            _ds(p, "t0", [pl.t0 for pl in run.plans], "s", "plan start times")
            _ds(p, "position", np.stack([pl.position for pl in run.plans]), "mm",
                f"planned end-effector ({named}) at the knots")
            p["position"].attrs["columns"] = track
            _ds(p, "u", np.stack([pl.U for pl in run.plans]), "mN", "planned inputs")
            _ds(p, "x", np.stack([pl.X for pl in run.plans]), "1",
                "planned (reduced or lifted) states at the knots")
        f.attrs["controller"] = run.controller
        f.attrs["track"] = track
        f.attrs["settings"] = json.dumps(run.settings.__dict__, default=list)
        f.attrs["summary"] = json.dumps(summarize(run))
        f.attrs["wall_seconds"] = run.wall_seconds
        for k, v in (attrs or {}).items():
            f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v, default=str)
    tmp.replace(path)
    return path


def load_run(path: Path) -> dict[str, Any]:
    """Read a stored run back as plain arrays and dicts (``track``: the tracked coordinates,
    one per column of ``target``)."""
    with h5py.File(path, "r") as f:
        out: dict[str, Any] = {k: f[k][()] for k in ("t", "z", "z_hat", "u", "target")}
        track = f.attrs.get("track", "x,y")
        out["track"] = tuple((track.decode() if isinstance(track, bytes) else track).split(","))
        out["calls"] = {k: v[()] for k, v in f["calls"].items()}
        if "plans" in f:
            out["plans"] = {k: v[()] for k, v in f["plans"].items()}
        out["summary"] = json.loads(f.attrs["summary"])
        out["controller"] = str(f.attrs["controller"])
    return out
