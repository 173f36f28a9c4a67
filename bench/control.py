"""Measurements of the closed loops: ``softrom bench control`` and ``softrom bench ssmr``.

The CLI (``softrom.pipeline.commands.control``) sets the runs up and runs them; this module
turns runs into the reported numbers:

- :func:`control_report`: a TPWL + SCP run against its targets (:data:`TARGETS`), with its
  times also as ratios to :func:`baseline_qp_ms`, a fixed small OSQP solve timed in the same
  process (the machine is shared and noisy: absolute times mean little).
- :func:`solver_comparison`: the same loop with each QP solver (``control.qp_solver``) in one
  process: whether they agree on the MSE (:data:`SAME_MSE_MM2`) and each one's times per
  OSQP's; :func:`solver_table` prints them side by side.
- :func:`ssmr_report`: SSMR against TPWL + SCP on one plant, the models' open-loop tip errors
  (:func:`open_loop_errors`) under the TPWL + SCP run's inputs, and both closed loops.
- :func:`paper_table1`: the paper's Table I (``paper_table1.json``), which the comparison
  prints beside its own on the paper's setup.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CLOSED_LOOP_KEYS", "SAME_MSE_MM2", "TARGETS", "baseline_qp_ms", "control_report",
           "open_loop_errors", "paper_table1", "solver_comparison", "solver_table",
           "ssmr_markdown", "ssmr_report"]

#: What ``bench control`` asks of the TPWL + SCP loop (mm², mm, ms, 1, ×).
TARGETS = {"mse_mm2": 0.10, "max_violation_mm": 0.5, "qp_mean_ms": 2.0, "qp_max_ms": 8.0,
           "controller_mean_ms": 5.0, "fallbacks": 0, "realtime_factor": 1.0}

#: How far the two QP solvers' closed-loop MSEs may lie apart to count as the same (mm²).
SAME_MSE_MM2 = 1e-6

#: The closed-loop metrics ``bench ssmr`` reports of each controller.
CLOSED_LOOP_KEYS = ("mse_mm2", "max_violation_mm", "violation_fraction", "qp_ms",
                    "controller_ms", "calls", "fallbacks", "realtime_factor")

_PAPER = Path(__file__).with_name("paper_table1.json")


def baseline_qp_ms(repeats: int = 200) -> float:
    """Median time of one fixed 30-variable, 60-row OSQP solve (ms): the machine-speed
    baseline of a run. Call it with single-threaded BLAS, as the loops run."""
    import osqp
    import scipy.sparse as sp

    rng = np.random.default_rng(0)
    n, m = 30, 60
    M = rng.standard_normal((n, n))
    P = sp.triu(sp.csc_matrix(M @ M.T + n * np.eye(n)), format="csc")
    A = sp.csc_matrix(rng.standard_normal((m, n)))
    q, lo, hi = rng.standard_normal(n), -np.ones(m), np.ones(m)
    prob = osqp.OSQP()
    prob.setup(P=P, q=q, A=A, l=lo, u=hi, verbose=False, warm_starting=False, polishing=False)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        prob.update(q=q)
        prob.solve()
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def control_report(run: Any, summary: Mapping[str, Any], baseline_ms: float) -> dict[str, Any]:
    """A run's ``bench control`` entry: its summary, per-step times, ratios, targets met.

    Parameters
    ----------
    run : Run
        A closed-loop run (``info`` with ``steps``, ``plant_seconds``,
        ``controller_seconds``).
    summary : mapping
        :func:`softrom.runtime.closed_loop.summarize` of it.
    baseline_ms : float
        :func:`baseline_qp_ms` of the same process.

    Returns
    -------
    dict
        The summary plus ``plant_step_ms``, ``controller_step_ms`` (per feedback step),
        ``controller_realtime_factor``, the QP and controller means per baseline solve,
        ``targets`` and ``meets`` (target name → bool).
    """
    out = dict(summary)
    steps = run.info.get("steps", len(run.t))
    plant_step_ms = 1e3 * run.info.get("plant_seconds", 0.0) / max(steps - 1, 1)
    ctrl_step_ms = 1e3 * run.info.get("controller_seconds", 0.0) / steps
    meets = {
        "mse_mm2": out["mse_mm2"] <= TARGETS["mse_mm2"],
        "max_violation_mm": out["max_violation_mm"] <= TARGETS["max_violation_mm"],
        "qp_mean_ms": out["qp_ms"]["mean"] <= TARGETS["qp_mean_ms"],
        "qp_max_ms": out["qp_ms"]["max"] <= TARGETS["qp_max_ms"],
        "controller_mean_ms": out["controller_ms"]["mean"] <= TARGETS["controller_mean_ms"],
        "fallbacks": out["fallbacks"] == TARGETS["fallbacks"],
        "realtime_factor": out["realtime_factor"] >= TARGETS["realtime_factor"],
    }
    return {**out, "plant_step_ms": plant_step_ms, "controller_step_ms": ctrl_step_ms,
            "controller_realtime_factor":
                1e3 * run.settings.feedback_dt / max(ctrl_step_ms, 1e-9),
            "qp_mean_per_baseline_qp": out["qp_ms"]["mean"] / baseline_ms,
            "controller_mean_per_baseline_qp": out["controller_ms"]["mean"] / baseline_ms,
            "targets": dict(TARGETS), "meets": meets}


def _load_average() -> float | None:
    """The 1-minute load average, ``None`` where the system has none."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def solver_comparison(reports: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The same closed loop with each QP solver, side by side, each against OSQP's.

    Parameters
    ----------
    reports : mapping
        ``{"osqp": entry, "daqp": entry, ...}``: :func:`control_report` of the run with each
        ``control.qp_solver``, measured in the same process; OSQP's is the reference.

    Returns
    -------
    dict
        ``mse_difference_mm2`` (the largest |solver - osqp|), ``same_mse`` (every one within
        :data:`SAME_MSE_MM2`); per other solver ``<solver>_mse_difference_mm2`` and
        ``<solver>_per_osqp``: the ratios of the QP time's mean, min and max and of the
        controller call's mean (< 1: faster than OSQP); ``load_average``: the machine's
        1-minute load when the runs had ended (``None`` where the system has none): other
        processes on a shared machine slow every time down.
    """
    a = reports["osqp"]

    def ratio(x: float, y: float) -> float:
        return float(x) / float(y) if y > 0 else float("nan")

    out: dict[str, Any] = {}
    worst = 0.0
    for solver, b in reports.items():
        if solver == "osqp":
            continue
        diff = abs(float(b["mse_mm2"]) - float(a["mse_mm2"]))
        worst = max(worst, diff)
        out[f"{solver}_mse_difference_mm2"] = diff
        out[f"{solver}_per_osqp"] = {
            **{f"qp_{k}": ratio(b["qp_ms"][k], a["qp_ms"][k]) for k in ("mean", "min", "max")},
            "controller_mean": ratio(b["controller_ms"]["mean"], a["controller_ms"]["mean"]),
        }
    return {"mse_difference_mm2": worst, "same_mse": worst <= SAME_MSE_MM2, **out,
            "load_average": _load_average()}


def solver_table(entry: Mapping[str, Any]) -> str:
    """One config's loops with each QP solver side by side, as text.

    Parameters
    ----------
    entry : mapping
        ``{"osqp": report, "daqp": report, ..., **solver_comparison(...)}``: the
        :func:`control_report` of each solver's run (those of :data:`QP_SOLVERS` it holds)
        and their :func:`solver_comparison`.

    Returns
    -------
    str
        A row per solver (QP mean, controller call mean and max in ms, MSE in mm², SCP
        iterations per call, fallbacks), a row per other solver of its times per OSQP's with
        the MSE difference, and the machine's load.
    """
    from softrom.runtime.settings import QP_SOLVERS

    solvers = [s for s in QP_SOLVERS if s in entry]
    head = (f"  {'solver':<15}{'QP mean':>9}{'call mean':>11}{'call max':>10}"
            f"{'MSE (mm²)':>13}{'SCP it.':>9}{'fallbacks':>11}")
    lines = [head, "  " + "-" * (len(head) - 2)]
    for solver in solvers:
        r = entry[solver]
        lines.append(f"  {solver:<15}{r['qp_ms']['mean']:>9.3f}"
                     f"{r['controller_ms']['mean']:>11.3f}{r['controller_ms']['max']:>10.2f}"
                     f"{r['mse_mm2']:>13.6f}{r['scp_iterations_mean']:>9.2f}"
                     f"{r['fallbacks']:>11d}")
    for solver in solvers[1:]:
        ratio = entry[f"{solver}_per_osqp"]
        diff = entry[f"{solver}_mse_difference_mm2"]
        same = "same" if diff <= SAME_MSE_MM2 else "DIFFERENT"
        lines.append(f"  {solver + '/osqp':<15}{ratio['qp_mean']:>8.2f}x"
                     f"{ratio['controller_mean']:>10.2f}x{'':>10}   Δ {diff:.1e} ({same})")
    load = entry.get("load_average")
    lines.append("  (ms; QP: the solver's update and solve, summed over a call's QPs; call: the "
                 "whole plan,\n  rollouts and QP builds included; the machine's 1-minute load "
                 f"average after the runs: {'unknown' if load is None else f'{load:.2f}'})")
    return "\n".join(lines)


def open_loop_errors(t: np.ndarray, tip: np.ndarray, predicted: np.ndarray, start: float
                     ) -> dict[str, float]:
    """Open-loop tip errors over ``t >= start``.

    Parameters
    ----------
    t : ndarray, shape (K,)
        s.
    tip, predicted : ndarray, shape (K, 3)
        The plant's and the model's tip, mm.
    start : float
        s.

    Returns
    -------
    dict
        ``rmse_mm`` = sqrt(mean ||e||²) and ``mean_norm_over_sqrt3_mm`` = mean ||e|| / sqrt(3)
        (the SSMR authors' open-loop "RMSE").
    """
    e = np.linalg.norm((predicted - tip)[t >= start - 1e-12], axis=1)
    return {"rmse_mm": float(np.sqrt(np.mean(e ** 2))),
            "mean_norm_over_sqrt3_mm": float(np.mean(e) / np.sqrt(3.0))}


def ssmr_report(settings: Any, tpwl_run: Any, summaries: Mapping[str, Mapping[str, Any]],
                pwa: Any, ssm: Any, ee_equilibrium: np.ndarray) -> dict[str, Any]:
    """SSMR against TPWL + SCP: open-loop tip errors and the closed loops.

    Both models, started at the equilibrium, are driven by the TPWL + SCP closed loop's
    inputs and their tips compared with the plant's over the tracking window.

    Parameters
    ----------
    settings : ControlSettings
    tpwl_run : Run
        The TPWL + SCP closed loop (its ``z``, ``u`` at the feedback rate).
    summaries : mapping
        ``{"tpwl": summary, "ssmr": summary}`` of the two closed loops.
    pwa : ReducedModel
        The TPWL model.
    ssm : SSMModel
        The SSM (tip relative to ``ee_equilibrium``, mm).
    ee_equilibrium : ndarray, shape (3,)

    Returns
    -------
    dict
        ``open_loop`` (per model :func:`open_loop_errors`), ``closed_loop`` (per controller
        :data:`CLOSED_LOOP_KEYS`), ``ssmr_mse_per_tpwl_mse``, ``ssmr_replan_hz``.
    """
    s = settings
    t, tip, u = tpwl_run.t, tpwl_run.z[:, 3:], tpwl_run.u
    X, _ = pwa.rollout(np.zeros(pwa.n_state), u[:-1], s.feedback_dt)
    Xs = ssm.rollout(np.zeros(ssm.dim), u[:-1], s.feedback_dt, what="SSM open loop")
    closed = {kind: {k: out[k] for k in CLOSED_LOOP_KEYS} for kind, out in summaries.items()}
    return {
        "open_loop": {"inputs": "the TPWL + SCP closed loop's, from the equilibrium",
                      "window_s": [s.settle_time, float(t[-1])],
                      "tpwl": open_loop_errors(t, tip, pwa.output(X)[:, 3:], s.settle_time),
                      "ssmr": open_loop_errors(t, tip, ssm.output(Xs) + ee_equilibrium,
                                               s.settle_time)},
        "closed_loop": closed,
        "ssmr_mse_per_tpwl_mse": closed["ssmr"]["mse_mm2"] / max(closed["tpwl"]["mse_mm2"],
                                                                 1e-300),
        "ssmr_replan_hz": 1.0 / s.ssmr_dt,
    }


def ssmr_markdown(report: Mapping[str, Any], config: str, task: str,
                  labels: Mapping[str, str]) -> str:
    """:func:`ssmr_report` (with ``command`` and ``identification_s``) as a Markdown table;
    ``labels`` names the controllers."""
    ol, cl = report["open_loop"], report["closed_loop"]
    lines = [f"# SSMR against TPWL + SCP: config `{config}`, task `{task}`", "",
             f"command: `{report.get('command', '')}`", "",
             "| model | open-loop tip RMSE (mm) | mean ‖e‖/√3 (mm) | closed-loop MSE (mm²) "
             "| controller mean / max (ms) | calls |", "|---|---|---|---|---|---|"]
    for kind in ("tpwl", "ssmr"):
        lines.append(f"| {labels[kind]} | {ol[kind]['rmse_mm']:.3f} | "
                     f"{ol[kind]['mean_norm_over_sqrt3_mm']:.3f} | {cl[kind]['mse_mm2']:.4f} | "
                     f"{cl[kind]['controller_ms']['mean']:.2f} / "
                     f"{cl[kind]['controller_ms']['max']:.2f} | {cl[kind]['calls']} |")
    lines += ["", f"SSMR / TPWL closed-loop MSE: {report['ssmr_mse_per_tpwl_mse']:.2f}; SSMR "
              f"replans at {report['ssmr_replan_hz']:g} Hz; SSM fit "
              f"{report['identification_s']['ssm_fit']} s."]
    return "\n".join(lines)


def paper_table1() -> dict[str, Any]:
    """The paper's Table I: ``methods`` (controller kind → ``mse`` mm², ``qp_mean``,
    ``qp_min``, ``qp_max`` ms, ``max_violation`` mm, ``time_outside`` fraction), ``units``,
    ``description`` and ``ordering_by_mse``, from ``paper_table1.json``."""
    return json.loads(_PAPER.read_text(encoding="utf-8"))
