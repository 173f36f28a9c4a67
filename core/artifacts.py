"""The artifact contract: what every stage writes and what the runtime may rely on.

A stage's artifact is one data file (``data.h5`` or ``data.zarr``) holding the datasets and
attributes its :class:`ArtifactContract` declares. The stage's writer checks every dataset
against the declaration as it is written (an undeclared name, a wrong rank, fixed extent or
unit is an error) and, before the artifact is published, that every declared dataset and
attribute is there; the runtime's loader reads by the same declaration and names the
artifact and the dataset when one is missing. The table "Artifact contents" of
``docs/design.md`` is generated from :data:`CONTRACTS` (``make docs``).

Names and units may hold fields in braces, each matching one path component (in units: any
text): ``dt_{dt}/A`` is the state matrix of every rate group ``dt_0.05``, ``dt_0.01``...;
``{run}/u`` the input of every run; the units ``{input}`` are the robot's input units
(``mN``, or ``mN/kPa`` with cavities). A description may use the same fields: the
description written beside ``dt_0.05/A`` says ``at 0.05 s``.

>>> CONTRACTS["lqr"].dataset("gain").shape
('N', 'm', '2r')
>>> CONTRACTS["discretize"].dataset("dt_0.05/A").description_for("dt_0.05/A", "1")
'ZOH state matrices at 0.05 s'
"""

from __future__ import annotations

import re
import sys
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ArtifactContract", "Attr", "CONTRACTS", "ContractError", "Dataset",
           "markdown_table", "shape_text"]

#: An extent: a fixed length or a symbol (``"N"``, ``"2r"``, ``"T+1"``).
Extent = int | str


class ContractError(ValueError):
    """A dataset or an artifact disagrees with its stage's contract (the message names
    the stage, the dataset and the declaration)."""


def _pattern(template: str, field: str) -> re.Pattern[str]:
    """``template`` as a regex: literal text, each ``{name}`` a group matching ``field``."""
    parts = re.split(r"\{(\w+)\}", template)
    regex = "".join(re.escape(p) if i % 2 == 0 else f"(?P<{p}>{field})"
                    for i, p in enumerate(parts))
    return re.compile(regex + r"\Z")


def _match(template: str, text: str, field: str = "[^/]+") -> dict[str, str] | None:
    m = _pattern(template, field).match(text)
    return None if m is None else m.groupdict()


def shape_text(shape: Iterable[Extent]) -> str:
    """``(3N, r)``, ``(3N,)``: a declared shape as the docs write it."""
    items = [str(n) for n in shape]
    return f"({items[0]},)" if len(items) == 1 else f"({', '.join(items)})"


@dataclass(frozen=True)
class Dataset:
    """One declared dataset (HDF5 dataset or Zarr array).

    Attributes
    ----------
    name : str
        Path inside the data file; ``{field}`` stands for one path component.
    shape : tuple of int or str
        Its extents: an int is a fixed length, a str a symbol (``"N"``, ``"2r"``) of which
        only the rank is checked.
    units : str
        The ``units`` attribute; ``{input}`` stands for the robot's input units.
    description : str
        The ``description`` attribute written beside it; may use the fields of the name
        and the units.
    optional : bool
        Written only in some variants of the stage (e.g. one recipe); not checked at publish.
    """

    name: str
    shape: tuple[Extent, ...]
    units: str
    description: str
    optional: bool = False

    def matches(self, path: str) -> bool:
        """Whether ``path`` is this dataset (or one instance of its pattern)."""
        return _match(self.name, path) is not None

    def problem(self, shape: tuple[int, ...], units: str | None = None) -> str | None:
        """What is wrong with an array of ``shape`` and ``units`` here, or None."""
        if len(shape) != len(self.shape):
            return (f"has {len(shape)} dimension(s) {tuple(shape)}, the contract declares "
                    f"{shape_text(self.shape)}")
        for axis, (n, want) in enumerate(zip(shape, self.shape, strict=True)):
            if isinstance(want, int) and n != want:
                return (f"has length {n} along axis {axis}, the contract declares "
                        f"{shape_text(self.shape)}")
        if units is not None and _match(self.units, units, ".+") is None:
            return f"has units {units!r}, the contract declares {self.units!r}"
        return None

    def description_for(self, path: str, units: str) -> str:
        """The description of the instance ``path`` with ``units`` (fields filled in)."""
        fields = {**(_match(self.name, path) or {}), **(_match(self.units, units, ".+") or {})}
        return self.description.format(**fields)


@dataclass(frozen=True)
class Attr:
    """One declared attribute.

    Attributes
    ----------
    name : str
        Attribute name (``*`` in a name: a family of attributes, documented, not checked).
    description : str
        What it holds, with units.
    group : str
        Path pattern of the group holding it (``"dt_{dt}"``); ``""`` is the root.
    optional : bool
        Written only by some variants of the stage; not checked at publish.
    """

    name: str
    description: str
    group: str = ""
    optional: bool = False

    def on(self, group: str) -> bool:
        """Whether the group at path ``group`` (``""``: the root) carries this attribute."""
        return _match(self.group, group) is not None


@dataclass(frozen=True)
class ArtifactContract:
    """What one stage's artifact holds.

    Attributes
    ----------
    stage : str
        The stage writing it.
    datasets : tuple of Dataset
    attrs : tuple of Attr
    file : str
        ``"data.h5"`` or ``"data.zarr"``.
    """

    stage: str
    datasets: tuple[Dataset, ...]
    attrs: tuple[Attr, ...] = ()
    file: str = "data.h5"

    def dataset(self, path: str) -> Dataset:
        """The declaration of dataset ``path``.

        Raises
        ------
        ContractError
            If the contract declares no such dataset.
        """
        for ds in self.datasets:
            if ds.matches(path):
                return ds
        raise ContractError(f"{self.stage}: dataset {path!r} is not declared in the {self.stage} "
                            f"artifact contract (softrom.core.artifacts); it declares "
                            f"{', '.join(d.name for d in self.datasets)}")

    def attr(self, name: str, group: str = "") -> Attr:
        """The declaration of attribute ``name`` of ``group`` (``""``: the root).

        Raises
        ------
        ContractError
            If the contract declares no such attribute.
        """
        for a in self.attrs:
            if a.name == name and a.on(group):
                return a
        where = f"group {group!r}" if group else "the root"
        raise ContractError(f"{self.stage}: attribute {name!r} of {where} is not declared in "
                            f"the {self.stage} artifact contract (softrom.core.artifacts)")

    def check(self, path: str, shape: tuple[int, ...], units: str, file: str) -> Dataset:
        """Check a dataset about to be written; return its declaration.

        Raises
        ------
        ContractError
            Naming the stage and the dataset: undeclared, in the wrong data file, or of the
            wrong rank, fixed extent or units.
        """
        ds = self.dataset(path)
        if file != self.file:
            raise ContractError(f"{self.stage}/{path}: the {self.stage} artifact is "
                                f"{self.file}, not {file}")
        problem = ds.problem(tuple(shape), units)
        if problem:
            raise ContractError(f"{self.stage}/{path}: {problem}")
        return ds

    def missing(self, datasets: Collection[str],
                attrs: Mapping[str, Collection[str]]) -> list[str]:
        """What a finished artifact lacks.

        Parameters
        ----------
        datasets : collection of str
            Path of every dataset in the data file.
        attrs : mapping
            ``{group path: attribute names}`` of every group (``""``: the root).

        Returns
        -------
        list of str
            ``"dataset 'gain'"``, ``"attribute 'dt' of group 'dt_0.05'"``...; empty if
            nothing is missing.
        """
        out = [f"dataset {ds.name!r}" for ds in self.datasets
               if not ds.optional and not any(ds.matches(p) for p in datasets)]
        for a in self.attrs:
            if a.optional or "*" in a.name:
                continue
            groups = [g for g in attrs if a.on(g)]
            if not groups:
                out.append(f"group {a.group!r}" if a.group else f"attribute {a.name!r}")
            for g in groups:
                if a.name not in attrs[g]:
                    out.append(f"attribute {a.name!r}" + (f" of group {g!r}" if g else ""))
        return out


_IN = "{input}"
_RATE = "dt_{dt}"


def _rate_dt() -> Attr:
    return Attr("dt", "sampling time of the group's matrices (s)", group=_RATE)


_FITTED_ON = Attr("robot_digest", 'digest of the robot, or "log:" and the digest of the log '
                                  "it was fitted on")


CONTRACTS: dict[str, ArtifactContract] = {c.stage: c for c in (
    ArtifactContract("sample", (
        Dataset("{run}/u", ("T", "m"), _IN,
                "inputs (cable tensions, then cavity pressures) of the {run} run, one row per "
                "step (T, m)"),
        Dataset("{run}/segment_bounds", ("S", 2), "step",
                "[start, stop) steps of each independently simulated segment (S, 2)"),
        Dataset("{run}/segment_start", ("S",), "1",
                "initial state of each segment: 0 undeformed rest, 1 static equilibrium (S,)"),
    ), (
        Attr("upper_bounds_mN", "each input's upper bound, in its unit (input_units)"),
        Attr("input_units", "unit of each input"),
        Attr("dt", "FEM step (s)"),
        Attr("pod_seed", "seed of the pod run's design"),
        Attr("tpwl_seed", "seed of the tpwl run's design"),
    )),
    ArtifactContract("simulate", (
        Dataset("q_equilibrium", ("3N",), "mm",
                "unactuated static equilibrium positions (3N,)"),
        Dataset("{run}/u", ("T", "m"), _IN, "input of every step (T, m)"),
        Dataset("{run}/step_from", ("T",), "1",
                "step j goes from state step_from[j] to step_from[j]+1"),
        Dataset("{run}/state_offset", ("S+1",), "1",
                "index of the first state of every segment (S + 1,)"),
        Dataset("{run}/segment_start", ("S",), "1",
                "initial state per segment: 0 rest, 1 equilibrium (S,)"),
        Dataset("{run}/q", ("n_states", "3N"), "mm", "full-order positions at every state"),
        Dataset("{run}/v", ("n_states", "3N"), "mm/s", "full-order velocities at every state"),
    ), (
        Attr("dt", "FEM step (s)"),
        Attr("robot_digest", "digest of the simulated robot"),
    ), file="data.zarr"),
    ArtifactContract("pod", (
        Dataset("basis", ("3N", "r"), "1", "POD basis U (3N, r), orthonormal columns"),
        Dataset("q_ref", ("3N",), "mm", "reference positions q_ref (3N,)"),
        Dataset("singular_values", ("l",), "snapshot units",
                "singular values of the snapshot matrix, descending: all n (dense) or the l "
                "computed ones (randomized)"),
        Dataset("energy_discarded", ("n",), "1",
                "entry j: share of snapshot energy discarded keeping j modes (n,)"),
        Dataset("C_z", (6, "2r"), "1", "z = C_z x + z_ref: end effector [v; q] (6, 2r)"),
        Dataset("z_ref", (6,), "mm/s, mm", "end-effector offset (6,)"),
        Dataset("C_y", ("6k", "2r"), "1",
                "y = C_y x + y_ref: measured nodes [v (3k); q (3k)] (6k, 2r)"),
        Dataset("y_ref", ("6k",), "mm/s, mm", "measured-node offset (6k,)"),
    ), (
        Attr("snapshot", "pod.snapshot: what the snapshots are"),
        Attr("robot_digest", "digest of the robot (a model of another robot is refused)"),
        Attr("end_effector", "end-effector node"),
        Attr("measured_nodes", "measured nodes (k,), in the order of y"),
        Attr("svd", "SVD used: dense or randomized"),
        Attr("reference", "pod.reference: what q_ref is"),
        Attr("rank", "basis size r"),
    )),
    ArtifactContract("tpwl", (
        Dataset("x", ("N", "2r"), "mm/s, mm", "linearisation points [v; q] (N, 2r), reduced"),
        Dataset("u", ("N", "m"), _IN,
                "input of the step that added each point (N, m); 0 for the first point"),
        Dataset("state_index", ("N",), "1",
                "index of each point's state in the simulate artifact's tpwl run"),
        Dataset("A_c", ("N", "2r", "2r"), "1/s", "continuous state matrices (N, 2r, 2r)"),
        Dataset("B_c", ("N", "2r", "m"), "1/(kg s)",
                "continuous input matrices (N, 2r, m); u in mN"),
        Dataset("d_c", ("N", "2r"), "mm/s^2", "continuous affine terms (N, 2r)"),
        Dataset("F", ("N", "r"), "mN", "reduced internal + gravity force U^T f(q_i) (N, r)"),
        Dataset("K", ("N", "r", "r"), "mN/mm", "reduced tangent stiffness U^T K U (N, r, r)"),
        Dataset("D", ("N", "r", "r"), "mN s/mm", "reduced damping U^T D U (N, r, r)"),
        Dataset("H", ("N", "r", "m"), "1", "reduced input matrix U^T H(q_i) (N, r, m)"),
        Dataset("M", ("r", "r"), "kg", "reduced mass matrix U^T M U (r, r)"),
        Dataset("selection_errors", ("n_tested",), "mm/s",
                "one-step error of every tested step during selection"),
    ), (
        Attr("metric_weights", "diagonal of the point metric's weight W (2r,)"),
        Attr("variant", "tpwl.variant of the selection"),
        Attr("threshold", "tpwl.threshold of the selection (mm/s)"),
    )),
    ArtifactContract("discretize", (
        Dataset("dt_{dt}/A", ("N", "2r", "2r"), "1", "ZOH state matrices at {dt} s"),
        Dataset("dt_{dt}/B", ("N", "2r", "m"), "1/kg s", "ZOH input matrices at {dt} s"),
        Dataset("dt_{dt}/d", ("N", "2r"), "mm/s, mm", "ZOH affine terms at {dt} s"),
    ), (_rate_dt(),)),
    ArtifactContract("lqr", (
        Dataset("gain", ("N", "m", "2r"), "mN per state unit",
                "LQR gain per point (N, m, 2r): u = u* + G_i (x - x*)"),
        Dataset("Q", (6, 6), "1/mm^2", "end-effector weight Q (6, 6)"),
        Dataset("R", ("m", "m"), "1/mN^2", "input weight R (m, m)"),
    ), (
        Attr("dt", "sampling time of the gains (s); must equal control.feedback_dt"),
    )),
    ArtifactContract("linear", (
        Dataset("x", ("2r",), "mm/s, mm", "equilibrium point [v; q] (2r,)"),
        Dataset("u", ("m",), _IN, "input at the equilibrium (m,)"),
        Dataset("A_c", ("2r", "2r"), "1/s", "continuous state matrix (2r, 2r)"),
        Dataset("B_c", ("2r", "m"), "1/(kg s)", "continuous input matrix (2r, m)"),
        Dataset("d_c", ("2r",), "mm/s^2", "continuous affine term (2r,)"),
        Dataset("dt_{dt}/A", ("2r", "2r"), "1", "ZOH state matrix at {dt} s"),
        Dataset("dt_{dt}/B", ("2r", "m"), "1/kg s", "ZOH input matrix at {dt} s"),
        Dataset("dt_{dt}/d", ("2r",), "mm/s, mm", "ZOH affine term at {dt} s"),
        Dataset("dt_{dt}/gain", ("m", "2r"), "mN per state unit",
                "single LQR gain (m, 2r): u = u* + G (x - x*)"),
        Dataset("dt_{dt}/observer_gain", ("2r", "6k"), "1",
                "Luenberger gain, filter form (2r, 6k): x = x- + L (y - C_y x- - y_ref)"),
    ), (
        _rate_dt(),
        Attr("feedback_dt", "control.feedback_dt (s): the group holding gain and observer_gain"),
    )),
    ArtifactContract("koopman", (
        Dataset("A", ("p", "p"), "1", "lifted state matrix (p, p)"),
        Dataset("B", ("p", "m"), "1/{input}", "lifted input matrix (p, m), u in {input}"),
        Dataset("exponents", ("p", "6+m"), "1",
                "monomial exponents of the observables over zeta = [z_k, z_{{k-1}}, "
                "u_{{k-1}}] (p, 6 + m)"),
        Dataset("scale_center", ("6+m",), "mm, {input}",
                "zeta scaling: (zeta - center) / half_range in [-1, 1]"),
        Dataset("scale_half_range", ("6+m",), "mm, {input}",
                "zeta scaling half ranges (6 + m,)"),
        Dataset("position_index", (3,), "1",
                "rows of the lifted state holding the scaled position (3,)"),
    ), (
        Attr("dt", "sampling time of the lifted model (s)"),
        _FITTED_ON,
        Attr("inputs", "input names (fitted on a log)", optional=True),
        *(Attr(k, d) for k, d in (
            ("one_step_rms_mm", "held-out one-step error, RMS (mm)"),
            ("one_step_max_mm", "held-out one-step error, max (mm)"),
            ("open_loop_rms_mm", "held-out open-loop error, RMS (mm)"),
            ("open_loop_max_mm", "held-out open-loop error, max (mm)"),
            ("open_loop_horizon_s", "horizon of the open-loop error (s)"),
            ("n_train", "training samples"),
            ("n_test", "held-out samples"))),
    )),
    ArtifactContract("validate", (
        Dataset("t", ("T+1",), "s", "time of every state (T + 1,)"),
        Dataset("u", ("T", "m"), _IN, "validation input (T, m), seeded random smooth"),
        Dataset("ee_fem", ("T+1", 3), "mm", "FEM end-effector position (T+1, 3)"),
        Dataset("ee_rom", ("T+1", 3), "mm", "PWA ROM open-loop end-effector position (T+1, 3)"),
        Dataset("active_point", ("T",), "1", "point used at each ROM step"),
    ), (
        Attr("rms_mm", "open-loop end-effector error, RMS (mm)"),
        Attr("max_mm", "open-loop end-effector error, max (mm)"),
        Attr("duration", "length of the validation run (s)"),
    )),
    ArtifactContract("ecsw", (
        Dataset("elements", ("k",), "1",
                "kept elements (k,): indices into the robot's tets, then each material "
                "layer's tets"),
        Dataset("weights", ("k",), "1", "ECSW weight xi_e > 0 of each kept element (k,)"),
        Dataset("node_basis", ("n", 3, "r"), "1",
                "rows of the POD basis U at the model's n active nodes (n, 3, r)"),
        Dataset("node_ref", ("n", 3), "mm", "q_ref at the active nodes (n, 3)"),
        Dataset("active_nodes", ("n",), "1", "mesh node of each active node (n,)"),
        Dataset("element_nodes", ("k", 4), "1", "active-node index of each element corner"),
        Dataset("element_grads", ("k", 4, 3), "1/mm",
                "shape-function gradients in the rest element frame (k, 4, 3)"),
        Dataset("element_volume", ("k",), "mm^3", "rest volume times weight (k,)"),
        Dataset("element_p_local", ("k", 4, 3), "mm",
                "rest positions in the rest element frame (k, 4, 3)"),
        Dataset("element_lame", ("k", 2), "kPa", "Lame constants (lambda, mu) per element"),
        Dataset("mass", ("r", "r"), "kg", "reduced mass U^T M U (r, r)"),
        Dataset("force0", ("r",), "mN",
                "U^T (gravity + fixed-node spring force at q_ref) (r,)"),
        Dataset("spring", ("r", "r"), "mN/mm", "fixed-node springs k_s U_f^T U_f (r, r)"),
        Dataset("cable_nodes", ("P", 4), "1", "active nodes of every cable point (P, 4)"),
        Dataset("cable_weights", ("P", 4), "1", "barycentric weights of every cable point"),
        Dataset("cable_index", ("P",), "1", "cable of each cable point (P,)"),
        Dataset("cable_prev", ("P",), "1",
                "path vertex before each point: a point (< P), P + cable (its pull point) or "
                "-1"),
        Dataset("cable_next", ("P",), "1", "path vertex after each point, or -1 (P,)"),
        Dataset("pull_points", ("c", 3), "mm", "pull point of each cable, NaN if none (c, 3)"),
        Dataset("cavity_nodes", ("V", 4), "1", "active nodes of every cavity vertex (V, 4)"),
        Dataset("cavity_weights", ("V", 4), "1", "barycentric weights of every cavity vertex"),
        Dataset("cavity_index", ("V",), "1", "cavity of each vertex (V,)"),
        Dataset("cavity_triangles", ("T", 3), "1",
                "cavity triangles, vertex indices, normals out of the cavity (T, 3)"),
        Dataset("output_nodes", ("o",), "1",
                "active-node index of the end effector, then of the measured nodes (1 + k,)"),
        Dataset("rest_state", ("r",), "mm",
                "reduced position U^T (X0 - q_ref) of the undeformed mesh, where a plant "
                "starts (r,)"),
    ), (
        Attr("tolerance", "ecsw.tolerance: the relative residual asked for"),
        Attr("residual", "relative residual |G xi - b| / |b| reached on the training "
                         "snapshots"),
        Attr("heldout_residual", "relative residual on the held-out snapshots"),
        Attr("n_elements", "elements of the full model (tets + layer tets)"),
        Attr("n_snapshots", "training snapshots"),
        Attr("dt", "FEM step (s)"),
        Attr("rayleigh_mass", "Rayleigh alpha (1/s)"),
        Attr("rayleigh_stiffness", "Rayleigh beta (s)"),
        Attr("robot_digest", "digest of the robot (a model of another robot is refused)"),
    )),
    ArtifactContract("decay", (
        Dataset("ee", ("n", "T+1", 3), "mm",
                "end-effector position minus its equilibrium after each release, every FEM "
                "step (n, T+1, 3)"),
        Dataset("ee_equilibrium", (3,), "mm",
                "end-effector position at the unactuated equilibrium (3,)"),
        Dataset("u_hold", ("n", "m"), _IN,
                "input held before each release (n, m); zeros for the modes recipe"),
        Dataset("omega", ("modes",), "rad/s",
                "lowest linear modes' angular frequencies at q_eq (modes,)", optional=True),
    ), (
        Attr("dt", "FEM step (s)"),
        Attr("recipe", "decay.recipe"),
        Attr("end_effector", "end-effector node"),
    )),
    ArtifactContract("ssm", (
        Dataset("V", ("n_y", "r"), "1", "chart: x = V^T (y - y_eq) (n_y, r)"),
        Dataset("W", ("n_y", "p"), "mm", "manifold: y = y_eq + W phi(x) (n_y, p)"),
        Dataset("R", ("r", "p"), "1/s", "reduced flow: x' = R phi(x) + B u (r, p)"),
        Dataset("B", ("r", "m"), "1/(s {input})", "input matrix (r, m), u in {input}"),
        Dataset("exponents", ("p", "r"), "1",
                "monomial exponents of phi over the r coordinates (p, r)"),
        Dataset("y_eq", ("n_y",), "mm",
                "observable at the equilibrium (n_y,): zeros, positions are relative to "
                "ee_equilibrium"),
        Dataset("ee_equilibrium", (3,), "mm",
                "end-effector position at the unactuated equilibrium (3,)"),
        Dataset("ee_range", (2, 3), "mm",
                "lowest and highest end-effector position in the data (2, 3): the polynomial "
                "model extrapolates badly beyond it"),
        Dataset("eigenvalues", ("r", 2), "1/s",
                "eigenvalues [re, im] of the linear part of the flow (r, 2)"),
    ), (
        Attr("dt", "sampling time of the observable (s)"),
        Attr("delays", "ssm.delays: delayed copies in the observable"),
        Attr("n_out", "tracked outputs (the first n_out entries of y)"),
        Attr("state_bound", "largest reduced state seen in the data"),
        _FITTED_ON,
        Attr("end_effector", "end-effector node (-1 when fitted on a log)"),
        Attr("inputs", "input names"),
        Attr("*_mm, *_s", "held-out errors of the fit (mm) and their horizons (s)"),
    )),
    ArtifactContract("arx", (
        Dataset("A", ("n", "n(d+1)"), "1",
                "coefficients of the stacked observations [y_k; ...; y_{{k-d}}], newest first "
                "(n, n (d + 1)): y_{{k+1}} = y_k + A [y_k; ...; y_{{k-d}}] + B u_k + c"),
        Dataset("B", ("n", "m"), "mm/({input})", "input coefficients (n, m)"),
        Dataset("c", ("n",), "mm", "constant increment per step (n,)"),
        Dataset("tip_index", (3,), "1", "columns of y holding the tip x, y, z (3,)"),
        Dataset("tip_range", (2, 3), "mm",
                "lowest and highest tip position in the training data (2, 3)"),
    ), (
        Attr("dt", "sampling time of the model: the log's sample interval (s)"),
        Attr("delays", "arx.delays: the model uses y_{k-d} ... y_k"),
        Attr("observed", "names of the observed columns, in the order of y"),
        _FITTED_ON,
        Attr("inputs", "input names"),
        Attr("*_mm", "held-out tip RMSE (mm) of the windowed open-loop predictions: "
                     "one_step (one sample step), open_loop_1s, whole_run; NaN without a "
                     "held-out run"),
        Attr("n_train", "training steps"),
        Attr("n_test", "held-out samples"),
    )),
)}


# ----------------------------------------------------------------------------- the docs

def markdown_table() -> str:
    """The "Artifact contents" table of ``docs/design.md``: every declared dataset and
    attribute of :data:`CONTRACTS`, one row each."""
    rows = ["| stage | dataset or attribute | shape | units | description |",
            "|---|---|---|---|---|"]
    for c in CONTRACTS.values():
        first = f"`{c.stage}`" + (f" ({c.file})" if c.file != "data.h5" else "")
        for ds in c.datasets:
            desc = ds.description.replace("{{", "{").replace("}}", "}")
            desc += " (not always written)" if ds.optional else ""
            rows.append(f"| {first} | `{ds.name}` | {shape_text(ds.shape)} | {ds.units} | "
                        f"{_cell(desc)} |")
            first = ""
        for a in c.attrs:
            where = f"attr of `{a.group}`" if a.group else "attr"
            desc = a.description + (" (not always written)" if a.optional else "")
            rows.append(f"| {first} | `{a.name}` | {where} | | {_cell(desc)} |")
            first = ""
    return "\n".join(rows) + "\n"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


BEGIN = "<!-- artifact contents: generated from softrom.core.artifacts by `make docs` -->"
END = "<!-- end of artifact contents -->"


def update_design(path: Path) -> bool:
    """Rewrite the generated table between :data:`BEGIN` and :data:`END` of ``path``;
    return whether it changed."""
    text = path.read_text(encoding="utf-8")
    head, found, rest = text.partition(BEGIN)
    _, found_end, tail = rest.partition(END)
    if not found or not found_end:
        raise ContractError(f"{path}: no {BEGIN!r} ... {END!r} section")
    new = f"{head}{BEGIN}\n{markdown_table()}{END}{tail}"
    if new != text:
        path.write_text(new, encoding="utf-8")
    return new != text


if __name__ == "__main__":
    update_design(Path(sys.argv[1]))
