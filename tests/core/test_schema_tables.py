"""core.schema: arrays of declared sub-tables, free sub-tables and lists of points."""

from __future__ import annotations

import tomllib

import pytest
from softrom.core.schema import (
    Float,
    FreeTable,
    PointList,
    SchemaError,
    Str,
    TableList,
    table_toml,
    validate_table,
)

ENTRY = {"name": Str(help="its name"), "gain": Float(2.0, gt=0, unit="mN", help="a gain"),
         "path": PointList(None, optional=True, min_length=1, unit="mm", help="points")}
FIELDS = {"dt": Float(0.01, gt=0, unit="s", help="a step"),
          "options": FreeTable(help="anything"),
          "items": TableList(ENTRY, help="the items")}


def test_entries_are_completed_and_checked_with_their_key_path():
    out = validate_table("probe", FIELDS, {"items": [{"name": "a"}, {"name": "b", "gain": 3}],
                                           "options": {"k": 1}})
    assert out == {"dt": 0.01, "options": {"k": 1},
                   "items": [{"name": "a", "gain": 2.0, "path": None},
                             {"name": "b", "gain": 3.0, "path": None}]}
    assert validate_table("probe", FIELDS, {})["items"] == []
    with pytest.raises(SchemaError) as info:
        validate_table("probe", FIELDS, {"items": [{"name": "a"}, {"name": "b", "gian": 1.0}]})
    assert info.value.key == "probe.items[1].gian"
    assert info.value.hint.startswith("did you mean 'gain'?")
    with pytest.raises(SchemaError) as info:
        validate_table("probe", FIELDS, {"items": [{"name": "a", "gain": -1.0}]})
    assert (info.value.key, info.value.message) == ("probe.items[0].gain", "must be > 0, got -1.0")
    with pytest.raises(SchemaError) as info:
        validate_table("probe", FIELDS, {"items": [{"name": "a"}, 3]})
    assert info.value.key == "probe.items[1]" and "expected a table" in info.value.message
    with pytest.raises(SchemaError) as info:
        validate_table("probe", FIELDS, {"options": 3})
    assert info.value.key == "probe.options" and "expected a table" in info.value.message


def test_points_are_lists_of_three_numbers():
    out = validate_table("probe", FIELDS, {"items": [{"name": "a", "path": [[0, 1, 2]]}]})
    assert out["items"][0]["path"] == [[0.0, 1.0, 2.0]]
    with pytest.raises(SchemaError) as info:
        validate_table("probe", FIELDS, {"items": [{"name": "a", "path": [[0, 1, 2], [1, 2]]}]})
    assert info.value.key == "probe.items[0].path[1]" and "3 numbers" in info.value.message
    with pytest.raises(SchemaError) as info:
        validate_table("probe", FIELDS, {"items": [{"name": "a", "path": [[0, "x", 2]]}]})
    assert info.value.key == "probe.items[0].path[0][1]"


def test_table_toml_prints_sub_tables_that_read_back():
    values = validate_table("probe", FIELDS, {"options": {"k": 1.5},
                                              "items": [{"name": "a", "path": [[0, 1, 2]]},
                                                        {"name": "b"}]})
    text = table_toml("probe", FIELDS, values)
    assert "[[probe.items]]" in text and "[probe.options]" in text
    assert validate_table("probe", FIELDS, tomllib.loads(text)["probe"]) == values
    empty = table_toml("probe", FIELDS, validate_table("probe", FIELDS, {}))
    assert "# [[probe.items]]" in empty and "# name =" in empty
    assert tomllib.loads(empty)["probe"] == {"dt": 0.01, "options": {}}
