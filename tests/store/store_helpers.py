"""Helpers of the store tests: small artifacts written through the store API only."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import numpy as np
from softrom.store import Artifact, Store

KEY_A, KEY_B, KEY_C = "a" * 64, "b" * 64, "c" * 64

#: Stages of the toy store and their inputs::
#:
#:     source ──► segments ──► reduce ──► final
#:        └─────► side ───────────────────┘
TOY_INPUTS = {"source": (), "segments": ("source",), "reduce": ("segments",),
              "side": ("source",), "final": ("reduce", "side")}


def key_of(stage: str) -> str:
    """A fixed 64-hex-digit key for a toy stage."""
    return hashlib.sha256(stage.encode()).hexdigest()


def publish(store: Store, stage: str, key: str, value: float,
            inputs: Mapping[str, str] | None = None) -> Artifact:
    """Publish an artifact with one HDF5 dataset ``v`` (three times ``value``)."""
    writer = store.begin(stage, key)
    writer.write("v", np.full(3, value), units="mm", description="test values (3,)")
    writer.attrs["note"] = "hello"
    return writer.publish({"inputs": dict(inputs or {}), "parameters": {"value": value}})


def build_toy_store(store: Store) -> dict[str, str]:
    """Publish the toy stages (HDF5, and Zarr for ``segments``) and the ref ``toy``.

    ``segments`` holds a chunked Zarr array ``x`` (12, 2) in chunks of 4 rows, so its
    files include ``data.zarr/x/c/1/0``. Returns ``{stage: key}``.
    """
    keys = {stage: key_of(stage) for stage in TOY_INPUTS}
    u = np.arange(24.0).reshape(12, 2)
    for stage, deps in TOY_INPUTS.items():
        writer = store.begin(stage, keys[stage])
        if stage == "segments":
            arr = writer.create_zarr_array("x", u.shape, u.dtype, chunks=(4, 2), units="mm",
                                           description="toy trajectory (n, 2)")
            arr[...] = np.cumsum(u, axis=0)
        else:
            name = {"source": "u", "reduce": "y", "side": "z", "final": "w"}[stage]
            writer.write(name, u * len(stage), units="mm", description=f"toy {stage} (n, 2)")
        writer.publish({"inputs": {d: keys[d] for d in deps}, "parameters": {}})
    store.write_ref("toy", keys)
    return keys
