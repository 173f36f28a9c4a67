"""Stage ``sample``: seeded Latin-hypercube input designs (docs/method.md).

A *run* (the POD run or the TPWL run) is two designs, each preceded by a zero-input settling
segment from the undeformed mesh: *ramps* (the input moves linearly from one sample to the
next through ``interpolation_points`` intermediate values, starting from u = 0) and *steps*
(each sample held for ``hold_steps`` steps). With the paper's settings the POD run has
3,151 inputs (3,152 states) and the TPWL run 30,601 inputs (30,602 states).

For parallel simulation a run is cut into *segments*. The first segment of each design
starts from the undeformed mesh and contains its settling phase, exactly as in the paper;
later segments start from the settled (static) equilibrium with zero velocity. Cuts are
placed only at sample boundaries (a ramp knot or the start of a hold), so every segment
holds whole samples and is about ``segment_steps`` long.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from softrom.core.artifacts import CONTRACTS
from softrom.core.schema import Int
from softrom.stages.base import Stage, StageContext
from softrom.stages.errors import StageError
from softrom.store import Artifact

#: The two data runs of the method: the POD run and the TPWL run.
RUNS = ("pod", "tpwl")

#: Segment start codes stored in the artifact.
START_REST, START_EQUILIBRIUM = 0, 1


@dataclass(frozen=True)
class InputRun:
    """An input sequence cut into independently simulated segments.

    Attributes
    ----------
    u : ndarray, shape (T, m)
        Cable tension applied during each step, mN.
    segment_bounds : ndarray of int64, shape (S, 2)
        ``[start, stop)`` step ranges of the segments; they tile ``0..T``.
    segment_start : ndarray of int8, shape (S,)
        Initial state of each segment: :data:`START_REST` (undeformed mesh, v = 0) or
        :data:`START_EQUILIBRIUM` (static equilibrium under u = 0, v = 0).
    """

    u: np.ndarray
    segment_bounds: np.ndarray
    segment_start: np.ndarray

    @property
    def n_steps(self) -> int:
        """Number of inputs T (the run has T + 1 states per uncut sequence)."""
        return int(self.u.shape[0])


def latin_hypercube(n: int, upper: np.ndarray, seed: int, *, optimize: bool = True,
                    key: str = "sample") -> np.ndarray:
    """Seeded Latin-hypercube design in the box ``[0, upper]``.

    Uses scipy's scrambled LHS improved by random coordinate swaps on the centred
    discrepancy (a space-filling criterion in the spirit of pyDOE's maximin LHS).

    Parameters
    ----------
    n
        Number of samples (>= 1).
    upper : ndarray, shape (m,)
        Upper bound of every input (mN); the lower bound is 0.
    seed
        Seed of the design; the same seed gives the same design.
    optimize
        Improve space filling by random-cd swaps (seconds for n = 500); without it, a
        plain scrambled LHS.
    key
        Config key named in error messages.

    Returns
    -------
    ndarray, shape (n, m)
        Samples, mN.
    """
    upper = np.asarray(upper, dtype=np.float64)
    if n < 1:
        raise StageError(key, f"need at least 1 sample, got {n}")
    if upper.ndim != 1 or upper.size == 0 or np.any(~np.isfinite(upper)) or np.any(upper <= 0):
        raise StageError(key, f"input upper bounds must be finite and > 0, got {upper.tolist()}")
    from scipy.stats import qmc  # heavy (~1 s): only when sampling, not on every import

    method = "random-cd" if optimize and n > 1 else None
    sampler = qmc.LatinHypercube(d=upper.size, optimization=method,
                                 rng=np.random.default_rng(seed))
    return sampler.random(n) * upper


def ramp_inputs(samples: np.ndarray, interpolation_points: int) -> np.ndarray:
    """Piecewise-linear input through ``0, s_1, ..., s_n``.

    Parameters
    ----------
    samples : ndarray, shape (n, m)
        Knots, mN.
    interpolation_points
        Intermediate values between consecutive knots (paper: 10, i.e. 11 steps a ramp).

    Returns
    -------
    ndarray, shape (n * (interpolation_points + 1) + 1, m)
        Starts at u = 0 and ends on the last knot.
    """
    samples = np.asarray(samples, dtype=np.float64)
    steps = interpolation_points + 1
    knots = np.vstack([np.zeros((1, samples.shape[1])), samples])
    frac = np.arange(1, steps + 1) / steps                       # (steps,)
    seg = knots[:-1, None, :] + (knots[1:] - knots[:-1])[:, None, :] * frac[None, :, None]
    return np.vstack([knots[:1], seg.reshape(-1, samples.shape[1])])


def step_inputs(samples: np.ndarray, hold_steps: int) -> np.ndarray:
    """Each sample held for ``hold_steps`` steps; shape ``(n * hold_steps, m)``."""
    return np.repeat(np.asarray(samples, dtype=np.float64), hold_steps, axis=0)


def _cut(unit_lengths: np.ndarray, first: int, segment_steps: int) -> list[tuple[int, int]]:
    """Group consecutive units (samples) into segments of about ``segment_steps`` steps.

    ``first`` steps (the settling phase) belong to the first segment. Returns segment
    lengths paired with the number of units each holds.
    """
    groups: list[tuple[int, int]] = []
    length, count = first, 0
    for n in unit_lengths:
        if segment_steps > 0 and count > 0 and length + n > segment_steps:
            groups.append((length, count))
            length, count = 0, 0
        length += int(n)
        count += 1
    groups.append((length, count))
    return groups


def design_run(upper: np.ndarray, *, ramps: int, steps: int, interpolation_points: int,
               hold_steps: int, settle_steps: int, seed: int, segment_steps: int = 0,
               optimize: bool = True, key: str = "sample") -> InputRun:
    """The input sequence of one data run: settle + ramps, then settle + steps.

    The two designs use seeds ``seed`` (ramps) and ``seed + 1`` (steps).

    Parameters
    ----------
    upper : ndarray, shape (m,)
        Maximum tension of every cable, mN.
    ramps, steps
        Number of LHS samples of each design (0 leaves a design out).
    interpolation_points
        Intermediate values between ramp knots.
    hold_steps
        Steps every step-design sample is held.
    settle_steps
        Zero-input steps before each design.
    seed
        Seed of the run.
    segment_steps
        Approximate segment length for parallel simulation; 0 keeps each design whole.
    optimize
        Space-filling optimisation of the LHS (see :func:`latin_hypercube`).
    key
        Config table named in error messages (the counts are ``<key>.<run>_ramps`` etc.).

    Returns
    -------
    InputRun
    """
    upper = np.asarray(upper, dtype=np.float64)
    for name, value, low in (("interpolation_points", interpolation_points, 0),
                             ("hold_steps", hold_steps, 1), ("settle_steps", settle_steps, 0),
                             ("segment_steps", segment_steps, 0), ("ramps", ramps, 0),
                             ("steps", steps, 0)):
        if int(value) != value or value < low:
            raise StageError(f"{key}.{name}", f"must be an integer >= {low}, got {value!r}")
    if ramps + steps == 0:
        raise StageError(key, "a run needs at least one ramp or step sample")
    m = upper.size
    parts: list[np.ndarray] = []
    bounds: list[tuple[int, int]] = []
    starts: list[int] = []
    offset = 0
    designs = []
    if ramps:
        s = latin_hypercube(ramps, upper, seed, optimize=optimize, key=key)
        # The leading u = 0 of a ramp design counts with the first ramp (one extra step).
        lengths = np.full(ramps, interpolation_points + 1)
        lengths[0] += 1
        designs.append((ramp_inputs(s, interpolation_points), lengths))
    if steps:
        s = latin_hypercube(steps, upper, seed + 1, optimize=optimize, key=key)
        designs.append((step_inputs(s, hold_steps), np.full(steps, hold_steps)))
    for inputs, lengths in designs:
        parts.append(np.zeros((settle_steps, m)))
        parts.append(inputs)
        for i, (length, _) in enumerate(_cut(lengths, settle_steps, segment_steps)):
            bounds.append((offset, offset + length))
            starts.append(START_REST if i == 0 else START_EQUILIBRIUM)
            offset += length
    u = np.vstack(parts)
    assert offset == u.shape[0]
    return InputRun(u=u, segment_bounds=np.asarray(bounds, dtype=np.int64),
                    segment_start=np.asarray(starts, dtype=np.int8))


def smooth_random_inputs(upper: np.ndarray, n_steps: int, dt: float, seed: int, *,
                         knot_time: float = 0.5, fraction: float = 0.6) -> np.ndarray:
    """A seeded random smooth input sequence (for validation, not used for building).

    Random knots every ``knot_time`` seconds in ``[0, fraction * upper]``, joined by a
    shape-preserving cubic (PCHIP), so the tensions stay inside the box.

    Returns
    -------
    ndarray, shape (n_steps, m)
        Tensions, mN; starts at 0.
    """
    from scipy.interpolate import PchipInterpolator

    upper = np.asarray(upper, dtype=np.float64)
    rng = np.random.default_rng(seed)
    duration = n_steps * dt
    n_knots = int(np.ceil(duration / knot_time)) + 2
    knots = rng.uniform(0.0, 1.0, size=(n_knots, upper.size)) * fraction * upper
    knots[0] = 0.0
    t_knots = np.arange(n_knots) * knot_time
    return PchipInterpolator(t_knots, knots, axis=0)(np.arange(n_steps) * dt)


# ----------------------------------------------------------------------------- the stage

TABLE = {
    "pod_ramps": Int(50, ge=1, unit="samples",
                     help="ramp samples of the POD input design (LHS)"),
    "pod_steps": Int(50, ge=0, unit="samples",
                     help="held-step samples of the POD input design (LHS)"),
    "tpwl_ramps": Int(500, ge=1, unit="samples",
                      help="ramp samples of the TPWL input design (LHS)"),
    "tpwl_steps": Int(500, ge=0, unit="samples",
                      help="held-step samples of the TPWL input design (LHS)"),
    "interpolation_points": Int(10, ge=1, unit="steps",
                                help="time steps of linear interpolation between two ramp "
                                     "samples, minus one"),
    "hold_steps": Int(50, ge=1, unit="steps", help="time steps each step sample is held"),
    "settle_steps": Int(50, ge=0, unit="steps",
                        help="zero-input settling steps before each design"),
    "pod_seed": Int(1234, ge=0, help="seed of the POD input design"),
    "tpwl_seed": Int(4321, ge=0, help="seed of the TPWL input design"),
    "segment_steps": Int(0, ge=0, unit="steps",
                         help="cut the input sequences into independent segments of about "
                              "this many steps for parallel simulation (0: no cut)"),
}
OUTPUTS = CONTRACTS["sample"]


def run(ctx: StageContext) -> None:
    """Write both runs' input sequences and segment bounds."""
    p = ctx.params["sample"]
    robot = ctx.config.robot
    upper = robot.input_upper             # cables (mN), then cavities (kPa)
    units = "/".join(dict.fromkeys(i.unit for i in robot.inputs))
    for name in RUNS:
        design = design_run(
            upper, ramps=p[f"{name}_ramps"], steps=p[f"{name}_steps"],
            interpolation_points=p["interpolation_points"], hold_steps=p["hold_steps"],
            settle_steps=p["settle_steps"], seed=p[f"{name}_seed"],
            segment_steps=p["segment_steps"], key="sample")
        ctx.write(f"{name}/u", design.u, units=units, compress=True)
        ctx.write(f"{name}/segment_bounds", design.segment_bounds, units="step")
        ctx.write(f"{name}/segment_start", design.segment_start, units="1")
        ctx.info[f"{name}_steps"] = design.n_steps
        ctx.info[f"{name}_segments"] = int(design.segment_bounds.shape[0])
    ctx.attrs["upper_bounds_mN"] = upper  # the name predates cavities: see input_units
    ctx.attrs["input_units"] = [i.unit for i in robot.inputs]
    ctx.attrs["dt"] = float(robot.dt)
    ctx.attrs["pod_seed"] = p["pod_seed"]
    ctx.attrs["tpwl_seed"] = p["tpwl_seed"]


def summary(art: Artifact) -> str:
    """One line for ``softrom status``."""
    i = art.manifest.get("info", {})
    return (f"POD run {i.get('pod_steps')} steps ({i.get('pod_segments')} segments), "
            f"TPWL run {i.get('tpwl_steps')} steps ({i.get('tpwl_segments')} segments)")


STAGE = Stage("sample", run, table=TABLE, outputs=OUTPUTS, uses=("robot",), summary=summary,
              description="seeded LHS input designs and segments")
