"""Cache keys cover the code: a changed line re-keys exactly the stages that run it."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from pipeline_testutil import edited_code
from softrom.pipeline.config import load_config
from softrom.pipeline.graph import default_graph
from softrom.pipeline.keys import CodeIndex, ParameterError, cache_key, canonical_json
from softrom.stages import STAGES

ZOH = "softrom.core.zoh"


def digests(index: CodeIndex) -> dict[str, str]:
    return {s.name: index.digest(s.run.__module__) for s in STAGES}


def changed(a: dict[str, str], b: dict[str, str]) -> set[str]:
    return {name for name in a if a[name] != b[name]}


def test_cache_key_is_sha256_of_canonical_json():
    params = {"pod": {"tolerance": 5e-5, "rank": 0}}
    key = cache_key("pod", params, {"simulate": "ab" * 32}, "c0de")
    payload = json.dumps({"code": "c0de", "inputs": {"simulate": "ab" * 32}, "kind": "pod",
                          "parameters": params}, sort_keys=True, separators=(",", ":"))
    assert key == hashlib.sha256(payload.encode()).hexdigest()
    assert cache_key("pod", {"pod": {"rank": np.int64(0), "tolerance": 5e-5}},
                     {"simulate": "ab" * 32}, "c0de") == key
    assert cache_key("pod", params, {"simulate": "ab" * 32}, "c0df") != key
    assert cache_key("pod", {"pod": {"tolerance": 5e-5, "rank": 1}},
                     {"simulate": "ab" * 32}, "c0de") != key
    assert cache_key("pod", params, {"simulate": "cd" * 32}, "c0de") != key
    assert cache_key("control", params, {"simulate": "ab" * 32}, "c0de") != key


def test_files_enter_keys_by_content(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "sub" / "a.csv"
    b.parent.mkdir()
    a.write_text("t,x,y\n0,1,2\n")
    b.write_text("t,x,y\n0,1,2\n")
    assert canonical_json({"csv": a}) == canonical_json({"csv": b})
    b.write_text("t,x,y\n0,1,3\n")
    assert canonical_json({"csv": a}) != canonical_json({"csv": b})
    with pytest.raises(ParameterError, match="finite"):
        canonical_json({"x": float("nan")})
    with pytest.raises(ParameterError, match="not found"):
        canonical_json({"x": tmp_path / "missing.csv"})


def test_a_changed_line_in_the_core_rekeys_exactly_its_importers():
    before = digests(CodeIndex())
    body = edited_code(ZOH, lambda t: t.replace("E = scipy.linalg.expm(big * dt)",
                                            "E = scipy.linalg.expm(big * dt) * 1.0"))
    assert changed(before, digests(body)) == {"discretize", "tpwl", "lqr", "linear",
                                              "validate"}
    # ...and none of them reads the Koopman model's module (arx scores itself with
    # core.prediction, which holds every model kind's predictor).
    koop = edited_code("softrom.core.koopman", lambda t: t + "\nEXTRA = 1\n")
    assert changed(before, digests(koop)) == {"koopman", "arx"}


def test_docstrings_and_comments_do_not_change_keys():
    before = digests(CodeIndex())

    def cosmetic(text: str) -> str:
        text = text.replace('"""Exact zero-order-hold discretisation of ``x\' = A x + B u + d``.',
                            '"""Exact ZOH (reworded docstring).')
        return text.replace("    A_c = np.asarray(A_c, dtype=float)\n",
                            "    # a new comment\n\n    A_c = np.asarray(A_c, dtype=float)\n")

    index = edited_code(ZOH, cosmetic)
    assert index._source(ZOH)[0] != CodeIndex()._source(ZOH)[0]  # the edit took effect
    assert digests(index) == before


def test_the_fem_is_part_of_every_simulating_stage():
    before = digests(CodeIndex())
    index = edited_code("softrom.fem.solver", lambda t: t + "\nEXTRA = 2\n")
    assert changed(before, digests(index)) == {"simulate", "tpwl", "linear", "validate",
                                               "decay"}


def test_stage_keys_follow_the_code_through_their_inputs():
    config = load_config("tiny")
    graph = default_graph().for_config(config)
    base = {n: k.key for n, k in graph.keys(config).items()}
    index = edited_code(ZOH, lambda t: t.replace("E = scipy.linalg.expm(big * dt)",
                                             "E = scipy.linalg.expm(big * dt) * 1.0"))
    new = {n: k.key for n, k in graph.keys(config, code=index).items()}
    # tpwl's code changed, so everything downstream of it too; pod and koopman did not.
    assert {n for n in base if base[n] != new[n]} == {"tpwl", "discretize", "lqr", "linear",
                                                       "validate"}


def test_the_digest_cache_gives_a_fresh_parse_digest_and_follows_the_source(
        tmp_path, monkeypatch):
    from softrom.pipeline import keys

    modules = sorted({s.run.__module__ for s in STAGES})
    fresh = {m: CodeIndex().digest(m) for m in modules}
    cache = tmp_path / "cache" / "code-digests.json"
    assert {m: CodeIndex(cache=cache).digest(m) for m in modules} == fresh
    assert cache.is_file()

    parsed: list[str] = []
    real_parse = keys._parse

    def counting_parse(module, text, file):
        parsed.append(module)
        return real_parse(module, text, file)

    monkeypatch.setattr(keys, "_parse", counting_parse)
    # an unchanged file is never parsed again, and gives the digest of a fresh parse
    assert {m: CodeIndex(cache=cache).digest(m) for m in modules} == fresh
    assert parsed == []

    # a changed file is parsed again (it alone), and its digest is a fresh parse's
    def edit(text: str) -> str:
        return text.replace("E = scipy.linalg.expm(big * dt)",
                            "E = scipy.linalg.expm(big * dt) * 1.0")

    plain = CodeIndex()

    def source(name: str) -> tuple[str, str]:
        text, file = plain._source(name)
        return (edit(text) if name == ZOH else text), file

    edited = {m: CodeIndex(source, cache=cache).digest(m) for m in modules}
    assert parsed == [ZOH]
    assert edited == {m: CodeIndex(source).digest(m) for m in modules}
    assert edited["softrom.stages.tpwl"] != fresh["softrom.stages.tpwl"]
    assert edited["softrom.stages.koopman"] == fresh["softrom.stages.koopman"]
    # and back: the cache now holds the edited source, so the original is parsed again
    parsed.clear()
    assert {m: CodeIndex(cache=cache).digest(m) for m in modules} == fresh
    assert parsed == [ZOH]

    # a damaged cache file is only a slower start
    cache.write_text("{not json")
    assert {m: CodeIndex(cache=cache).digest(m) for m in modules} == fresh
    zoh_file = CodeIndex()._source(ZOH)[1]
    assert json.loads(cache.read_text())["files"][zoh_file]["digest"] == \
        CodeIndex().closure([ZOH])[ZOH]

    # another checkout's files (here: an entry of a file elsewhere) do not evict these; the
    # entries of files that are gone are dropped
    data = json.loads(cache.read_text())
    data["files"]["/nonexistent/softrom/core/zoh.py"] = data["files"][zoh_file]
    other = tmp_path / "elsewhere.py"
    other.write_text("")
    data["files"][str(other)] = data["files"][zoh_file]
    cache.write_text(json.dumps(data))
    edited_index = CodeIndex(source, cache=cache)
    edited_index.digest(ZOH)  # parses the edited text again: the cache is saved
    files = json.loads(cache.read_text())["files"]
    assert str(other) in files and "/nonexistent/softrom/core/zoh.py" not in files


def test_telling_a_submodule_from_a_name_imports_no_plain_module():
    import subprocess
    import sys

    code = ("import sys\nfrom softrom.pipeline.keys import _is_module\n"
            "print(_is_module('softrom.fem.model'), _is_module('softrom.fem.model.FEM'),\n"
            "      _is_module('softrom.fem.FEM'), _is_module('softrom.runtime.nothing'),\n"
            "      'softrom.fem.model' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "False", "False", "False", "False"]
