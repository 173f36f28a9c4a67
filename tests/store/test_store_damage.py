"""Size and mtime in manifests, the quick check, quarantine of damaged artifacts, writable()."""

from __future__ import annotations

import errno
import json
import os
import re
from pathlib import Path

import pytest
import softrom.store.maintenance
import softrom.store.manifests
import softrom.store.writers
from softrom.store import ArtifactNotFound, FileProblem, Store, sha256_file
from store_helpers import KEY_A, KEY_B, KEY_C, build_toy_store, publish


def _flip_middle_byte(path: Path) -> None:
    """Flip one byte in the middle of ``path`` in place (same size) and move its mtime on.

    The mtime is set explicitly, one second later than before: a writer always changes it,
    but two writes within one timestamp tick of a coarse clock could share it.
    """
    before = path.stat()
    with open(path, "r+b") as f:
        f.seek(before.st_size // 2)
        byte = f.read(1)
        f.seek(before.st_size // 2)
        f.write(bytes([byte[0] ^ 0xFF]))
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns + 1_000_000_000))
    assert path.stat().st_size == before.st_size


@pytest.fixture
def toy(tmp_path: Path) -> tuple[Store, dict[str, str]]:
    store = Store(tmp_path / "store")
    return store, build_toy_store(store)


@pytest.fixture
def hash_calls(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """Every path the store hashes from now on (checking files, publishing them)."""
    calls: list[Path] = []
    real = softrom.store.manifests.sha256_file

    def counting(path: Path, block: int = 1 << 20) -> str:
        calls.append(Path(path))
        return real(path, block)

    monkeypatch.setattr(softrom.store.manifests, "sha256_file", counting)
    monkeypatch.setattr(softrom.store.writers, "sha256_file", counting)
    return calls


def test_manifest_records_digest_size_and_mtime_of_every_file(toy):
    store, keys = toy
    for stage, key in keys.items():
        folder = store.artifact_dir(stage, key)
        on_disk = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                         if p.is_file() and p.name != "manifest.json")
        files = store.manifest(stage, key)["files"]
        assert sorted(files) == on_disk and len(on_disk) >= 1
        for rel, info in files.items():
            st = os.stat(folder / rel)  # after the rename into place
            assert info == {"sha256": sha256_file(folder / rel), "size": st.st_size,
                            "mtime_ns": st.st_mtime_ns}
    assert len(store.manifest("segments", keys["segments"])["files"]) > 3  # zarr chunks too


def test_publish_returns_the_manifest_written_to_disk(tmp_path):
    store = Store(tmp_path / "s")
    art = publish(store, "one", KEY_A, 1.0)
    on_disk = json.loads((art.path / "manifest.json").read_text())
    assert on_disk == art.manifest
    st = (art.path / "data.h5").stat()
    assert art.files["data.h5"]["mtime_ns"] == st.st_mtime_ns > 0


def test_check_is_empty_and_hashes_nothing_for_an_intact_artifact(toy, hash_calls):
    store, keys = toy
    for stage, key in keys.items():
        assert store.check(stage, key) == []
    assert hash_calls == []


def test_check_rehashes_only_files_whose_mtime_changed(toy, hash_calls):
    store, keys = toy
    path = store.artifact_dir("reduce", keys["reduce"]) / "data.h5"
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))  # touched, same bytes
    assert store.check("reduce", keys["reduce"]) == []
    assert hash_calls == [path]


def test_check_finds_a_flipped_byte_and_names_file_stage_and_key(toy):
    store, keys = toy
    path = store.artifact_dir("side", keys["side"]) / "data.h5"
    _flip_middle_byte(path)
    problems = store.check("side", keys["side"])
    assert [(p.path, p.kind, p.stage, p.key) for p in problems] == [
        (path, "corrupted", "side", keys["side"])]
    assert "sha256" in problems[0].detail
    assert store.check("source", keys["source"]) == []
    assert [(p.path, p.stage, p.key) for p in store.verify()] == [
        (path, "side", keys["side"])]


def test_check_misses_a_change_with_restored_mtime_that_verify_catches(toy, hash_calls):
    store, keys = toy
    path = store.artifact_dir("final", keys["final"]) / "data.h5"
    before = path.stat()
    _flip_middle_byte(path)
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))  # mtime restored
    assert store.check("final", keys["final"]) == []
    assert hash_calls == []
    problems = store.verify([("final", keys["final"])])
    assert [(p.path, p.kind, p.stage, p.key) for p in problems] == [
        (path, "corrupted", "final", keys["final"])]


def test_check_hashes_files_of_old_manifests_without_mtime(toy, hash_calls):
    store, keys = toy
    folder = store.artifact_dir("segments", keys["segments"])
    manifest = json.loads((folder / "manifest.json").read_text())
    for info in manifest["files"].values():
        del info["mtime_ns"]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    assert store.check("segments", keys["segments"]) == []
    assert sorted(hash_calls) == sorted(folder / rel for rel in manifest["files"])
    assert Store(store.root).open("segments", keys["segments"]).zarr()["x"].shape == (12, 2)
    chunk = folder / "data.zarr" / "x" / "c" / "1" / "0"
    _flip_middle_byte(chunk)
    assert [(p.path, p.kind) for p in store.check("segments", keys["segments"])] == [
        (chunk, "corrupted")]


def test_check_reports_missing_unexpected_files_and_bad_manifests(toy):
    store, keys = toy
    seg = store.artifact_dir("segments", keys["segments"])
    missing = seg / "data.zarr" / "x" / "c" / "2" / "0"
    missing.unlink()
    extra = seg / "stray.txt"
    extra.write_text("?")
    grown = store.artifact_dir("reduce", keys["reduce"]) / "data.h5"
    with open(grown, "ab") as f:
        f.write(b"\0")
    assert {(p.path, p.kind, p.stage, p.key) for p in store.check("segments", keys["segments"])} \
        == {(missing, "missing", "segments", keys["segments"]),
            (extra, "unexpected", "segments", keys["segments"])}
    [problem] = store.check("reduce", keys["reduce"])
    assert (problem.path, problem.kind) == (grown, "corrupted") and "size" in problem.detail

    manifest = store.artifact_dir("final", keys["final"]) / "manifest.json"
    manifest.write_text("{ not json")
    [problem] = store.check("final", keys["final"])
    assert (problem.path, problem.kind, problem.stage, problem.key) == (
        manifest, "manifest", "final", keys["final"])
    manifest.unlink()
    [problem] = store.check("final", keys["final"])
    assert (problem.path, problem.kind, problem.key) == (manifest, "missing", keys["final"])
    with pytest.raises(ArtifactNotFound):
        store.check("final", KEY_A)


def test_problems_name_their_artifact_and_damaged_groups_them(toy):
    store, keys = toy
    seg = store.artifact_dir("segments", keys["segments"])
    (seg / "data.zarr" / "x" / "c" / "0" / "0").unlink()
    (seg / "data.zarr" / "x" / "c" / "1" / "0").unlink()
    _flip_middle_byte(store.artifact_dir("reduce", keys["reduce"]) / "data.h5")
    store.write_ref("other", {"side": keys["side"]})
    (store.root / "refs" / "broken.json").write_text("{")
    problems = store.verify()
    assert {(p.stage, p.key) for p in problems} == {
        ("reduce", keys["reduce"]), ("segments", keys["segments"]), (None, None)}
    assert Store.damaged(problems) == [("reduce", keys["reduce"]),
                                       ("segments", keys["segments"])]
    assert store.damaged([]) == []
    # positional construction keeps working; the artifact fields are optional
    bare = FileProblem(Path("x"), "missing", "gone")
    assert (bare.stage, bare.key) == (None, None) and Store.damaged([bare]) == []


def test_quarantine_moves_the_artifact_aside_and_gc_removes_it(tmp_path, monkeypatch):
    store = Store(tmp_path / "s")
    keep_one = publish(store, "one", KEY_A, 1.0)
    keep_two = publish(store, "two", KEY_B, 2.0, inputs={"one": KEY_A})
    bad = publish(store, "three", KEY_C, 3.0)
    store.write_ref("m", {"two": KEY_B, "three": KEY_C})
    content = (bad.path / "data.h5").read_bytes()
    store.open("three", KEY_C)

    with store.key_lock("three", KEY_C):
        moved = store.quarantine("three", KEY_C)
    assert moved.parent == store.root / ".damaged" / "three"
    assert re.fullmatch(rf"{KEY_C}-\d{{8}}T\d{{6}}Z", moved.name)
    assert (moved / "data.h5").read_bytes() == content and (moved / "manifest.json").is_file()
    assert not bad.path.exists() and not store.exists("three", KEY_C)
    assert sorted(store.artifacts()) == [("one", KEY_A), ("two", KEY_B)]
    assert store.incomplete() == []
    with pytest.raises(ArtifactNotFound):
        store.open("three", KEY_C)
    # the ref now names an artifact the store lacks: reported, but no damaged artifact
    problems = store.verify()
    assert [(p.kind, p.path, p.stage) for p in problems] == [("missing", bad.path, None)]
    assert store.damaged(problems) == []

    # rebuilt and damaged again within the same second: the name gets a suffix
    monkeypatch.setattr(softrom.store.maintenance, "_utc_stamp", lambda: "20261215T203011Z")
    publish(store, "three", KEY_C, 3.0)
    first = store.quarantine("three", KEY_C)
    publish(store, "three", KEY_C, 3.0)
    second = store.quarantine("three", KEY_C)
    assert first.name == f"{KEY_C}-20261215T203011Z"
    assert second.name == f"{KEY_C}-20261215T203011Z-1"

    planned = store.gc(dry_run=True)
    assert [p for p, _ in planned] == sorted([moved, first, second])
    assert [size for _, size in planned] == [
        sum(f.stat().st_size for f in d.rglob("*") if f.is_file()) for d, _ in planned]
    assert all(size > len(content) for _, size in planned)  # data file and manifest
    assert moved.exists() and first.exists() and second.exists()
    assert store.gc() == planned
    assert not (store.root / ".damaged").exists()
    assert keep_one.path.is_dir() and keep_two.path.is_dir()
    assert store.gc(dry_run=True) == []

    with pytest.raises(ArtifactNotFound, match="no artifact three/"):
        store.quarantine("three", KEY_C)
    with pytest.raises(ValueError, match="bad artifact name"):
        store.quarantine("..", KEY_C)


def test_writable_probes_for_real_and_creates_nothing(tmp_path):
    assert Store(tmp_path).writable() is True
    assert list(tmp_path.iterdir()) == []
    future = tmp_path / "not" / "yet" / "store"
    assert Store(future).writable() is True
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("")
    assert Store(tmp_path / "file" / "store").writable() is False


def test_reading_a_missing_store_creates_nothing(tmp_path):
    store = Store(tmp_path / "none")
    with store.reading():
        assert store.refs() == [] and list(store.artifacts()) == []
    assert store.gc(dry_run=True) == [] and store.verify() == []
    assert list(tmp_path.iterdir()) == []


def test_gc_dry_run_takes_the_shared_lock(tmp_path):
    store = Store(tmp_path / "s")
    orphan = publish(store, "one", KEY_A, 1.0)
    def blocked(message: str) -> None:
        raise AssertionError(message)

    with store.shared_lock():  # a run in progress does not block the dry run
        assert [p for p, _ in store.gc(dry_run=True, on_wait=blocked)] == [orphan.path]
    assert orphan.path.is_dir()


def test_shared_lock_without_permission_to_write(tmp_path, monkeypatch):
    """EACCES on creating the lock file: lock an existing one read-only, else none."""
    store = Store(tmp_path / "s")
    publish(store, "one", KEY_A, 1.0)
    real_open = os.open

    def refusing(path, flags, *args, **kwargs):
        if flags & (os.O_CREAT | os.O_WRONLY | os.O_RDWR):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_open(path, flags, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(os, "open", refusing)
        with store.shared_lock() as lock, store.reading() as reader:
            assert lock.fd is None and reader.fd is None
        with pytest.raises(PermissionError):
            store.exclusive_lock().__enter__()
    assert not (store.root / ".lock").exists()

    with store.shared_lock():
        pass  # creates the lock file
    with monkeypatch.context() as m:
        m.setattr(os, "open", refusing)
        with store.reading() as reader:
            assert reader.fd is not None
            assert os.fstat(reader.fd).st_ino == (store.root / ".lock").stat().st_ino
