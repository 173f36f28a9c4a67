"""A store on a read-only mount: everything that only reads works and creates nothing."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from readonly import run_read_only
from softrom.store import Store
from store_helpers import KEY_A, KEY_C, build_toy_store, publish

#: Run with the store mounted read-only; prints what it saw as JSON.
READER = """
import fcntl, json, os
from pathlib import Path
from softrom.store import CorruptArtifact, Store

root = Path({root!r})
store = Store(root)
out = {{"writable": store.writable(),
        "writable_new": Store(root / "not" / "yet").writable()}}

def problems(found):
    return [[str(p.path), p.kind, p.stage, p.key] for p in found]

with store.reading() as reader:
    out["reading_locked"] = reader is not None and reader.fd is not None
    keys = store.resolve("toy")
    out["keys"] = keys
    out["u"] = store.open("source", keys["source"]).read("u")[:2].tolist()
    out["x"] = store.open("segments", keys["segments"]).zarr()["x"].shape
    try:
        store.open("side", keys["side"])
        out["side"] = "opened"
    except CorruptArtifact as exc:
        out["side"] = problems(exc.problems)
    out["verify"] = problems(store.verify())
    out["check"] = {{s: problems(store.check(s, k)) for s, k in keys.items()}}
    out["refs"] = store.refs()
    out["ref"] = store.read_ref("toy")["stages"]
    out["final_files"] = sorted(store.manifest("final", keys["final"])["files"])

with store.shared_lock() as lock:
    out["shared_locked"] = lock.fd is not None
    if lock.fd is not None:
        other = os.open(root / ".lock", os.O_RDONLY)
        try:
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
            out["exclusive_blocked"] = False
        except BlockingIOError:
            out["exclusive_blocked"] = True
        finally:
            os.close(other)
    out["gc_locked"] = [[str(p), n] for p, n in store.gc(dry_run=True)]
out["gc"] = [[str(p), n] for p, n in store.gc(dry_run=True)]
print(json.dumps(out))
"""


def _tree(root: Path) -> list[tuple[str, int, int]]:
    return sorted((p.relative_to(root).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in root.rglob("*"))


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


@pytest.mark.parametrize("lock_file", [True, False], ids=["lock-file", "no-lock-file"])
def test_read_only_store_can_be_read_verified_and_listed_for_gc(tmp_path, lock_file):
    root = tmp_path / "store"
    store = Store(root)
    keys = build_toy_store(store)
    orphan = publish(store, "one", KEY_C, 3.0)
    publish(store, "one", KEY_A, 1.0)
    quarantined = store.quarantine("one", KEY_A)
    damaged = store.artifact_dir("side", keys["side"]) / "data.h5"
    data = bytearray(damaged.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    st = damaged.stat()
    os.utime(damaged, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    if lock_file:
        with store.shared_lock():
            pass
    assert (root / ".lock").exists() is lock_file
    before = _tree(root)

    result = run_read_only(root, READER.format(root=str(root)))
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)

    assert out["writable"] is False and out["writable_new"] is False
    assert out["keys"] == keys
    assert out["u"] == [[0.0, 6.0], [12.0, 18.0]] and out["x"] == [12, 2]
    side = [str(damaged), "corrupted", "side", keys["side"]]
    assert out["side"] == [side] and out["verify"] == [side]
    assert out["check"] == {s: ([side] if s == "side" else []) for s in keys}
    assert out["refs"] == ["toy"] and out["ref"] == keys
    assert out["final_files"] == ["data.h5"]
    # an existing lock file is locked read-only (and excludes gc); without one, no lock
    assert out["reading_locked"] is lock_file and out["shared_locked"] is lock_file
    assert out.get("exclusive_blocked") is (True if lock_file else None)
    expected = [[str(orphan.path), _size(orphan.path)],
                [str(quarantined), _size(quarantined)]]
    assert out["gc"] == expected and out["gc_locked"] == expected
    assert _tree(root) == before


def test_read_only_mount_is_really_read_only(tmp_path):
    """The helper itself: writes fail with EROFS inside, the store stays writable outside."""
    code = ("import errno, pathlib\n"
            f"p = pathlib.Path({str(tmp_path)!r}) / 'new'\n"
            "try:\n    p.write_text('x')\nexcept OSError as exc:\n"
            "    print(errno.errorcode[exc.errno])\n")
    result = run_read_only(tmp_path, code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "EROFS"
    assert list(tmp_path.iterdir()) == []
    assert Store(tmp_path).writable() is True
