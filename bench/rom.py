"""The hyper-reduced model against the FEM and TPWL on the unseen input (``softrom bench rom``).

The ``validate`` stage's input (seeded random smooth, used by no stage's training) drives the
hyper-reduced model from the unactuated equilibrium, as it drove the FEM and the TPWL model;
the tip error is against the FEM tip that stage stored, TPWL's is the stage's own. The
reduced and the FEM step are timed in the same process on the same input (the FEM on its
first steps only), so their ratio is from one run; both on one BLAS thread, as in the closed
loop. The Galerkin model (every element, weight
1) is the limit hyper-reduction approaches: what the basis alone allows.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from softrom.core.hrom import HyperReducedModel, element_set, reduced_model
from softrom.fem._blas import single_threaded

__all__ = ["REPORT_KEYS", "bench_rom", "galerkin_limit", "tip_rollout"]

#: The keys of the report, in order.
REPORT_KEYS = ("modes", "elements_kept", "elements", "tolerance", "step_ms", "fem_step_ms",
               "speedup", "tip_rmse_mm", "tip_rmse_tpwl_mm", "fit_s")


def tip_rollout(model: HyperReducedModel, u: np.ndarray, q0: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Tip positions of the reduced model under u (T, m) from q0 at rest, and step times.

    Returns
    -------
    tip : ndarray, shape (T + 1, 3)
        mm.
    seconds : ndarray, shape (T,)
        Wall time of every step, s.
    """
    q, v = np.asarray(q0, dtype=np.float64).copy(), np.zeros(model.n_modes)
    tip = np.empty((len(u) + 1, 3))
    seconds = np.empty(len(u))
    tip[0] = model.outputs(q, v)[0][0]
    for k in range(len(u)):
        t0 = time.perf_counter()
        q, v = model.step(q, v, u[k])
        seconds[k] = time.perf_counter() - t0
        tip[k + 1] = model.outputs(q, v)[0][0]
    return tip, seconds


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def fem_step_seconds(fem: Any, u: np.ndarray, q0: np.ndarray, steps: int) -> np.ndarray:
    """Wall time of each of the FEM's first ``steps`` steps under u from q0 at rest, s.

    The FEM runs on one numba thread here, as the reduced model does: its two-thread element
    loop waits for the second thread at every step, which on a shared, oversubscribed
    machine costs more than the loop (its results do not depend on the thread count).
    """
    import numba

    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        q, v = q0.copy(), np.zeros_like(q0)
        out = np.empty(min(steps, len(u)))
        for k in range(len(out)):
            t0 = time.perf_counter()
            q, v = fem.step(q, v, u[k])
            out[k] = time.perf_counter() - t0
    finally:
        numba.set_num_threads(threads)
    return out


def bench_rom(model: HyperReducedModel, fem: Any, validation: dict[str, Any],
              q_equilibrium: np.ndarray, basis: np.ndarray, q_ref: np.ndarray,
              fit: dict[str, Any], fem_steps: int = 300) -> dict[str, Any]:
    """The report of ``softrom bench rom``.

    Parameters
    ----------
    model : HyperReducedModel
        From the ``ecsw`` artifact.
    fem : softrom.fem.FEM
        The robot's FEM (timed only).
    validation : dict
        The ``validate`` artifact: ``u`` (T, m), ``ee_fem`` (T + 1, 3) mm, ``rms_mm`` (TPWL's).
    q_equilibrium : ndarray, shape (3N,)
        The start of the validation run, mm.
    basis, q_ref : ndarray, shapes (3N, r), (3N,)
        The basis and reference the model is built on (the pod stage's, or its own POD).
    fit : dict
        ``tolerance``, ``n_elements`` and ``fit_s`` of the ``ecsw`` artifact.
    fem_steps
        FEM steps timed.

    Returns
    -------
    dict
        :data:`REPORT_KEYS`: modes r, elements kept and in all, the tolerance, the median
        reduced and FEM step (ms), their ratio, the tip RMSE of the reduced model and of TPWL
        against the FEM over the validation run (mm), and the weight fit's time (s).
    """
    u = np.asarray(validation["u"], dtype=np.float64)
    q0 = basis.T @ (q_equilibrium - q_ref)
    # as in the closed loop: products of small matrices on one BLAS thread
    with single_threaded():
        tip, seconds = tip_rollout(model, u, q0)
        fem_s = fem_step_seconds(fem, u, q_equilibrium, fem_steps)
    step, fem_step = float(np.median(seconds)), float(np.median(fem_s))
    report = {
        "modes": model.n_modes, "elements_kept": model.n_elements,
        "elements": int(fit["n_elements"]), "tolerance": float(fit["tolerance"]),
        "step_ms": 1e3 * step, "fem_step_ms": 1e3 * fem_step, "speedup": fem_step / step,
        "tip_rmse_mm": _rmse(tip, validation["ee_fem"]),
        "tip_rmse_tpwl_mm": float(validation["rms_mm"]), "fit_s": float(fit["fit_s"])}
    return {k: report[k] for k in REPORT_KEYS}


def galerkin_limit(robot: Any, validation: dict[str, Any], q_equilibrium: np.ndarray,
                   basis: np.ndarray, q_ref: np.ndarray) -> dict[str, float]:
    """The Galerkin model (all elements, weight 1) on the validation input.

    Returns
    -------
    dict
        ``elements``, ``step_ms`` (median), ``tip_rmse_mm`` against the FEM.
    """
    elements, _ = element_set(robot)
    model = reduced_model(robot, basis, q_ref, elements)
    with single_threaded():
        tip, seconds = tip_rollout(model, np.asarray(validation["u"], dtype=np.float64),
                                   basis.T @ (q_equilibrium - q_ref))
    return {"elements": len(elements), "step_ms": 1e3 * float(np.median(seconds)),
            "tip_rmse_mm": _rmse(tip, validation["ee_fem"])}
