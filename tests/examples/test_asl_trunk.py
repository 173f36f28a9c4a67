"""examples/asl_trunk: the lab's raw recordings of a real robot become ``[log]`` episodes.

The conversion of the real files runs when ``../shared/data/real/asl-trunk/`` is present;
every refusal is checked on small raw files written here, so it runs without them.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "asl_trunk"
RAW = REPO.parent / "shared" / "data" / "real" / "asl-trunk"

_spec = importlib.util.spec_from_file_location("asl_trunk_convert", EXAMPLE / "convert.py")
convert_module = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = convert_module
_spec.loader.exec_module(convert_module)
convert, RawDataError = convert_module.convert, convert_module.RawDataError

POSITIONS = ["x1", "y1", "z1", "x2", "y2", "z2", "x3", "y3", "z3"]
INPUTS = ["u1", "u2", "u3", "u4", "u5", "u6"]
needs_raw = pytest.mark.skipif(not RAW.is_dir(), reason=f"the ASL Trunk's raw recordings are "
                                                        f"not here: {RAW}")


def read_csv(path: Path) -> tuple[list[str], list[list[float]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [[float(v) for v in row] for row in rows[1:]]


def tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------- the real recordings

@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("asl") / "out"
    return out, convert(RAW, out)


@needs_raw
def test_the_real_recordings_give_61_decays_and_a_run_of_8801_rows(converted):
    out, summary = converted
    decays = sorted(p.name for p in (out / "decays").glob("*.csv"))
    assert decays == ([f"circle_{k:02d}.csv" for k in range(40)]
                      + [f"manual2_{k:02d}.csv" for k in range(8)]
                      + [f"manual_{k:02d}.csv" for k in range(13)])
    assert summary["decays"] == {"circle": 40, "manual": 13, "manual2": 8}
    runs = sorted((out / "runs").glob("*.csv"))
    assert [p.name for p in runs] == [f"beta_{j}.csv" for j in (1, 2, 3, 4)]
    run_rows = [read_csv(p)[1] for p in runs]
    assert [len(r) for r in run_rows] == [2200, 2200, 2200, 2201]
    # Every raw row lands in exactly one episode: the decays' rows are the raw files' rows.
    assert sum(n for f, n in summary["rows"].items() if f.startswith("decays/circle")) == 9658
    assert sum(n for f, n in summary["rows"].items() if f.startswith("decays/manual_")) == 5689
    assert sum(n for f, n in summary["rows"].items() if f.startswith("decays/manual2")) == 3206
    # The run joined on ID: every input and position where the raw files have it.
    _, obs = read_csv(RAW / "observations_beta_controlled_200g.csv")
    _, applied = read_csv(RAW / "control_inputs_beta_controlled.csv")
    rows = [row for part in run_rows for row in part]
    assert len(rows) == len(obs) == 8801 and len(applied) == 8800
    assert [r[6:] for r in rows] == [o[1:] for o in obs]
    assert [r[:6] for r in rows[:8800]] == [a[1:] for a in applied]
    assert rows[8800][:6] == applied[-1][1:]     # the last position: its input acts on nothing
    assert (out / "LICENSE").read_bytes() == (RAW / "LICENSE").read_bytes()
    assert (out / "softrom.toml").read_bytes() == (EXAMPLE / "softrom.toml").read_bytes()


@needs_raw
def test_a_circle_decay_starts_with_its_released_input_then_every_input_is_zero(converted):
    out, _ = converted
    _, held = read_csv(RAW / "control_inputs_circle_decay.csv")
    _, obs = read_csv(RAW / "observations_circle_decay_200g.csv")
    for k in range(40):
        header, rows = read_csv(out / "decays" / f"circle_{k:02d}.csv")
        assert header == INPUTS + POSITIONS
        assert held[k][0] == k and rows[0][:6] == held[k][1:]
        assert any(v != 0.0 for v in rows[0][:6])
        assert all(v == 0.0 for row in rows[1:] for v in row[:6])
        assert [r[6:] for r in rows] == [o[1:] for o in obs if o[0] == k]
    header, rows = read_csv(out / "decays" / "manual_00.csv")
    assert header == POSITIONS and len(rows[0]) == 9


@needs_raw
def test_a_second_conversion_is_byte_identical(converted, tmp_path):
    out, first = converted
    again = tmp_path / "again"
    assert convert(RAW, again) == first
    assert tree(again) == tree(out)
    # Converting into an earlier conversion replaces it with the same bytes.
    convert(RAW, again)
    assert tree(again) == tree(out)
    assert [p.name for p in tmp_path.iterdir()] == ["again"]    # no temporary folder left


@needs_raw
def test_the_config_holds_the_log_table_and_its_globs_find_the_episodes(converted):
    out, _ = converted
    table = tomllib.loads((out / "softrom.toml").read_text())
    assert table["model"] == {"name": "asl-trunk"}
    assert table["log"] == {
        "decays": ["decays/*.csv"], "runs": ["runs/*.csv"], "rate_hz": 100.0,
        "length_unit": "m", "inputs": INPUTS, "tip": ["x3", "y3", "z3"],
        "observed": POSITIONS, "holdout": ["runs/beta_4.csv"]}
    assert len(list(out.glob(table["log"]["decays"][0]))) == 61
    assert (out / table["log"]["holdout"][0]) in set(out.glob(table["log"]["runs"][0]))
    if not reads_log_table(out / "softrom.toml"):
        # A softrom without the [log] table yet: every other table must still be valid.
        from softrom.pipeline.config import load_config

        text = (out / "softrom.toml").read_text()
        start = text.index("\n[log]\n")
        stripped = out.parent / "without-log.toml"
        stripped.write_text(text[:start] + text[text.index("\n[", start + 1):])
        load_config(stripped)


@needs_raw
@pytest.mark.slow
def test_the_example_builds_its_models_from_the_recordings(converted, tmp_path):
    out, _ = converted
    if not reads_log_table(out / "softrom.toml"):
        pytest.skip("this softrom reads no [log] table")
    from click.testing import CliRunner
    from softrom.pipeline.cli import main

    result = CliRunner().invoke(main, ["run", "--config", str(out / "softrom.toml"),
                                       "--store", str(tmp_path / "store"), "--json"])
    assert result.exit_code == 0, result.output
    assert {"ssm", "koopman"} <= {r["stage"] for r in json.loads(result.stdout)}


def reads_log_table(config: Path) -> bool:
    """Whether this softrom loads ``config``; False only when it knows no ``[log]`` table."""
    from softrom.pipeline.config import ConfigError, load_config

    try:
        load_config(config)
    except ConfigError as exc:
        if (exc.key, exc.problem) != ("log", "unknown table"):
            raise
        return False
    return True


# ------------------------------------------------------------- small raw files, bad raw files

def write(path: Path, header: list[str], rows: list[list[object]]) -> None:
    path.write_text("\n".join([",".join(header)] + [",".join(map(str, r)) for r in rows]) + "\n")


@pytest.fixture
def raw(tmp_path) -> Path:
    """Two circle releases, one hand decay per file, a run of 9 positions and 8 inputs."""
    raw = tmp_path / "raw"
    raw.mkdir()
    pos = [0.1, -0.1, 0.1, 0.1, -0.2, 0.1, 0.1, -0.3, 0.1]
    write(raw / "observations_circle_decay_200g.csv", ["ID", *POSITIONS],
          [[i, *(p + 0.001 * k for p in pos)] for i, k in ((0, 0), (0, 1), (0, 2), (1, 3),
                                                           (1, 4))])
    write(raw / "control_inputs_circle_decay.csv", ["ID", *INPUTS],
          [[0, 0.25, -0.125, 0, 0, 0, 0.5], [1, 0.1, 0.2, 0.3, -0.1, -0.2, -0.3]])
    for name in ("observations_manual_decay_200g.csv", "observations_manual_decay_200g_2.csv"):
        write(raw / name, ["ID", *POSITIONS], [[0, *pos], [0, *pos]])
    write(raw / "observations_beta_controlled_200g.csv", ["ID", *POSITIONS],
          [[k, *(p + 0.01 * k for p in pos)] for k in range(9)])
    write(raw / "control_inputs_beta_controlled.csv", ["ID", *INPUTS],
          [[k, *(0.01 * k * (j + 1) for j in range(6))] for k in range(8)])
    (raw / "LICENSE").write_text("MIT License\n")
    return raw


def test_small_raw_files_convert_into_decays_and_runs(raw, tmp_path):
    summary = convert(raw, tmp_path / "out")
    out = tmp_path / "out"
    assert summary["decays"] == {"circle": 2, "manual": 1, "manual2": 1}
    header, rows = read_csv(out / "decays" / "circle_01.csv")
    assert header == INPUTS + POSITIONS
    assert [r[:6] for r in rows] == [[0.1, 0.2, 0.3, -0.1, -0.2, -0.3], [0.0] * 6]
    assert (out / "decays" / "circle_00.csv").read_text().splitlines()[1].startswith(
        "0.25,-0.125,0.0,0.0,0.0,0.5,0.1,-0.1,")
    assert read_csv(out / "decays" / "manual2_00.csv")[0] == POSITIONS
    # 9 rows in 4 runs: 2, 2, 2, then the rest; the last position repeats the last input.
    parts = [read_csv(out / "runs" / f"beta_{j}.csv")[1] for j in (1, 2, 3, 4)]
    assert [len(p) for p in parts] == [2, 2, 2, 3]
    assert [round(r[0], 12) for p in parts for r in p] == [0.0, 0.01, 0.02, 0.03, 0.04, 0.05,
                                                           0.06, 0.07, 0.07]
    assert summary["rows"]["runs/beta_4.csv"] == 3


def test_the_command_line_converts_and_exits_0(raw, tmp_path, capsys):
    assert convert_module.main([str(raw), str(tmp_path / "out")]) == 0
    assert "4 decays (2 circle, 1 + 1 by hand) and 4 runs (9 rows)" in capsys.readouterr().out


def _edit(raw: Path, name: str, line: int, text: str | None) -> None:
    """Replace line ``line`` (1 = the header) of a raw file, or with None cut it and the rest."""
    lines = (raw / name).read_text().splitlines()
    lines[line - 1:] = [text, *lines[line:]] if text is not None else []
    (raw / name).write_text("\n".join(lines) + "\n")


CIRCLE, HELD = "observations_circle_decay_200g.csv", "control_inputs_circle_decay.csv"
RUN, APPLIED = "observations_beta_controlled_200g.csv", "control_inputs_beta_controlled.csv"
P = ",".join(["0.1"] * 9)


@pytest.mark.parametrize("name, line, text, message", [
    (CIRCLE, 1, "ID,x1,y1,z1,x2,y2,z2,x3,y3", f"{CIRCLE}, line 1: missing column(s) z3"),
    (APPLIED, 1, "ID,u1,u2,u3,u4,u5,u6,t", f"{APPLIED}, line 1: unknown column(s) t"),
    (HELD, 1, "ID,u1,u2,u3,u4,u5,u1", f"{HELD}, line 1: repeated column(s) u1"),
    (CIRCLE, 3, "0,0.1,0.1,abc,0.1,0.1,0.1,0.1,0.1,0.1",
     f"{CIRCLE}, line 3, column z1: 'abc' is not a number"),
    (RUN, 5, "3,0.1,0.1,0.1,0.1,nan,0.1,0.1,0.1,0.1",
     f"{RUN}, line 5, column y2: 'nan' is not a finite number"),
    (RUN, 4, "2,0.1,0.1", f"{RUN}, line 4: 3 values for 10 columns"),
    (CIRCLE, 2, f"0.5,{P}", f"{CIRCLE}, line 2, column ID: '0.5' is not a whole number"),
    (CIRCLE, 6, f"0,{P}", f"{CIRCLE}, line 6: ID 0 again, after other IDs (first on line 2)"),
    (HELD, 3, "0,0,0,0,0,0,0", f"{HELD}, line 3: ID 0 appears again (first on line 2)"),
    (HELD, 3, "1,0,0,0,0,0,1\n7,0,0,0,0,0,0",
     f"{HELD}, line 4: ID 7 has no observations in {CIRCLE}"),
    (HELD, 3, None, f"{CIRCLE}, line 5: decay ID 1 has no released input in {HELD}"),
    (APPLIED, 4, "5,0,0,0,0,0,0", f"{APPLIED}, line 4: ID 5 where {RUN} has ID 2 (line 4); "
                                  f"the two files must list the same IDs row for row"),
    (RUN, 9, None, f"{APPLIED}, line 9: ID 7 has no observations in {RUN} (it ends at ID 6)"),
    (APPLIED, 9, None, f"{RUN}, line 9: IDs 7 to 8 have no input in {APPLIED} (only the last "
                       f"observation may lack one)"),
    (RUN, 2, None, f"{RUN}: no data rows after the header"),
    (RUN, 1, None, f"{RUN}: empty file: expected the header ID,x1,y1,z1,"),
])
def test_malformed_raw_files_are_refused_naming_file_and_line(raw, tmp_path, name, line, text,
                                                              message):
    _edit(raw, name, line, text)
    with pytest.raises(RawDataError) as exc:
        convert(raw, tmp_path / "out")
    assert str(exc.value).startswith(message)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]     # nothing written


def test_missing_raw_files_are_refused_with_exit_2(raw, tmp_path, capsys):
    (raw / "observations_manual_decay_200g.csv").unlink()
    (raw / "LICENSE").unlink()
    with pytest.raises(RawDataError, match="missing observations_manual_decay_200g.csv, "
                                           "LICENSE$"):
        convert(raw, tmp_path / "out")
    assert convert_module.main([str(raw), str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == (f"error: {raw}: missing "
                                       f"observations_manual_decay_200g.csv, LICENSE\n")


def test_a_folder_that_is_not_a_conversion_is_left_alone(raw, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(RawDataError, match="mine: exists and is not an earlier conversion"):
        convert(raw, mine)
    assert tree(mine) == {"notes.txt": b"keep me"}


def test_a_refused_conversion_leaves_the_earlier_one_in_place(raw, tmp_path):
    out = tmp_path / "out"
    convert(raw, out)
    before = tree(out)
    _edit(raw, RUN, 3, "1,0.1,0.1,0.1,0.1,0.1,0.1,0.1,0.1,x")
    with pytest.raises(RawDataError, match=f"{RUN}, line 3, column z3: 'x' is not a number"):
        convert(raw, out)
    assert tree(out) == before
