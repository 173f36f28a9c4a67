"""Artifact store: atomic publish, digests on read, verify, refs, gc."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from softrom.store import (
    ArtifactNotFound,
    CorruptArtifact,
    Store,
    StoreError,
    write_dataset,
)
from store_helpers import KEY_A, KEY_B, build_toy_store, publish


@pytest.fixture
def toy_store(tmp_path):
    store = Store(tmp_path / "store")
    build_toy_store(store)
    return store


def test_publish_then_open_reads_plain_hdf5(tmp_path):
    store = Store(tmp_path / "s")
    art = publish(store, "one", KEY_A, 2.5)
    assert art.path == tmp_path / "s" / "one" / KEY_A
    assert not list((tmp_path / "s" / "one").glob(".tmp-*"))
    opened = store.open("one", KEY_A)
    np.testing.assert_array_equal(opened.read("v"), [2.5, 2.5, 2.5])
    with opened.h5() as f:
        assert f.attrs["note"] == "hello" and f["v"].attrs["units"] == "mm"
    assert opened.datasets() == [{"name": "v", "file": "data.h5", "shape": [3],
                                  "dtype": "float64", "units": "mm",
                                  "description": "test values (3,)"}]
    assert opened.size == (art.path / "data.h5").stat().st_size


def test_unfinished_writer_is_invisible(tmp_path):
    store = Store(tmp_path / "s")
    writer = store.begin("one", KEY_A)
    writer.write("v", [1.0], units="1", description="x")
    assert not store.exists("one", KEY_A) and list(store.artifacts()) == []
    with pytest.raises(ArtifactNotFound):
        store.open("one", KEY_A)
    writer.abort()
    assert not writer.dir.exists()


def test_publishing_twice_is_refused(tmp_path):
    store = Store(tmp_path / "s")
    publish(store, "one", KEY_A, 1.0)
    with pytest.raises(StoreError, match="already exists"):
        publish(store, "one", KEY_A, 1.0)
    assert not list((tmp_path / "s" / "one").glob(".tmp-*"))


def test_datasets_need_units_and_description(tmp_path):
    with h5py.File(tmp_path / "f.h5", "w") as f:
        with pytest.raises(ValueError, match="units and description"):
            write_dataset(f, "x", [1.0], units="", description="x")


def test_corrupted_artifact_is_never_loaded_silently(toy_store):
    keys = toy_store.resolve("toy")
    path = toy_store.artifact_dir("side", keys["side"]) / "data.h5"
    data = bytearray(path.read_bytes())
    data[-20] ^= 0xFF  # same size, different bytes
    path.write_bytes(bytes(data))
    fresh = Store(toy_store.root)
    with pytest.raises(CorruptArtifact) as info:
        fresh.open("side", keys["side"])
    assert str(path) in str(info.value) and "corrupted" in str(info.value)
    # a stage reading it fails instead of using it
    with pytest.raises(CorruptArtifact):
        fresh.open("side", keys["side"]).read("z")


def test_verify_reports_corrupted_and_missing_files_by_path(toy_store):
    assert toy_store.verify() == []
    keys = toy_store.resolve("toy")
    corrupted = toy_store.artifact_dir("reduce", keys["reduce"]) / "data.h5"
    with open(corrupted, "ab") as f:
        f.write(b"\0")
    missing = toy_store.artifact_dir("segments", keys["segments"]) / "data.zarr" / "x" / "c" \
        / "1" / "0"
    missing.unlink()
    extra = toy_store.artifact_dir("final", keys["final"]) / "stray.txt"
    extra.write_text("?")
    problems = {(p.kind, p.path) for p in toy_store.verify()}
    assert problems == {("corrupted", corrupted), ("missing", missing), ("unexpected", extra)}


def test_unreadable_manifest_is_reported(toy_store):
    keys = toy_store.resolve("toy")
    manifest = toy_store.artifact_dir("final", keys["final"]) / "manifest.json"
    manifest.write_text("{ not json")
    problems = toy_store.verify()
    assert [(p.kind, p.path) for p in problems] == [("manifest", manifest)]
    with pytest.raises(CorruptArtifact, match="manifest.json"):
        Store(toy_store.root).open("final", keys["final"])


def test_resolve_by_ref_key_prefix_and_stage_key(toy_store):
    keys = toy_store.resolve("toy")
    assert set(keys) == {"source", "segments", "reduce", "side", "final"}
    # a key resolves to its artifact and, transitively, its inputs
    assert toy_store.resolve(keys["reduce"]) == {s: keys[s] for s in
                                                 ("reduce", "segments", "source")}
    assert toy_store.resolve(keys["final"][:10]) == keys
    assert toy_store.resolve(f"side/{keys['side']}") == {"side": keys["side"],
                                                        "source": keys["source"]}
    with pytest.raises(ArtifactNotFound, match="refs: toy"):
        toy_store.resolve("nonexistent")
    with pytest.raises(ArtifactNotFound, match="at least 6"):
        toy_store.resolve("abc")


def test_ref_cannot_point_at_missing_artifacts(tmp_path):
    store = Store(tmp_path / "s")
    with pytest.raises(ArtifactNotFound, match="no artifact one/"):
        store.write_ref("m", {"one": KEY_A})


def test_gc_dry_run_then_remove_unreachable(tmp_path):
    store = Store(tmp_path / "s")
    publish(store, "one", KEY_A, 1.0)
    publish(store, "two", KEY_B, 2.0, inputs={"one": KEY_A})
    orphan = publish(store, "one", "c" * 64, 3.0)
    store.write_ref("model", {"two": KEY_B})
    stale_tmp = store.begin("two", "d" * 64).dir  # a crashed writer's leftovers
    chunks = store.chunk_area("two", "d" * 64)
    chunks.save("part-0", {"x": np.arange(3)})

    planned = store.gc(dry_run=True)
    assert {p for p, _ in planned} == {orphan.path, stale_tmp, chunks.path}
    assert all(size > 0 for p, size in planned if p != stale_tmp)
    assert orphan.path.exists() and stale_tmp.exists() and chunks.path.exists()

    removed = store.gc()
    assert removed == planned
    assert not orphan.path.exists() and not stale_tmp.exists() and not chunks.path.exists()
    assert sorted(store.artifacts()) == [("one", KEY_A), ("two", KEY_B)]
    assert store.verify() == []


def test_chunk_area_publishes_atomically(tmp_path):
    area = Store(tmp_path / "s").chunk_area("sim", KEY_A)
    assert area.names() == []
    area.save("seg-1", {"q": np.eye(2), "t": np.array([0.0, 0.01])})
    (area.path / ".seg-2.123.tmp").write_bytes(b"partial")  # a crash mid-write
    assert area.names() == ["seg-1"] and not area.has("seg-2")
    np.testing.assert_array_equal(area.load("seg-1")["q"], np.eye(2))
    (area.path / "seg-3.npz").write_bytes(b"garbage")
    with pytest.raises(StoreError, match="seg-3.npz: unreadable chunk"):
        area.load("seg-3")
    with pytest.raises(ValueError, match="chunk name"):
        area.save("../escape", {"x": np.zeros(1)})


def test_artifact_without_manifest_is_reported_and_can_be_rebuilt(toy_store):
    keys = toy_store.resolve("toy")
    key = keys["side"]
    folder = toy_store.artifact_dir("side", key)
    manifest = folder / "manifest.json"
    manifest.unlink()
    assert [(p.kind, p.path) for p in toy_store.verify()] == [("missing", manifest)]
    assert not toy_store.exists("side", key) and toy_store.incomplete() == [folder]
    # the leftover directory blocks the atomic rename until clean_tmp removes it
    with pytest.raises(StoreError, match="already exists"):
        publish(toy_store, "side", key, 1.0)
    assert toy_store.clean_tmp("side", key) == [folder]
    publish(toy_store, "side", key, 1.0, inputs={"source": keys["source"]})
    assert toy_store.verify() == [] and manifest.is_file()


def test_verify_reports_an_artifact_a_ref_names_but_the_store_lacks(toy_store):
    import shutil

    keys = toy_store.resolve("toy")
    gone = toy_store.artifact_dir("reduce", keys["reduce"])
    shutil.rmtree(gone)
    problems = toy_store.verify()
    assert [(p.kind, p.path) for p in problems] == [("missing", gone)]
    assert "refs/toy.json" in problems[0].detail


def test_newer_manifest_schema_is_refused(tmp_path):
    import json

    store = Store(tmp_path / "s")
    art = publish(store, "one", KEY_A, 1.0)
    manifest = json.loads((art.path / "manifest.json").read_text())
    manifest["schema_version"] = 99
    (art.path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StoreError, match="schema version 99 is newer"):
        store.open("one", KEY_A)


def test_ambiguous_key_prefix_and_unreadable_ref(tmp_path):
    store = Store(tmp_path / "s")
    publish(store, "one", KEY_A, 1.0)
    publish(store, "two", "a" * 63 + "b", 2.0)
    with pytest.raises(ArtifactNotFound, match="ambiguous: one/aaaaaaaaaaaa, two/aaaaaaaaaaaa"):
        store.find("aaaaaa")
    assert store.find("two/aaaaaa") == ("two", "a" * 63 + "b")
    store.write_ref("m", {"one": KEY_A})
    ref = tmp_path / "s" / "refs" / "m.json"
    ref.write_text('{"stages": 3}')
    with pytest.raises(StoreError, match=r"m.json: unreadable ref"):
        store.resolve("m")
    assert [(p.kind, p.path) for p in store.verify()] == [("manifest", ref)]
