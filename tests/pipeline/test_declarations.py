"""Each stage is declared once, in its module; everything else is derived from that."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest
from softrom import stages
from softrom.core.robot_table import CABLE_TABLE, ROBOT_TABLE
from softrom.pipeline.config import ConfigError, effective_toml, load_config, schema
from softrom.pipeline.graph import default_graph
from softrom.pipeline.reference import config_reference
from softrom.runtime.settings import CONTROL_TABLE, ControlSettings

ROOT = Path(__file__).resolve().parents[2]
HELPERS = {"__init__", "base", "errors", "log", "prediction", "snapshots"}


def test_every_stage_module_declares_its_stage_in_the_registry():
    modules = sorted(p.stem for p in (ROOT / "stages").glob("*.py") if p.stem not in HELPERS)
    registered = sorted(s.run.__module__.rsplit(".", 1)[1] for s in stages.STAGES)
    assert registered == modules
    for stage in stages.STAGES:
        module = __import__(stage.run.__module__, fromlist=["STAGE"])
        assert module.STAGE is stage
        for key, field in stage.table.items():
            assert field.help, f"{stage.name}.{key} has no help text"


def test_the_schema_is_the_declarations():
    tables = schema(default_graph())
    for stage in stages.STAGES:
        if stage.table:
            assert tables[stage.name] is stage.table
    assert tables["control"] is CONTROL_TABLE
    assert tables["robot"] is ROBOT_TABLE and ROBOT_TABLE["cables"].table is CABLE_TABLE
    for name, table in [("robot", ROBOT_TABLE), ("robot.cables", CABLE_TABLE)]:
        for key, field in table.items():
            assert field.help, f"{name}.{key} has no help text"
    # Every controller setting is a [control] key, with the settings' own default.
    fields = {f.name: f.default for f in dataclasses.fields(ControlSettings)}
    assert set(fields) == set(CONTROL_TABLE)
    for name, field in CONTROL_TABLE.items():
        if not field.optional and field.kind != "list":
            assert fields[name] == field.default, name


def test_docs_config_reference_is_generated_from_the_code():
    text = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    assert text == config_reference(default_graph()), \
        "docs/config.md is out of date: run `make docs`"
    assert "| `scp_time_limit` |" in text and "| `threshold` | float | `200.0` | mm/s |" in text
    assert "| `young_modulus` | float | required | kPa | > 0 |" in text
    assert "### `[[robot.cables]]`" in text and "| `max_tension` | float | required | mN |" in text


@pytest.mark.parametrize("name", ["tiny", "diamond"])
def test_config_defaults_round_trip(name, tmp_path):
    config = load_config(name)
    text = effective_toml(config, default_graph())
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    assert tomllib.loads(text)["sample"] == {k: v for k, v in config["sample"].items()}
    again = load_config(path)
    assert again.tables == config.tables
    assert again.robot.digest == config.robot.digest


def tiny_with(tmp_path: Path, extra: str) -> Path:
    """The built-in tiny config (a generated robot: no files) plus ``extra`` TOML."""
    path = tmp_path / "tiny-variant.toml"
    path.write_text((ROOT / "pipeline" / "configs" / "tiny.toml").read_text() + "\n" + extra)
    return path


def test_every_scp_setting_is_settable_from_the_config(tmp_path):
    path = tiny_with(tmp_path, "[control]\nqp_eps = 1e-6\nrho_reject = 0.7\n"
                               "acceptance = \"accuracy\"\ntrust_region_max = 5.0\n")
    settings = load_config(path).control_settings()
    assert (settings.qp_eps, settings.rho_reject, settings.acceptance,
            settings.trust_region_max) == (1e-6, 0.7, "accuracy", 5.0)


def test_u_max_is_limited_by_the_cables(tmp_path):
    limits = tuple(c.max_tension for c in load_config("tiny").robot.cables)
    path = tiny_with(tmp_path, f"[control]\nu_max = {max(limits) + 1000:g}\n")
    with pytest.raises(ConfigError, match=r"control\.u_max: .*exceeds "
                                          r"robot\.cables\[0\]\.max_tension"):
        load_config(path)
    # Left out, it is every cable's limit.
    assert load_config("tiny").control_settings().u_max == limits
