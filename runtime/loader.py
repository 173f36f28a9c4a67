"""Load reduced models from the artifact store (design.md "Artifact contents").

>>> from softrom.runtime import load
>>> model = load("artifacts", "diamond")             # pod + tpwl + discretize + lqr
>>> linear, L = load_linear("artifacts", "diamond")  # the ROMPC baseline's model + observer
>>> koop = load_koopman("artifacts", "diamond")

Every artifact is opened through :class:`softrom.store.Store`, which checks the
manifest's schema version and re-hashes every file against its digest; a missing,
corrupt or inconsistent artifact raises :class:`LoadError` naming it.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from softrom.core.koopman import KoopmanModel
from softrom.core.ssm import SSMModel
from softrom.runtime.model import ModelError, ReducedModel
from softrom.store import Artifact, Store, StoreError

__all__ = ["LoadError", "load", "load_basis_metadata", "load_koopman", "load_linear",
           "load_ssm"]


class LoadError(RuntimeError):
    """An artifact the runtime needs is missing, corrupt or incompatible (message names it)."""


def _store(store: Store | str | os.PathLike[str]) -> Store:
    return store if isinstance(store, Store) else Store(Path(store))


def _reading(load_fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run a loader under the store's reader lock: ``softrom gc`` cannot remove what is
    being read (every loader reads its arrays into memory before it returns)."""
    @functools.wraps(load_fn)
    def locked(store: Store | str | os.PathLike[str], *args: Any, **kwargs: Any) -> Any:
        store = _store(store)
        with store.reading():
            return load_fn(store, *args, **kwargs)
    return locked


def _open(store: Store, keys: dict[str, str], stage: str, ref: ModelRef) -> Artifact:
    if stage not in keys:
        ref = ref if isinstance(ref, str) else "the model"
        have = ", ".join(sorted(keys)) or "nothing"
        raise LoadError(f"{ref}: no {stage!r} artifact (the ref reaches {have}); "
                        f"run `softrom run {stage}` for this config")
    try:
        return store.open(stage, keys[stage])
    except StoreError as exc:
        raise LoadError(f"{stage}/{keys[stage][:12]}: {exc}") from None


def _read(art: Artifact, f: Any, name: str) -> np.ndarray:
    if name not in f:
        raise LoadError(f"{art.stage}/{art.key[:12]} ({art.path / 'data.h5'}): no dataset "
                        f"{name!r}; the artifact is incompatible with this runtime")
    return f[name][()]


#: What names a model: a ref name, an artifact key (prefix) or ``"stage/key"``, or the
#: ``{stage: key}`` mapping itself (as the pipeline computes it from a config).
ModelRef = str | Mapping[str, str]


def _resolve(store: Store, ref_or_key: ModelRef) -> dict[str, str]:
    if isinstance(ref_or_key, Mapping):
        return dict(ref_or_key)
    try:
        return store.resolve(ref_or_key)
    except StoreError as exc:
        raise LoadError(f"{ref_or_key!r} in {store.root}: {exc}") from None


def _pod(store: Store, keys: dict[str, str], ref: ModelRef) -> tuple[dict[str, Any], Artifact]:
    art = _open(store, keys, "pod", ref)
    with art.h5() as f:
        out = {k: _read(art, f, k) for k in ("C_z", "z_ref", "C_y", "y_ref")}
    return out, art


def _rates(art: Artifact, f: Any) -> dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    out = {}
    for name, grp in f.items():
        if not name.startswith("dt_") or not hasattr(grp, "keys"):
            continue
        if "dt" not in grp.attrs:
            raise LoadError(f"{art.stage}/{art.key[:12]}: group {name} has no 'dt' attribute; "
                            f"incompatible artifact")
        dt = float(grp.attrs["dt"])
        out[dt] = tuple(_read(art, grp, k) for k in ("A", "B", "d"))
    if not out:
        raise LoadError(f"{art.stage}/{art.key[:12]}: no dt_* group; incompatible artifact")
    return out


def _fit_errors(attrs: Any) -> dict[str, float]:
    """The held-out fit errors a stage stored next to its model (mm, s, sample counts)."""
    return {k: float(v) for k, v in attrs.items()
            if k.endswith(("_mm", "_s")) or k in ("n_train", "n_test")}


def _build(art_names: str, **kwargs: Any) -> ReducedModel:
    try:
        return ReducedModel.from_arrays(**kwargs)
    except ModelError as exc:
        raise LoadError(f"{art_names}: inconsistent arrays: {exc}") from None


@_reading
def load(store: Store | str | os.PathLike[str], ref_or_key: ModelRef) -> ReducedModel:
    """Load the TPWL model (points, rates, gain schedule, output maps) of a ref or key.

    Parameters
    ----------
    store : Store or path
    ref_or_key : str or mapping
        Ref name (``"diamond"``), artifact key / unique prefix, ``"stage/key"``, or the
        ``{stage: key}`` mapping of the model's artifacts.

    Returns
    -------
    ReducedModel

    Raises
    ------
    LoadError
    """
    keys = _resolve(store, ref_or_key)
    pod, pod_art = _pod(store, keys, ref_or_key)
    tp = _open(store, keys, "tpwl", ref_or_key)
    with tp.h5() as f:
        points = _read(tp, f, "x")
        point_inputs = _read(tp, f, "u")
        weights = np.asarray(f.attrs["metric_weights"], float) if "metric_weights" in f.attrs \
            else None
    ds = _open(store, keys, "discretize", ref_or_key)
    with ds.h5() as f:
        discrete = _rates(ds, f)
    lq = _open(store, keys, "lqr", ref_or_key)
    with lq.h5() as f:
        gains = _read(lq, f, "gain")
        gain_dt = float(f.attrs["dt"]) if "dt" in f.attrs else 0.01
    provenance = {a.stage: a.key for a in (pod_art, tp, ds, lq)}
    provenance["ref"] = ref_or_key
    return _build("pod/tpwl/discretize/lqr", points=points, point_inputs=point_inputs,
                  discrete=discrete, gains=gains, gain_dt=gain_dt, C_z=pod["C_z"],
                  z_ref=pod["z_ref"], C_y=pod["C_y"], y_ref=pod["y_ref"],
                  metric_weights=weights, metadata=_pod_meta(pod_art), provenance=provenance)


def _pod_meta(art: Artifact) -> dict[str, Any]:
    with art.h5() as f:
        meta = {}
        for k, v in f.attrs.items():
            v = v.decode() if isinstance(v, bytes) else v
            meta[k] = v.tolist() if isinstance(v, np.ndarray) else (
                v.item() if isinstance(v, np.generic) else v)
        if "basis" in f:
            meta["rank"] = int(f["basis"].shape[1])
    return meta


@_reading
def load_linear(store: Store | str | os.PathLike[str], ref_or_key: ModelRef
                ) -> tuple[ReducedModel, np.ndarray]:
    """Load the one-point linear ROM of the ROMPC baseline and its observer gain.

    Returns
    -------
    model : ReducedModel
        One point; rates from the ``linear`` artifact's ``dt_*`` groups; the single LQR gain.
    observer_gain : ndarray, shape (2r, 6k)
    """
    keys = _resolve(store, ref_or_key)
    pod, pod_art = _pod(store, keys, ref_or_key)
    ln = _open(store, keys, "linear", ref_or_key)
    with ln.h5() as f:
        x = _read(ln, f, "x")
        u = _read(ln, f, "u")
        discrete = _rates(ln, f)
        grp = next((g for n, g in f.items() if n.startswith("dt_") and "gain" in g), None)
        if grp is None:
            raise LoadError(f"linear/{ln.key[:12]}: no dt_*/gain dataset")
        gain = grp["gain"][()]
        gain_dt = float(grp.attrs["dt"]) if "dt" in grp.attrs else 0.01
        if "observer_gain" not in grp:
            raise LoadError(f"linear/{ln.key[:12]}: no observer_gain dataset")
        L = grp["observer_gain"][()]
    model = _build("pod/linear", points=x[None], point_inputs=u[None], discrete=discrete,
                   gains=gain, gain_dt=gain_dt, C_z=pod["C_z"], z_ref=pod["z_ref"],
                   C_y=pod["C_y"], y_ref=pod["y_ref"], metadata=_pod_meta(pod_art),
                   provenance={"pod": pod_art.key, "linear": ln.key, "ref": ref_or_key})
    if L.shape != (model.n_state, model.C_y.shape[0]):
        raise LoadError(f"linear/{ln.key[:12]}: observer_gain has shape {L.shape}, expected "
                        f"{(model.n_state, model.C_y.shape[0])}")
    return model, L


@_reading
def load_koopman(store: Store | str | os.PathLike[str], ref_or_key: ModelRef) -> KoopmanModel:
    """Load the Koopman baseline's lifted model (``koopman`` artifact)."""
    keys = _resolve(store, ref_or_key)
    art = _open(store, keys, "koopman", ref_or_key)
    with art.h5() as f:
        arrays = {k: _read(art, f, k) for k in ("A", "B", "exponents", "scale_center",
                                                "scale_half_range", "position_index")}
        if "dt" not in f.attrs:
            raise LoadError(f"koopman/{art.key[:12]}: no 'dt' attribute; incompatible artifact")
        dt = float(f.attrs["dt"])
        scaled = bool(f.attrs.get("input_scaled", False))
        errors = _fit_errors(f.attrs)
        # Only a model fitted on a log names its robot here (else the basis does).
        digest = str(f.attrs["robot_digest"]) if "robot_digest" in f.attrs else None
    try:
        return KoopmanModel(**arrays, dt=dt, input_scaled=scaled, errors=errors,
                            metadata={"koopman": art.key, "ref": ref_or_key,
                                      "robot_digest": digest})
    except ValueError as exc:
        raise LoadError(f"koopman/{art.key[:12]}: {exc}") from None


@_reading
def load_ssm(store: Store | str | os.PathLike[str], ref_or_key: ModelRef
             ) -> tuple[SSMModel, dict[str, Any]]:
    """Load the SSMR model (``ssm`` artifact) and its metadata.

    Returns
    -------
    model : SSMModel
        Positions relative to the end effector's equilibrium.
    metadata : dict
        ``ee_equilibrium`` (3,) mm, ``ee_range`` (2, 3) mm (lowest and highest end-effector
        position in the data), ``robot_digest``, ``end_effector``, ``inputs`` (names),
        ``ssm`` (the artifact key).
    """
    keys = _resolve(store, ref_or_key)
    art = _open(store, keys, "ssm", ref_or_key)
    with art.h5() as f:
        arrays = {k: _read(art, f, k) for k in ("V", "W", "R", "B", "exponents", "y_eq")}
        ee_eq = _read(art, f, "ee_equilibrium")
        ee_range = _read(art, f, "ee_range")
        attrs = dict(f.attrs)
    try:
        errors = _fit_errors(attrs)
        model = SSMModel(**arrays, delays=int(attrs["delays"]), n_out=int(attrs["n_out"]),
                         dt=float(attrs["dt"]), state_bound=float(attrs["state_bound"]),
                         errors=errors)
    except (KeyError, ValueError, TypeError) as exc:
        raise LoadError(f"ssm/{art.key[:12]}: incompatible artifact ({exc})") from None
    meta = {"ee_equilibrium": ee_eq, "ee_range": ee_range,
            "robot_digest": str(attrs.get("robot_digest", "")),
            "end_effector": int(attrs.get("end_effector", -1)),
            "inputs": [str(n) for n in np.atleast_1d(attrs.get("inputs", []))],
            "ssm": art.key}
    return model, meta


@_reading
def load_basis_metadata(store: Store | str | os.PathLike[str], ref_or_key: ModelRef
                        ) -> dict[str, Any]:
    """The ``pod`` artifact's attributes (``robot_digest``, ``end_effector``,
    ``measured_nodes``, ``snapshot``, ``rank``...) of a ref, and its key as ``pod``."""
    keys = _resolve(store, ref_or_key)
    art = _open(store, keys, "pod", ref_or_key)
    return {**_pod_meta(art), "pod": art.key}

