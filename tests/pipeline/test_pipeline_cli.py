"""The softrom CLI on toy stages, in subprocesses: commands, crashes and concurrent runs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pipeline_testutil import softrom, softrom_popen, statuses
from softrom.store import Store

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "store"))
from readonly import run_read_only  # noqa: E402

ALL = {"source", "segments", "reduce", "side", "final"}


def test_run_status_show_verify_gc(tmp_path, toy_config_path, toy_env):
    store = tmp_path / "store"
    common = ["--config", str(toy_config_path), "--store", str(store)]

    out = softrom("status", *common, env=toy_env)
    assert out.returncode == 0, out.stderr
    assert {line.split()[0]: line.split()[1] for line in out.stdout.splitlines()[1:]} == \
        dict.fromkeys(ALL, "missing")

    out = softrom("run", *common, env=toy_env)
    assert out.returncode == 0, out.stderr
    assert statuses(out.stdout) == dict.fromkeys(ALL, "ran")
    assert softrom("run", *common, env=toy_env).stdout.count("cached") == len(ALL)

    status = json.loads(softrom("status", *common, "--json", env=toy_env).stdout)
    keys = Store(store).resolve("toy")
    assert {r["stage"]: (r["state"], r["key"]) for r in status["stages"]} == \
        {s: ("up to date", keys[s]) for s in ALL}
    assert all(r["size"] > 0 for r in status["stages"])

    # a changed parameter makes the affected stages stale, the others stay up to date
    toy_config_path.write_text(toy_config_path.read_text() + "[side]\noffset = 3\n")
    status = json.loads(softrom("status", *common, "--json", env=toy_env).stdout)
    assert {r["stage"]: r["state"] for r in status["stages"]} == {
        "source": "up to date", "segments": "up to date", "reduce": "up to date",
        "side": "stale", "final": "stale"}
    rows = {r["stage"]: r for r in status["stages"]}
    assert rows["side"]["why"] == ["side.offset: 200.0 → 3.0"]
    assert rows["side"]["previous"] == keys["side"]
    out = softrom("status", *common, "--why", env=toy_env)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    side = next(i for i, line in enumerate(lines) if line.startswith("side "))
    assert lines[side].split()[1] == "stale" and f"was {keys['side'][:12]}" in lines[side]
    assert lines[side + 1].strip() == "side.offset: 200.0 → 3.0"
    assert lines[side + 2].startswith("final ")  # one reason, then the next stage

    out = softrom("show", "toy", "--store", str(store), env=toy_env)
    assert out.returncode == 0 and keys["final"][:12] in out.stdout
    out = softrom("show", keys["source"][:8], "--store", str(store), env=toy_env)
    assert out.returncode == 0, out.stderr
    assert "data.h5:u" in out.stdout and "[mN]" in out.stdout and "toy input" in out.stdout
    shown = json.loads(softrom("show", keys["side"], "--store", str(store), "--json",
                               env=toy_env).stdout)
    assert shown["manifest"]["inputs"] == {"source": keys["source"]}
    assert softrom("show", "nothing-here", "--store", str(store), env=toy_env).returncode == 1

    out = softrom("verify", "--store", str(store), env=toy_env)
    assert out.returncode == 0 and "verified 5 artifacts: no problems" in out.stdout

    # re-run with the new threshold: two artifacts become unreachable from the ref
    assert statuses(softrom("run", *common, env=toy_env).stdout) == {
        "source": "cached", "segments": "cached", "reduce": "cached", "side": "ran",
        "final": "ran"}
    out = softrom("gc", "--dry-run", "--store", str(store), "--json", env=toy_env)
    planned = json.loads(out.stdout)
    assert {p["path"] for p in planned["removed"]} == {
        str(store / "side" / keys["side"]), str(store / "final" / keys["final"])}
    assert (store / "side" / keys["side"]).exists()
    out = softrom("gc", "--store", str(store), env=toy_env)
    assert out.returncode == 0 and "removed 2 entries" in out.stdout
    assert not (store / "side" / keys["side"]).exists()
    assert softrom("verify", "--store", str(store), env=toy_env).returncode == 0


def test_a_config_never_built_is_missing_beside_another_configs_artifacts(
        tmp_path, toy_config_path, toy_env):
    store = tmp_path / "store"
    assert softrom("run", "--config", str(toy_config_path), "--store", str(store),
                   env=toy_env).returncode == 0
    other = tmp_path / "other.toml"
    other.write_text(toy_config_path.read_text().replace("n = 23", "n = 24")
                     .replace('name = "toy"', 'name = "other"'))
    out = softrom("status", "--config", str(other), "--store", str(store), env=toy_env)
    assert out.returncode == 0, out.stderr
    assert {line.split()[0]: line.split()[1] for line in out.stdout.splitlines()[1:]} == \
        dict.fromkeys(ALL, "missing")


def test_usage_errors_exit_2(tmp_path, toy_config_path, toy_env):
    common = ["--config", str(toy_config_path), "--store", str(tmp_path / "s")]
    out = softrom("run", "nope", *common, env=toy_env)
    assert out.returncode == 2 and "unknown stage 'nope'" in out.stderr
    assert "Traceback" not in out.stderr
    out = softrom("run", "--config", str(tmp_path / "missing.toml"), env=toy_env)
    assert out.returncode == 2 and "no such config file" in out.stderr
    out = softrom("run", *common, "--scheduler", "tcp://127.0.0.1:1", env=toy_env)
    assert out.returncode == 2 and "needs backend 'dask'" in out.stderr
    assert not (tmp_path / "s").exists()
    # a key prefix too short is a usage error; a ref or key that is not there a failure
    out = softrom("show", "99c7", "--store", str(tmp_path / "s"), env=toy_env)
    assert out.returncode == 2
    assert out.stderr == "error: '99c7': a key prefix needs at least 6 hex characters " \
                         "(or give a ref: none)\n"
    assert softrom("show", "source/99c", "--store", str(tmp_path / "s"),
                   env=toy_env).returncode == 2
    assert softrom("show", "99c7aa", "--store", str(tmp_path / "s"),
                   env=toy_env).returncode == 1
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    for command in (["status", "--config", str(toy_config_path)], ["gc"], ["verify"],
                    ["show", "toy"]):
        out = softrom(*command, "--store", str(not_a_folder), env=toy_env)
        assert out.returncode == 2, command
        assert out.stderr == f"error: --store {not_a_folder}: not a directory\n"


def test_gc_on_a_read_only_store_is_a_usage_error(tmp_path, toy_config_path, toy_env):
    store = tmp_path / "store"
    assert softrom("run", "--config", str(toy_config_path), "--store", str(store),
                   env=toy_env).returncode == 0
    code = ("import sys; from softrom.pipeline.cli import main; "
            f"sys.argv = ['softrom', 'gc', '--store', {str(store)!r}, *sys.argv[1:]]; main()")
    out = run_read_only(store, code)
    assert out.returncode == 2, out.stderr
    assert out.stderr == (f"error: store {store} is read-only: gc needs to write to it "
                          f"(softrom gc --dry-run lists what it would remove)\n")
    dry = run_read_only(store, code.replace("*sys.argv[1:]", "'--dry-run'"))
    assert dry.returncode == 0 and "would remove 0 entries" in dry.stdout


def test_more_jobs_than_cores_is_warned_once(tmp_path, toy_config_path, toy_env):
    from softrom.pipeline.parallel import available_cores

    jobs = available_cores() + 1
    out = softrom("run", "--config", str(toy_config_path), "--store", str(tmp_path / "s"),
                  "--jobs", str(jobs), env=toy_env)
    assert out.returncode == 0, out.stderr
    warned = [line for line in out.stderr.splitlines() if line.startswith("warning:")]
    assert warned == [f"warning: --jobs {jobs} is more than the {available_cores()} cores "
                      f"this process may use: the extra workers only compete for them"]


def _loky_workers(pgid: int) -> list[int]:
    """Processes of process group ``pgid`` that are loky workers (Linux ``/proc``)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        group = int(stat[stat.rindex(")") + 2:].split()[2])
        if group == pgid and b"popen_loky_posix" in cmdline:
            found.append(int(entry))
    return found


@pytest.mark.parametrize("after", [0.1, 0.3])
def test_ctrl_c_while_workers_start_is_one_line_and_exit_130(tmp_path, toy_config_path,
                                                            toy_env, after):
    store = tmp_path / "store"
    env = {**toy_env, "TOY_CHUNK_SLEEP": "0.5"}
    proc = subprocess.Popen([sys.executable, "-m", "toy_cli", "run", "--config",
                             str(toy_config_path), "--store", str(store), "--jobs", "2"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    deadline = time.monotonic() + 30
    while not _loky_workers(proc.pid):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.005)
    time.sleep(after)  # a worker is importing its modules: the moment that used to print
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole group
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert stderr == "interrupted; finished segments are kept\n"
    assert [s for s, _ in Store(store).artifacts()] == ["source"]


def test_failing_stage_exits_1_with_its_name(tmp_path, toy_config_path, toy_env):
    env = {**toy_env, "TOY_FAIL_AT": "segment-0002"}
    out = softrom("run", "--config", str(toy_config_path), "--store", str(tmp_path / "s"),
                  env=env)
    assert out.returncode == 1
    assert "stage 'segments' failed: RuntimeError: toy failure in segment-0002" in out.stderr
    assert "Traceback" not in out.stderr


def test_verify_cli_finds_corruption_and_rerun_finds_nondeterminism(
        tmp_path, toy_config_path, toy_env):
    store = tmp_path / "store"
    env = {**toy_env, "TOY_GRAPH": "NOISY"}
    common = ["--config", str(toy_config_path), "--store", str(store)]
    assert softrom("run", *common, env=env).returncode == 0
    out = softrom("verify", "--rerun", *common, "--json", env=env)
    report = json.loads(out.stdout)
    assert out.returncode == 1 and report["problems"] == []
    assert {r["stage"]: r["status"] for r in report["rerun"]} == {
        **dict.fromkeys(ALL, "same"), "noisy": "differs"}


def test_a_flipped_byte_is_named_by_verify_and_repaired_by_run(
        tmp_path, toy_config_path, toy_env):
    store = tmp_path / "store"
    common = ["--config", str(toy_config_path), "--store", str(store)]
    assert softrom("run", *common, env=toy_env).returncode == 0
    keys = Store(store).resolve("toy")
    victim = store / "source" / keys["source"] / "data.h5"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))

    out = softrom("verify", "--store", str(store), env=toy_env)
    assert out.returncode == 1 and f"corrupted: {victim}" in out.stdout
    assert (f"damaged artifact source/{keys['source']}; repair: softrom run source --config "
            f"{toy_config_path} --store {store}") in out.stdout
    out = softrom("status", *common, "--json", env=toy_env)
    assert {r["stage"]: r["state"] for r in json.loads(out.stdout)["stages"]}["source"] == \
        "damaged"

    out = softrom("run", *common, env=toy_env)
    assert out.returncode == 0, out.stderr
    # the damaged artifact is rebuilt under the same key; its dependents stay valid
    assert statuses(out.stdout) == {**dict.fromkeys(ALL, "cached"), "source": "repaired"}
    assert f"source/{keys['source'][:12]} is damaged" in out.stderr
    moved = list((store / ".damaged" / "source").iterdir())
    assert len(moved) == 1 and moved[0].name.startswith(keys["source"])
    assert Store(store).verify() == []
    assert (store / "source" / keys["source"] / "data.h5").read_bytes() != bytes(data)
    assert softrom("run", *common, env=toy_env).stdout.count("cached") == len(ALL)


def test_sigkill_mid_stage_then_resume(tmp_path, toy_config_path, toy_env):
    store = Store(tmp_path / "store")
    log = tmp_path / "computed.log"
    env = {**toy_env, "TOY_CHUNK_SLEEP": "0.4", "TOY_LOG": str(log)}
    proc = softrom_popen("run", "--config", str(toy_config_path), "--store", str(store.root),
                         env=env)
    chunk_dir = store.root / ".chunks" / "segments"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        areas = list(chunk_dir.glob("*")) if chunk_dir.is_dir() else []
        if areas and len(list(areas[0].glob("*.npz"))) >= 2:
            break
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the toy run never finished two chunks")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL

    seg_key = areas[0].name
    finished = {p.stem for p in areas[0].glob("*.npz")}
    assert store.exists("source", Store(store.root).resolve("toy")["source"])
    assert not store.exists("segments", seg_key)  # nothing that looks complete
    assert list((store.root / "segments").glob(f".tmp-{seg_key}-*"))  # just the leftovers
    assert [s for s, _ in store.artifacts()] == ["source"]

    log.write_text("")
    out = softrom("run", "--config", str(toy_config_path), "--store", str(store.root),
                  env={**env, "TOY_CHUNK_SLEEP": "0"})
    assert out.returncode == 0, out.stderr
    assert statuses(out.stdout) == {**dict.fromkeys(ALL, "ran"), "source": "cached"}
    all_chunks = {f"segment-{i:04d}" for i in range(5)}
    assert set(log.read_text().split()) == all_chunks - finished
    assert f"resuming: {len(finished)} of 5 chunks already done" in out.stderr
    assert not list((store.root / "segments").glob(".tmp-*"))
    assert store.verify() == []


def test_two_concurrent_runs_do_not_corrupt_the_store(tmp_path, toy_config_path, toy_env):
    store = Store(tmp_path / "store")
    log = tmp_path / "computed.log"
    env = {**toy_env, "TOY_CHUNK_SLEEP": "0.15", "TOY_LOG": str(log)}
    args = ("run", "--config", str(toy_config_path), "--store", str(store.root))
    procs = [softrom_popen(*args, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    runs = [statuses(stdout) for stdout, _ in outs]
    for stage in ALL:  # computed by exactly one of the two, found cached by the other
        assert sorted(r[stage] for r in runs) == ["cached", "ran"], runs
    assert sorted(log.read_text().split()) == [f"segment-{i:04d}" for i in range(5)]
    assert store.verify() == []
    assert sorted(s for s, _ in store.artifacts()) == sorted(ALL)
    assert not [p for p in store.root.rglob(".tmp-*")]
    assert set(store.resolve("toy")) == ALL


def test_warnings_are_one_line_each_message_once_and_softrom_only(capsys, monkeypatch):
    import warnings

    from softrom.pipeline import options
    from softrom.pipeline.options import install_warning_format, print_warning

    monkeypatch.setattr(options, "_PRINTED", set())

    def warn_from(module: str, message: str, category: type[Warning] = UserWarning) -> None:
        exec("import warnings\nwarnings.warn(message, category, stacklevel=1)",
             {"__name__": module, "message": message, "category": category})

    with warnings.catch_warnings():
        install_warning_format(show_foreign=False)
        warn_from("softrom.fem.mesh", "mesh.vtu: ignoring 12 cells\n  that are not tetrahedra")
        warn_from("softrom.stages.pod", "mesh.vtu: ignoring 12 cells that are not tetrahedra")
        warn_from("matplotlib.figure", "tight_layout not applied")
        warn_from("numba.core", "a deprecation", DeprecationWarning)
        print_warning("mesh.vtu: ignoring 12 cells that are not tetrahedra")  # caught, re-told
    assert capsys.readouterr().err == \
        "warning: mesh.vtu: ignoring 12 cells that are not tetrahedra\n"

    with warnings.catch_warnings():
        install_warning_format(show_foreign=True)
        warn_from("matplotlib.figure", "tight_layout not applied")
        warn_from("matplotlib.figure", "tight_layout not applied")
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1
    assert err[0].startswith("warning: tight_layout not applied (UserWarning, ")
