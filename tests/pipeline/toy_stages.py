"""Toy stages that exercise the pipeline machinery (no FEM).

Used in-process by the tests and, through ``toy_cli`` (``python -m toy_cli`` with this
folder on PYTHONPATH: the ``softrom`` CLI on this graph), by subprocesses. Graph::

    source ──► segments ──► reduce ──► final
       └─────► side ───────────────────┘

``segments`` is chunked (one chunk per segment, resumable). Environment knobs for the
crash and concurrency tests: ``TOY_CHUNK_SLEEP`` (seconds per chunk), ``TOY_LOG`` (a file
each computed chunk appends its name to), ``TOY_FAIL_AT`` (a chunk name that raises).
"""

from __future__ import annotations

import os
import time

import numpy as np
from softrom.core.artifacts import ArtifactContract, Dataset
from softrom.core.schema import Float, Int
from softrom.stages.base import Stage


def _outputs(stage, name, shape, units, description, file="data.h5", attrs=()):
    return ArtifactContract(stage, (Dataset(name, shape, units, description),), attrs, file)


def run_source(ctx):
    s = ctx.params["source"]
    rng = np.random.default_rng(s["seed"])
    u = rng.uniform(0.0, 6000.0, size=(s["n"], 2))
    ctx.write("u", u, units="mN")
    ctx.attrs["seed"] = s["seed"]
    ctx.info["n"] = int(u.shape[0])


def segment(task):
    """One chunk of the toy simulation: a cumulative sum of its slice (module level)."""
    name, values = task
    delay = float(os.environ.get("TOY_CHUNK_SLEEP", "0"))
    if delay:
        time.sleep(delay)
    if os.environ.get("TOY_FAIL_AT") == name:
        raise RuntimeError(f"toy failure in {name}")
    log = os.environ.get("TOY_LOG")
    if log:
        with open(log, "a") as f:
            f.write(name + "\n")
    return {"x": np.cumsum(values, axis=0)}


def run_segments(ctx):
    u = ctx.inputs["source"].read("u")
    step = ctx.params["segments"]["chunk_steps"]
    starts = range(0, len(u), step)
    names = [f"segment-{i:04d}" for i in range(len(starts))]
    tasks = [(n, u[a:a + step]) for n, a in zip(names, starts, strict=True)]
    parts = {}
    ctx.info["computed"] = ctx.map_chunks(segment, tasks, names,
                                          lambda i, arrays: parts.__setitem__(i, arrays))
    x = np.concatenate([parts[i]["x"] for i in range(len(tasks))])
    arr = ctx.create_zarr_array("x", x.shape, x.dtype, chunks=(max(step, 1), 2), units="mm")
    arr[...] = x


def run_reduce(ctx):
    x = ctx.inputs["segments"].zarr()["x"][...]
    ctx.write("y", x * ctx.params["reduce"]["scale"], units="mm")


def run_side(ctx):
    u = ctx.inputs["source"].read("u")
    ctx.write("z", u.sum(axis=1) + ctx.params["side"]["offset"], units="mN")


def run_final(ctx):
    y = ctx.inputs["reduce"].read("y")
    z = ctx.inputs["side"].read("z")
    ctx.write("w", y[:, 0] * ctx.params["final"]["weight"] + z, units="1")


def run_noisy(ctx):
    ctx.write("t", np.array([time.time_ns()]), units="ns")


STAGES = [
    Stage("source", run_source, table={"n": Int(20, ge=1, help="samples"),
                                       "seed": Int(1234, ge=0, help="seed")},
          outputs=_outputs("source", "u", ("n", 2), "mN", "toy input samples (n, 2)")),
    Stage("segments", run_segments, inputs=("source",),
          table={"chunk_steps": Int(500, ge=1, unit="samples", help="samples per chunk")},
          outputs=_outputs("segments", "x", ("n", 2), "mm", "toy trajectory (n, 2)",
                           file="data.zarr")),
    Stage("reduce", run_reduce, inputs=("segments",),
          table={"scale": Float(5e-5, gt=0, help="factor")},
          outputs=_outputs("reduce", "y", ("n", 2), "mm", "toy reduced trajectory (n, 2)")),
    Stage("side", run_side, inputs=("source",),
          table={"offset": Float(200.0, help="offset", unit="mN")},
          outputs=_outputs("side", "z", ("n",), "mN", "toy side branch (n,)")),
    Stage("final", run_final, inputs=("reduce", "side"),
          table={"weight": Float(100.0, ge=0, help="weight")},
          outputs=_outputs("final", "w", ("n",), "1", "toy final (n,)")),
]

#: The toy graph plus a stage that is not reproducible (for ``verify --rerun``).
NOISY = [*STAGES, Stage("noisy", run_noisy, inputs=("source",),
                        outputs=_outputs("noisy", "t", (1,), "ns", "wall clock (1,)"))]
