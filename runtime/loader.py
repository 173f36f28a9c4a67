"""Load reduced models from the artifact store (design.md "Artifact contents").

>>> from softrom.runtime import load
>>> model = load("artifacts", "diamond")             # pod + tpwl + discretize + lqr
>>> linear, L = load_linear("artifacts", "diamond")  # the ROMPC baseline's model + observer
>>> koop = load_koopman("artifacts", "diamond")

Every artifact is opened through :class:`softrom.store.Store`, which checks the
manifest's schema version and re-hashes every file against its digest; a missing,
corrupt or inconsistent artifact raises :class:`LoadError` naming it. Datasets and
attributes are read by their stage's contract (:data:`softrom.core.artifacts.CONTRACTS`):
one that is missing, or of the wrong rank, is a :class:`LoadError` naming the artifact and
the dataset; nothing is filled in by default.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from softrom.core.artifacts import CONTRACTS, ArtifactContract, shape_text
from softrom.core.koopman import KoopmanModel
from softrom.core.ssm import SSMModel
from softrom.core.zoh import rate_group
from softrom.runtime.model import ModelError, ReducedModel
from softrom.store import Artifact, Store, StoreError

__all__ = ["LoadError", "load", "load_basis_metadata", "load_koopman", "load_linear",
           "load_ssm", "resolve_ref"]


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


#: Stages whose artifacts hold what another stage's contract declares.
SAME_CONTRACT = {"plant": "ecsw"}


def _contract(stage: str) -> ArtifactContract:
    return CONTRACTS[SAME_CONTRACT.get(stage, stage)]


def _where(art: Artifact) -> str:
    return f"{art.stage}/{art.key[:12]} ({art.path / _contract(art.stage).file})"


def _dataset(art: Artifact, f: Any, path: str) -> Any:
    """Dataset ``path`` of ``art``'s open data file, checked against its declaration."""
    ds = _contract(art.stage).dataset(path)
    if path not in f:
        raise LoadError(f"{_where(art)}: no dataset {path!r}, which the {art.stage} contract "
                        f"declares {shape_text(ds.shape)}; rebuild it with "
                        f"`softrom run {art.stage}`")
    problem = ds.problem(f[path].shape)
    if problem:
        raise LoadError(f"{_where(art)}: dataset {path!r} {problem}")
    return f[path]


def _read(art: Artifact, f: Any, path: str) -> np.ndarray:
    return _dataset(art, f, path)[()]


def _attr(art: Artifact, f: Any, name: str, group: str = "") -> Any:
    """Attribute ``name`` of ``group`` (``""``: the root) of ``art``'s open data file."""
    _contract(art.stage).attr(name, group)
    node = f[group] if group else f
    if name not in node.attrs:
        where = f" of group {group!r}" if group else ""
        raise LoadError(f"{_where(art)}: no attribute {name!r}{where}, which the {art.stage} "
                        f"contract declares; rebuild it with `softrom run {art.stage}`")
    value = node.attrs[name]
    return value.decode() if isinstance(value, bytes) else value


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


def resolve_ref(store: Store | str | os.PathLike[str], ref_or_key: ModelRef) -> dict[str, str]:
    """The ``{stage: key}`` mapping of a ref name, artifact key or mapping (returned as is).

    Raises
    ------
    LoadError
        No such ref or key in the store.
    """
    return _resolve(_store(store), ref_or_key)


def _pod(store: Store, keys: dict[str, str], ref: ModelRef) -> tuple[dict[str, Any], Artifact]:
    art = _open(store, keys, "pod", ref)
    with art.h5() as f:
        out = {k: _read(art, f, k) for k in ("C_z", "z_ref", "C_y", "y_ref")}
    return out, art


def _rates(art: Artifact, f: Any) -> dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``{dt: (A, B, d)}`` of every rate group (the groups carrying the declared ``dt``)."""
    rate = _contract(art.stage).attr("dt", rate_group(1.0))
    out = {}
    for name, grp in f.items():
        if hasattr(grp, "keys") and rate.on(name):
            dt = float(_attr(art, f, "dt", name))
            out[dt] = tuple(_read(art, f, f"{name}/{k}") for k in ("A", "B", "d"))
    if not out:
        raise LoadError(f"{_where(art)}: no rate group {rate.group!r}, which the {art.stage} "
                        f"contract declares")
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
        weights = np.asarray(_attr(tp, f, "metric_weights"), float)
    ds = _open(store, keys, "discretize", ref_or_key)
    with ds.h5() as f:
        discrete = _rates(ds, f)
    lq = _open(store, keys, "lqr", ref_or_key)
    with lq.h5() as f:
        gains = _read(lq, f, "gain")
        gain_dt = float(_attr(lq, f, "dt"))
    provenance = {a.stage: a.key for a in (pod_art, tp, ds, lq)}
    provenance["ref"] = ref_or_key
    return _build("pod/tpwl/discretize/lqr", points=points, point_inputs=point_inputs,
                  discrete=discrete, gains=gains, gain_dt=gain_dt, C_z=pod["C_z"],
                  z_ref=pod["z_ref"], C_y=pod["C_y"], y_ref=pod["y_ref"],
                  metric_weights=weights, metadata=_pod_meta(pod_art), provenance=provenance)


#: The basis attributes the runtime relies on (the plant's robot, the Koopman controller's
#: end-effector rows of y).
_POD_META = ("robot_digest", "end_effector", "measured_nodes")


def _pod_meta(art: Artifact) -> dict[str, Any]:
    with art.h5() as f:
        for k in _POD_META:
            _attr(art, f, k)
        meta = {}
        for k, v in f.attrs.items():
            v = v.decode() if isinstance(v, bytes) else v
            meta[k] = v.tolist() if isinstance(v, np.ndarray) else (
                v.item() if isinstance(v, np.generic) else v)
        meta["rank"] = int(_dataset(art, f, "basis").shape[1])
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
        gain_dt = float(_attr(ln, f, "feedback_dt"))
        g = rate_group(gain_dt)
        gain = _read(ln, f, f"{g}/gain")
        L = _read(ln, f, f"{g}/observer_gain")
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
        dt = float(_attr(art, f, "dt"))
        digest = str(_attr(art, f, "robot_digest"))
        errors = _fit_errors(f.attrs)
    try:
        return KoopmanModel(**arrays, dt=dt, errors=errors,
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
        scalars = {k: _attr(art, f, k) for k in ("delays", "n_out", "dt", "state_bound")}
        meta = {"ee_equilibrium": ee_eq, "ee_range": ee_range,
                "robot_digest": str(_attr(art, f, "robot_digest")),
                "end_effector": int(_attr(art, f, "end_effector")),
                "inputs": [str(n) for n in np.atleast_1d(_attr(art, f, "inputs"))],
                "ssm": art.key}
        errors = _fit_errors(f.attrs)
    try:
        model = SSMModel(**arrays, delays=int(scalars["delays"]), n_out=int(scalars["n_out"]),
                         dt=float(scalars["dt"]), state_bound=float(scalars["state_bound"]),
                         errors=errors)
    except (ValueError, TypeError) as exc:
        raise LoadError(f"{_where(art)}: inconsistent arrays ({exc})") from None
    return model, meta


@_reading
def load_basis_metadata(store: Store | str | os.PathLike[str], ref_or_key: ModelRef
                        ) -> dict[str, Any]:
    """The ``pod`` artifact's attributes (``robot_digest``, ``end_effector``,
    ``measured_nodes``, ``snapshot``, ``rank``...) of a ref, and its key as ``pod``."""
    keys = _resolve(store, ref_or_key)
    art = _open(store, keys, "pod", ref_or_key)
    return {**_pod_meta(art), "pod": art.key}

