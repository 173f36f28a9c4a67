"""Recordings as episodes: reading, resampling, gaps, holdout and every bad recording."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.core.schema import SchemaError, validate_table
from softrom.pipeline.cli import main
from softrom.stages.log import LOG_TABLE, LogError, read_log

INPUTS = ["u1", "u2"]
TIP = ["x3", "y3", "z3"]


def decay_rows(n: int = 120, amplitude: float = 0.02, rest: float = 0.1, u0: float = 0.3,
               inputs: bool = True) -> list[list[float]]:
    """A damped oscillation of the tip, metres, at 100 Hz; row 0 holds the released input."""
    t = 0.01 * np.arange(n)
    x = rest + amplitude * np.exp(-3 * t) * np.cos(2 * np.pi * 2 * t)
    rows = []
    for k in range(n):
        u = ([u0 if k == 0 else 0.0, 0.0] if inputs else [])
        rows.append(u + [x[k], -0.2 + 0.5 * (x[k] - rest), 0.05])
    return rows


def run_rows(n: int = 200) -> list[list[float]]:
    t = 0.01 * np.arange(n)
    return [[0.2 * np.sin(2 * np.pi * tk), 0.1, 0.1 + 0.01 * np.sin(tk), -0.2, 0.05]
            for tk in t]


def write(path: Path, header: list[str], rows: list[list[float]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join([",".join(header), *(",".join(f"{v:.17g}" for v in r)
                                                   for r in rows)]) + "\n")
    return path


def recordings(folder: Path, decays: int = 3, runs: int = 2) -> None:
    for k in range(decays):
        write(folder / "decays" / f"d{k}.csv", [*INPUTS, *TIP],
              decay_rows(amplitude=0.02 * (k + 1), rest=0.1 + 0.001 * k))
    for k in range(runs):
        write(folder / "runs" / f"r{k}.csv", [*INPUTS, *TIP], run_rows())


def table(folder: Path, **values) -> dict:
    return validate_table("log", LOG_TABLE, {"inputs": INPUTS, **values}, folder)


def read(folder: Path, **values):
    return read_log(table(folder, **values), folder)


def invoke(*args) -> object:
    return CliRunner().invoke(main, [str(a) for a in args])


def test_episodes_in_sorted_order_in_mm_with_the_last_run_held_out(tmp_path):
    recordings(tmp_path)
    log = read(tmp_path)
    assert log.dt == 0.01
    assert [e.name for e in log.decays] == ["decays/d0.csv", "decays/d1.csv", "decays/d2.csv"]
    assert log.held_out == {"runs/r1.csv"}
    train, held = log.split("runs")
    assert [e.name for e in train] == ["runs/r0.csv"] and [e.name for e in held] == ["runs/r1.csv"]
    rows = np.array(decay_rows(amplitude=0.04, rest=0.101))
    np.testing.assert_array_equal(log.decays[1].tip, rows[:, 2:] * 1000.0)
    np.testing.assert_array_equal(log.decays[1].u[0], [0.3, 0.0])
    # Each decay's own tail is its rest; the spread is the distance of a rest from their mean.
    rests = np.array([e.rest for e in log.decays])
    tails = [1000 * np.array(decay_rows(amplitude=0.02 * (k + 1), rest=0.1 + 0.001 * k))[-12:, 2:]
             .mean(axis=0) for k in range(3)]
    np.testing.assert_allclose(rests, tails, rtol=1e-14)
    np.testing.assert_allclose(log.equilibrium, np.mean(tails, axis=0), rtol=1e-14)
    assert log.rest_spread == pytest.approx(np.linalg.norm(rests[0] - rests.mean(axis=0)))
    assert 0.9 < log.rest_spread < 1.0


def test_holdout_by_episode(tmp_path):
    recordings(tmp_path)
    log = read(tmp_path, holdout=["decays/d2.csv", "runs/r0.csv"])
    assert log.held_out == {"decays/d2.csv", "runs/r0.csv"}
    assert [e.name for e in log.split("decays")[1]] == ["decays/d2.csv"]
    assert read(tmp_path, holdout=[]).held_out == frozenset()
    with pytest.raises(SchemaError, match=r"log.holdout\[0\]: .*not a decay or run"):
        read(tmp_path, holdout=["runs/r9.csv"])


def test_a_hand_decay_has_no_input_and_a_still_decay_is_dropped(tmp_path):
    recordings(tmp_path, decays=1)
    write(tmp_path / "decays" / "hand.csv", TIP, decay_rows(inputs=False))
    write(tmp_path / "decays" / "still.csv", [*INPUTS, *TIP], decay_rows(amplitude=0.0))
    with pytest.warns(UserWarning, match="still.csv.*never moves and is dropped"):
        log = read(tmp_path)
    assert [e.name for e in log.decays] == ["decays/d0.csv", "decays/hand.csv"]
    np.testing.assert_array_equal(log.decays[1].u, np.zeros((120, 2)))


def test_jittered_timestamps_are_resampled_to_the_nominal_step(tmp_path):
    rng = np.random.default_rng(1)
    t = 0.01 * np.arange(50) + rng.uniform(-0.001, 0.001, 50)
    t[0] = 0.0
    rows = [[tk, 1.0 if tk < 0.2 else 0.0, 0.0, 0.1 + 0.5 * tk, -0.2, 0.05] for tk in t]
    write(tmp_path / "runs" / "r.csv", ["t", *INPUTS, *TIP], rows)
    recordings(tmp_path, runs=0)
    run = read(tmp_path, holdout=[]).runs[0]
    grid = 0.01 * np.arange(run.tip.shape[0])
    assert grid[-1] <= t[-1] < grid[-1] + 0.01
    # Positions linear in time stay on that line (mm); inputs are held from their row.
    np.testing.assert_allclose(run.tip[:, 0], 1000 * (0.1 + 0.5 * grid), rtol=1e-12)
    held = np.searchsorted(t, grid, side="right") - 1
    np.testing.assert_array_equal(run.u[:, 0], np.where(t[held] < 0.2, 1.0, 0.0))


def test_a_gap_splits_the_episode_never_bridged(tmp_path):
    t = [0.01 * k for k in range(40)] + [0.5 + 0.01 * k for k in range(30)]
    rows = [[tk, 0.1, 0.0, 0.1 + tk, -0.2, 0.05] for tk in t]
    write(tmp_path / "runs" / "r.csv", ["t", *INPUTS, *TIP], rows)
    recordings(tmp_path, runs=0)
    with pytest.warns(UserWarning, match=r"r.csv: line 42: a gap of 0.11 s .* split"):
        log = read(tmp_path, holdout=[])
    assert [(e.name, e.lines, e.tip.shape[0]) for e in log.runs] == [
        ("runs/r.csv[0]", (2, 41), 40), ("runs/r.csv[1]", (42, 71), 30)]
    # Holding out the file holds out both of its pieces.
    with pytest.warns(UserWarning, match="a gap"):
        assert len(read(tmp_path, holdout=["runs/r.csv"]).split("runs")[1]) == 2


BAD = [
    # (file, header, rows edit, table keys, message)
    ("decays/d0.csv", [*INPUTS, *TIP, "ID"], "extra",
     {}, "line 1: undeclared column(s) 'ID'"),
    ("runs/r0.csv", ["u1", *TIP], "drop_u2", {}, "line 1: missing column(s) 'u2'"),
    ("decays/d0.csv", ["u1", *TIP], "drop_u2", {},
     "missing column(s) 'u2' (a decay pushed by hand may lack every input column, not some)"),
    ("runs/r0.csv", [*INPUTS, "x3", "y3"], "drop_z", {}, "missing column(s) 'z3'"),
    ("runs/r0.csv", [*INPUTS, *TIP], "nan", {}, "line 5, column 'y3': nan"),
    ("runs/r0.csv", ["t", *INPUTS, *TIP], "restart", {},
     "line 12, column 't': t = 0 s is not after line 11's t = 0.09 s: the clock restarts"),
    ("decays/d0.csv", [*INPUTS, *TIP], None, {"length_unit": "mm"},
     "they look like metres; set log.length_unit = 'm'"),
    ("runs/r0.csv", [*INPUTS, *TIP], "mm", {},
     "they look like millimetres; set log.length_unit = 'mm'"),
    ("decays/d1.csv", [*INPUTS, *TIP], "busy", {},
     "line 9, column 'u2': input 0.5 after the decay's first row"),
]


def write_bad(folder: Path, file: str, header: list[str], edit: str | None) -> None:
    """``file`` of :func:`recordings` rewritten with ``header`` and the ``edit`` of BAD."""
    rows = decay_rows() if file.startswith("decays") else run_rows()
    rows = [list(r) for r in rows]
    if edit == "extra":
        rows = [r + [7.0] for r in rows]
    elif edit == "drop_u2":
        rows = [[r[0], *r[2:]] for r in rows]
    elif edit == "drop_z":
        rows = [r[:-1] for r in rows]
    elif edit == "nan":
        rows[3][3] = float("nan")
    elif edit == "restart":
        rows = [[0.01 * (k % 10), *r] for k, r in enumerate(rows)]
    elif edit == "mm":
        rows = [r[:2] + [1000 * v for v in r[2:]] for r in rows]
        rows[0][2] += 6000.0
    elif edit == "busy":
        rows[7][1] = 0.5
    write(folder / file, header, rows)


@pytest.mark.parametrize("file, header, edit, keys, message", BAD)
def test_a_bad_recording_names_file_line_and_column(tmp_path, file, header, edit, keys,
                                                    message):
    recordings(tmp_path)
    write_bad(tmp_path, file, header, edit)
    with pytest.raises(LogError) as info:
        read(tmp_path, **keys)
    assert str(info.value).startswith(Path(file).name + ": ")
    assert message in str(info.value)


@pytest.mark.parametrize("file, header, edit, keys, message", BAD)
def test_every_bad_recording_is_exit_2_from_the_cli_before_anything_is_built(
        tmp_path, file, header, edit, keys, message):
    recordings(tmp_path)
    write_bad(tmp_path, file, header, edit)
    extra = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in keys.items())
    result = invoke("run", "--config", config(tmp_path, extra), "--store", tmp_path / "store")
    assert result.exit_code == 2, result.output
    assert f"{Path(file).name}: " in result.output and message in result.output
    assert not (tmp_path / "store").exists() or not any((tmp_path / "store").iterdir())


def test_an_undeclared_column_is_never_an_input(tmp_path):
    recordings(tmp_path)
    write(tmp_path / "runs" / "r0.csv", [*INPUTS, "u3", *TIP],
          [r[:2] + [0.0] + r[2:] for r in run_rows()])
    with pytest.raises(LogError, match="undeclared column.*'u3'"):
        read(tmp_path)
    write(tmp_path / "runs" / "r1.csv", [*INPUTS, "u3", *TIP],
          [r[:2] + [0.0] + r[2:] for r in run_rows()])
    for k in range(3):
        write(tmp_path / "decays" / f"d{k}.csv", [*INPUTS, "u3", *TIP],
              [r[:2] + [0.0] + r[2:] for r in decay_rows()])
    log = read(tmp_path, inputs=["u1", "u2", "u3"])
    assert log.input_names == ("u1", "u2", "u3") and log.runs[0].u.shape == (200, 3)


def test_several_markers_are_observed_and_the_tip_is_among_them(tmp_path):
    header = [*INPUTS, "x1", "y1", "z1", *TIP]
    for k in range(2):
        write(tmp_path / "decays" / f"d{k}.csv", header,
              [r[:2] + [0.0, 0.3, 0.0] + r[2:] for r in decay_rows()])
    write(tmp_path / "runs" / "r0.csv", header,
          [r[:2] + [0.0, 0.3, 0.0] + r[2:] for r in run_rows()])
    log = read(tmp_path, observed=["x1", "y1", "z1", *TIP])
    e = log.decays[0]
    assert e.y.shape == (120, 6)
    np.testing.assert_array_equal(e.y[:, 3:], e.tip)
    np.testing.assert_array_equal(e.y[0, :3], [0.0, 300.0, 0.0])


def config(folder: Path, extra: str = "") -> Path:
    path = folder / "c.toml"
    path.write_text('[log]\ninputs = ["u1", "u2"]\n' + extra)
    return path


def test_every_release_is_checked_against_the_delays_at_config_time(tmp_path):
    recordings(tmp_path)
    write(tmp_path / "decays" / "d1.csv", [*INPUTS, *TIP], decay_rows(n=16))
    result = invoke("run", "--config", config(tmp_path), "--store", tmp_path / "store")
    assert result.exit_code == 2, result.output
    assert ("log.decays: decays/d1.csv: lines 2–17: the release has 6 samples after "
            "ssm.cut_start = 0.1 s; the fit needs at least ssm.delays + ssm.fd_order + 1 = 9"
            in result.output)
    assert not (tmp_path / "store" / "ssm").exists()


def test_no_decay_is_a_config_error_that_names_what_runs_alone_build(tmp_path):
    recordings(tmp_path, decays=0)
    result = invoke("run", "--config", config(tmp_path), "--store", tmp_path / "store")
    assert result.exit_code == 2, result.output
    assert "log.decays: no decay" in result.output
    assert "SSMR (stage ssm) is fitted on free decays" in result.output
    assert "set log.decays = [] to build koopman and arx from the runs alone" in result.output
    assert not (tmp_path / "store").exists()


def test_every_release_is_checked_not_only_the_first(tmp_path):
    recordings(tmp_path)
    write(tmp_path / "decays" / "d2.csv", [*INPUTS, *TIP], decay_rows(n=15))
    result = invoke("run", "--config", config(tmp_path), "--store", tmp_path / "store")
    assert result.exit_code == 2, result.output
    assert "log.decays: decays/d2.csv: lines 2–16: the release has 5 samples" in result.output


def test_a_bad_recording_is_exit_2_before_anything_is_built(tmp_path):
    recordings(tmp_path)
    rows = run_rows()
    rows[3][3] = float("nan")
    write(tmp_path / "runs" / "r0.csv", [*INPUTS, *TIP], rows)
    result = invoke("run", "--config", config(tmp_path), "--store", tmp_path / "store")
    assert result.exit_code == 2, result.output
    assert "r0.csv: line 5, column 'y3': nan" in result.output
    assert not (tmp_path / "store").exists() or not any((tmp_path / "store").iterdir())


def test_the_stage_parameters_hold_every_episodes_digest(tmp_path):
    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph

    recordings(tmp_path)
    path = config(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cfg = load_config(path)
    graph = default_graph().for_config(cfg)
    assert [s.name for s in graph.order()] == ["koopman", "ssm", "arx"]
    before = graph.keys(cfg)
    params = before["ssm"].parameters["log"]
    assert [f["file"] for f in params["decays"]] == ["d0.csv", "d1.csv", "d2.csv"]
    write(tmp_path / "decays" / "d3.csv", [*INPUTS, *TIP], decay_rows(amplitude=0.01))
    after = graph.keys(load_config(path))
    assert before["ssm"].key != after["ssm"].key and before["koopman"].key != after["koopman"].key


def test_the_readme_config_of_recordings_loads_and_builds_both_models(tmp_path):
    import re

    from softrom.pipeline.config import load_config
    from softrom.pipeline.graph import default_graph

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = re.search(r"```toml\n(# my-robot\.toml.*?)```", readme, re.S).group(1)
    (tmp_path / "my-robot.toml").write_text(block)
    inputs = [f"u{j}" for j in range(1, 7)]
    for k in range(2):
        write(tmp_path / "decays" / f"d{k}.csv", [*inputs, *TIP],
              [[r[0], *[0.0] * 5, *r[2:]] for r in decay_rows()])
    for k in range(1, 4):
        write(tmp_path / "runs" / f"run_{k}.csv", [*inputs, *TIP],
              [[*r[:2], *[0.0] * 4, *r[2:]] for r in run_rows()])
    cfg = load_config(tmp_path / "my-robot.toml")
    log = read_log(cfg.tables["log"], cfg.base_dir)
    assert log.held_out == {"runs/run_3.csv"} and len(log.decays) == 2
    assert [s.name for s in default_graph().for_config(cfg).order()] == ["koopman", "ssm",
                                                                         "arx"]


def test_one_more_file_is_read_with_the_checks_of_its_kind(tmp_path):
    from softrom.stages.log import read_episodes

    recordings(tmp_path)
    t = table(tmp_path)
    (run,) = read_episodes(t, tmp_path / "runs" / "r0.csv", tmp_path)
    assert run.name == "runs/r0.csv" and run.kind == "run"
    np.testing.assert_array_equal(run.tip, np.array(run_rows())[:, 2:] * 1000.0)
    rows = decay_rows()
    rows[7][1] = 0.5
    write(tmp_path / "busy.csv", [*INPUTS, *TIP], rows)
    with pytest.raises(LogError, match=r"busy.csv: line 9, column 'u2': input 0.5 after"):
        read_episodes(t, tmp_path / "busy.csv", kind="decay")
    assert read_episodes(t, tmp_path / "busy.csv")[0].name == "busy.csv"   # as a run: fine
    with pytest.raises(LogError, match="nothing.csv: no such file"):
        read_episodes(t, tmp_path / "nothing.csv")
    with pytest.raises(ValueError, match="kind: must be"):
        read_episodes(t, tmp_path / "busy.csv", kind="decays")
