"""Bounded memory: snapshots read chunk by chunk, the streamed POD against numpy's SVD on a
real (tiny) build, and the compact lossless snapshot layout."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import softrom.pipeline
import zarr
from softrom.pipeline import graph as G
from softrom.pipeline.config import load_config
from softrom.stages import pod, simulate
from softrom.stages.snapshots import RowReader, project_run, rows, velocity_increments
from softrom.store import Store

TINY = Path(softrom.pipeline.__file__).parent / "configs" / "tiny.toml"


def _segments_group(lengths: list[int], chunk: int, n_dof: int = 5, seed: int = 0):
    """An in-memory group laid out like a simulate run: (states, v, step_from, dv)."""
    rng = np.random.default_rng(seed)
    lengths_a = np.asarray(lengths)
    n_states = int(np.sum(lengths_a + 1))
    step_from = np.arange(lengths_a.sum()) + np.repeat(np.arange(lengths_a.size), lengths_a)
    v = rng.standard_normal((n_states, n_dof)) * 10.0 ** rng.integers(-3, 3, (n_states, 1))
    z = zarr.open_group(zarr.storage.MemoryStore(), mode="w", zarr_format=3)
    z.create_array("pod/v", shape=v.shape, dtype="float64", chunks=(chunk, n_dof))[...] = v
    z.create_array("pod/step_from", shape=step_from.shape, dtype="int64")[...] = step_from
    offsets = np.concatenate([[0], np.cumsum(lengths_a + 1)])
    dv = np.vstack([np.diff(v[a:b], axis=0) for a, b in zip(offsets[:-1], offsets[1:],
                                                               strict=True)])
    return z, dv


@pytest.mark.parametrize("chunk", [1, 2, 3, 4, 6, 64])
def test_velocity_increments_are_the_segment_differences(chunk):
    # Segments of 5, 1, 7 and 3 steps: chunk edges fall inside segments, on their last
    # state and on their first state.
    z, dv = _segments_group([5, 1, 7, 3], chunk)
    blocks = list(velocity_increments(z, "pod"))
    assert all(b.shape[0] > 0 for b in blocks)
    assert max(b.shape[0] for b in blocks) <= chunk
    np.testing.assert_array_equal(np.vstack(blocks), dv)   # bit for bit


def test_velocity_increments_reject_an_inconsistent_run():
    z, _ = _segments_group([3, 2], 4)
    z["pod/step_from"][...] = np.array([0, 1, 2, 2, 3])
    with pytest.raises(ValueError, match="pod/step_from is not an increasing"):
        list(velocity_increments(z, "pod"))


# ------------------------------------------------------------ peak memory, chunk by chunk

N_DOF, N_SNAP, CHUNK = 1500, 8000, 100          # S: 96 MB in float64, a chunk 1.2 MB
CHUNK_BYTES = 8 * CHUNK * N_DOF


@pytest.fixture(scope="module")
def big_run(tmp_path_factory):
    """A (8000, 1500) chunked run on disk: a rank-12 signal plus small noise."""
    rng = np.random.default_rng(3)
    basis, _ = np.linalg.qr(rng.standard_normal((N_DOF, 12)))
    weights = np.geomspace(1e3, 1.0, 12)
    z = zarr.open_group(str(tmp_path_factory.mktemp("big") / "run.zarr"), mode="w",
                        zarr_format=3)
    v = z.create_array("pod/v", shape=(N_SNAP, N_DOF), dtype="float64", chunks=(CHUNK, N_DOF))
    q = z.create_array("pod/q", shape=(N_SNAP, N_DOF), dtype="float64", chunks=(CHUNK, N_DOF))
    for a in range(0, N_SNAP, CHUNK):
        coef = rng.standard_normal((CHUNK, 12)) * weights
        v[a:a + CHUNK] = coef @ basis.T + 1e-6 * rng.standard_normal((CHUNK, N_DOF))
        q[a:a + CHUNK] = 0.1 * v[a:a + CHUNK]
    return z, basis


def _traced_peak(func):
    tracemalloc.start()
    try:
        out = func()
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_streamed_pod_peak_memory_is_chunks_plus_sketches(big_run):
    z, basis = big_run

    def source():
        for block in rows(z["pod/v"]):
            yield block.T

    res, peak = _traced_peak(lambda: pod.pod_randomized(source, N_DOF, rank=12))
    # O(chunk) + O(n l) + O(3N l), l = 32 + 10: a read holds a few copies of a chunk (the
    # compressed bytes, the decoded buffer, the array), and the QRs copy their sketches.
    ell = 42
    bound = 8 * CHUNK_BYTES + 8 * (8 * N_SNAP * ell) + 8 * (8 * N_DOF * ell)
    assert bound < 0.4 * 8 * N_SNAP * N_DOF          # far below holding S
    assert peak < bound, f"peak {peak / 2**20:.1f} MiB"
    assert pod.principal_angles(basis, res.basis).max() < 1e-6


def test_projection_and_row_reads_stay_within_a_few_chunks(big_run):
    z, basis = big_run
    x, peak = _traced_peak(lambda: project_run(z, "pod", basis, np.zeros(N_DOF)))
    assert x.shape == (N_SNAP, 24)
    np.testing.assert_allclose(x[N_SNAP - 1, :12], basis.T @ z["pod/v"][N_SNAP - 1],
                               rtol=1e-12, atol=1e-12)
    assert peak < 8 * CHUNK_BYTES + 4 * x.nbytes, f"peak {peak / 2**20:.1f} MiB"
    reader = RowReader(z["pod/q"])
    picked = range(0, N_SNAP, 7)
    last, peak = _traced_peak(lambda: [reader[i] for i in picked][-1])
    np.testing.assert_array_equal(last, z["pod/q"][picked[-1]])
    assert peak < 8 * CHUNK_BYTES + len(picked) * 8 * N_DOF, f"peak {peak / 2**20:.1f} MiB"


# ------------------------------------------------------------ the tiny build's snapshots


def _tiny_config(tmp: Path, pod_extra: str = "") -> Path:
    """The built-in tiny config with more ``[pod]`` keys."""
    text = TINY.read_text()
    assert "[pod]\ntolerance = 1e-3\n" in text
    path = tmp / "tiny.toml"
    path.write_text(text.replace("[pod]\ntolerance = 1e-3\n",
                                 f"[pod]\ntolerance = 1e-3\n{pod_extra}\n"))
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny config's simulate and pod artifacts, default (streamed) and dense SVD."""
    store = Store(tmp_path_factory.mktemp("tiny") / "store")
    keys = {}
    for svd in ("auto", "dense"):
        path = _tiny_config(tmp_path_factory.mktemp(svd), f'svd = "{svd}"')
        for result in G.run(load_config(path), store, ["pod"], write_ref=False):
            keys[result.stage if result.stage != "pod" else f"pod-{svd}"] = result.key
    return store, keys


def _numpy_pod(S: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray, int]:
    U, s, _ = np.linalg.svd(S, full_matrices=False)
    total = np.sum(s**2)
    discarded = (total - np.concatenate([[0.0], np.cumsum(s**2)[:-1]])) / total
    return U, s, int(np.flatnonzero(discarded <= tolerance)[0])


@pytest.mark.parametrize(("kind", "tolerance"), [("velocity_increment", 1e-3),
                                                 ("velocity_increment", 5e-5),
                                                 ("position", 1e-3), ("velocity", 1e-4)])
def test_streamed_pod_matches_numpy_svd_on_real_snapshots(tiny, kind, tolerance):
    store, keys = tiny
    z = store.open("simulate", keys["simulate"]).zarr()
    q_ref = np.asarray(z["q_equilibrium"][...])
    source, n = pod.pod_snapshots(z, kind, q_ref)
    S = np.hstack(list(source()))
    assert S.shape == (q_ref.size, n)
    U, s, r = _numpy_pod(S, tolerance)
    res = pod.pod_randomized(source, q_ref.size, tolerance=tolerance)
    assert res.rank == r
    # The retained singular values to round-off, and the subspace: the largest principal
    # angle to numpy's leading r singular vectors (the modes' own gaps are 1.1-2.7 here).
    np.testing.assert_allclose(res.singular_values[:r], s[:r], rtol=1e-12)
    assert pod.principal_angles(U[:, :r], res.basis).max() < 1e-7
    np.testing.assert_allclose(res.energy_discarded[:r + 1],
                               (np.sum(s**2) - np.concatenate([[0], np.cumsum(s[:r]**2)]))
                               / np.sum(s**2), rtol=1e-10)


def test_pod_stage_streams_and_matches_the_dense_reference(tiny):
    store, keys = tiny
    with store.open("pod", keys["pod-auto"]).h5() as f:
        U, svd, s = f["basis"][()], f.attrs["svd"], f["singular_values"][()]
    with store.open("pod", keys["pod-dense"]).h5() as f:
        U_d, svd_d, s_d = f["basis"][()], f.attrs["svd"], f["singular_values"][()]
    assert (svd, svd_d) == ("randomized", "dense")
    assert U.shape == U_d.shape
    # Same basis up to round-off, column signs included (both are sign-fixed).
    np.testing.assert_allclose(U, U_d, atol=1e-9)
    np.testing.assert_allclose(s[:U.shape[1]], s_d[:U.shape[1]], rtol=1e-12)


def test_snapshots_are_stored_compressed_without_loss(tiny):
    store, keys = tiny
    art = store.open("simulate", keys["simulate"])
    z = art.zarr()
    assert "dv" not in z["pod"] and "dv" not in z["tpwl"]
    for run in ("pod", "tpwl"):
        for name in ("q", "v"):
            arr = z[f"{run}/{name}"]
            assert [type(c).__name__ for c in arr.metadata.codecs] == [
                "TransposeCodec", "BytesCodec", "BloscCodec"]
    stored = sum(info["size"] for rel, info in art.files.items()
                 if rel.startswith(("data.zarr/pod/q/", "data.zarr/pod/v/")))
    raw = 2 * 8 * int(np.prod(z["pod/q"].shape))
    assert stored < 0.9 * raw
    # The codecs are exact: a round trip of the stored values through a fresh array.
    q = np.asarray(z["pod/q"][...])
    copy = zarr.create_array(zarr.storage.MemoryStore(), shape=q.shape, dtype="float64",
                             chunks=z["pod/q"].chunks, **simulate.snapshot_codecs())
    copy[...] = q
    np.testing.assert_array_equal(copy[...], q)
