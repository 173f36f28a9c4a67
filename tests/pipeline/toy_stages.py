"""Toy stages that exercise the pipeline machinery (no FEM).

Used in-process by the tests and, through ``SOFTROM_STAGES=toy_stages:STAGES`` (with this
folder on PYTHONPATH), by ``softrom`` subprocesses. Graph::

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
from softrom.pipeline.graph import Stage


def run_source(ctx):
    s = ctx.params["sample"]
    rng = np.random.default_rng(s["pod_seed"])
    u = rng.uniform(0.0, 6000.0, size=(s["pod_ramps"], 2))
    ctx.write("u", u, units="mN", description="toy input samples (n, 2)")
    ctx.attrs["seed"] = s["pod_seed"]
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
    step = ctx.params["simulate"]["chunk_steps"]
    starts = range(0, len(u), step)
    names = [f"segment-{i:04d}" for i in range(len(starts))]
    tasks = [(n, u[a:a + step]) for n, a in zip(names, starts, strict=True)]
    parts = ctx.map_chunks(segment, tasks, names)
    x = np.concatenate([p["x"] for p in parts])
    arr = ctx.create_zarr_array("x", x.shape, x.dtype, chunks=(max(step, 1), 2), units="mm",
                                description="toy trajectory (n, 2)")
    arr[...] = x


def run_reduce(ctx):
    x = ctx.inputs["segments"].zarr()["x"][...]
    ctx.write("y", x * ctx.params["pod"]["tolerance"], units="mm",
              description="toy reduced trajectory (n, 2)")


def run_side(ctx):
    u = ctx.inputs["source"].read("u")
    ctx.write("z", u.sum(axis=1) + ctx.params["tpwl"]["threshold"], units="mN",
              description="toy side branch (n,)")


def run_final(ctx):
    y = ctx.inputs["reduce"].read("y")
    z = ctx.inputs["side"].read("z")
    ctx.write("w", y[:, 0] * ctx.params["lqr"]["q_weight"] + z, units="1",
              description="toy final (n,)")


def run_noisy(ctx):
    ctx.write("t", np.array([time.time_ns()]), units="ns", description="wall clock (1,)")


STAGES = [
    Stage("source", run_source, params=("sample",), version="1"),
    Stage("segments", run_segments, inputs=("source",), params=("simulate",), version="1"),
    Stage("reduce", run_reduce, inputs=("segments",), params=("pod",), version="1"),
    Stage("side", run_side, inputs=("source",), params=("tpwl",), version="1"),
    Stage("final", run_final, inputs=("reduce", "side"), params=("lqr",), version="1"),
]

#: The toy graph plus a stage that is not reproducible (for ``verify --rerun``).
NOISY = [*STAGES, Stage("noisy", run_noisy, inputs=("source",), params=(), version="1")]
