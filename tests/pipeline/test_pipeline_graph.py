"""Stage graph and cache: keys, exactly-the-right re-runs, failures, resumable chunks."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import toy_stages
import zarr
from pipeline_testutil import contents, edited_code
from softrom.core.artifacts import ArtifactContract, Dataset
from softrom.core.schema import PathField
from softrom.pipeline.config import load_config
from softrom.pipeline.graph import Graph, GraphError, StageFailed, rerun, run
from softrom.stages.base import Stage
from softrom.store import Store

ALL = {"source", "segments", "reduce", "side", "final"}


def ran(results) -> set[str]:
    return {r.stage for r in results if r.status == "ran"}


def config_with(tmp_path, text: str, name: str = "toy"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_config(path, graph=Graph(toy_stages.NOISY))


BASE = "[source]\nn = 23\n[segments]\nchunk_steps = 5\n"


def test_graph_declaration_errors():
    def nothing(ctx):
        pass

    with pytest.raises(GraphError, match="unknown input stage 'b'"):
        Graph([Stage("a", nothing, inputs=("b",))])
    with pytest.raises(GraphError, match="cycle among: a, b"):
        Graph([Stage("a", nothing, inputs=("b",)), Stage("b", nothing, inputs=("a",))])
    with pytest.raises(GraphError, match="declared twice"):
        Graph([Stage("a", nothing), Stage("a", nothing)])
    graph = Graph(toy_stages.STAGES)
    assert [s.name for s in graph.order(["reduce"])] == ["source", "segments", "reduce"]
    assert graph.descendants("segments") == {"reduce", "final"}
    with pytest.raises(GraphError, match="unknown stage 'nope'"):
        graph.order(["nope"])


def test_parameter_change_reruns_exactly_the_stage_and_its_descendants(tmp_path):
    graph, store = Graph(toy_stages.STAGES), Store(tmp_path / "store")
    base = config_with(tmp_path, BASE)
    assert ran(run(base, store, graph=graph)) == ALL
    assert ran(run(base, store, graph=graph)) == set()

    # [reduce] feeds reduce -> final; nothing upstream or on the side branch re-runs
    changed = config_with(tmp_path, BASE + "[reduce]\nscale = 0.25\n")
    assert ran(run(changed, store, graph=graph)) == {"reduce", "final"}
    # [side] feeds side -> final
    changed2 = config_with(tmp_path, BASE + "[reduce]\nscale = 0.25\n[side]\noffset = 7\n")
    assert ran(run(changed2, store, graph=graph)) == {"side", "final"}
    # the source table is at the root: everything re-runs
    changed3 = config_with(tmp_path, BASE.replace("23", "24"))
    assert ran(run(changed3, store, graph=graph)) == ALL
    # and back: every artifact of the original parameters is still there
    assert ran(run(base, store, graph=graph)) == set()
    # an explicitly equal value (here the default, written out) is the same key
    same = config_with(tmp_path, BASE + "[final]\nweight = 100\n")
    assert ran(run(same, store, graph=graph)) == set()


def test_code_change_reruns_the_stages_that_run_it(tmp_path):
    store, config = Store(tmp_path / "store"), config_with(tmp_path, BASE)
    graph = Graph(toy_stages.STAGES)
    run(config, store, graph=graph)
    docs = edited_code("toy_stages", lambda t: t.replace('"""One chunk of the toy simulation',
                                                     '"""One chunk (reworded)'))
    assert ran(run(config, store, graph=graph, code=docs)) == set()
    body = edited_code("toy_stages", lambda t: t.replace("u.sum(axis=1) +", "u.sum(axis=1) * 1 +"))
    # every toy stage lives in the module that changed
    assert ran(run(config, store, graph=graph, code=body)) == ALL


def test_selected_stages_run_with_their_ancestors_only(tmp_path):
    store, config = Store(tmp_path / "store"), config_with(tmp_path, BASE)
    results = run(config, store, ["side"], graph=Graph(toy_stages.STAGES))
    assert [r.stage for r in results] == ["source", "side"]
    assert set(store.read_ref(config.ref_name)["stages"]) == {"source", "side"}
    run(config, store, graph=Graph(toy_stages.STAGES))
    assert set(store.read_ref(config.ref_name)["stages"]) == ALL


def test_artifacts_are_plain_hdf5_and_zarr_with_units(tmp_path):
    store, config = Store(tmp_path / "store"), config_with(tmp_path, BASE)
    run(config, store, graph=Graph(toy_stages.STAGES))
    keys = store.resolve(config.ref_name)
    src = store.artifact_dir("source", keys["source"])
    with h5py.File(src / "data.h5", "r") as f:
        u = f["u"][...]
        assert f["u"].attrs["units"] == "mN" and "toy input" in f["u"].attrs["description"]
        assert f.attrs["seed"] == config["source"]["seed"] == 1234
    expected = np.random.default_rng(config["source"]["seed"]).uniform(0, 6000, (23, 2))
    np.testing.assert_array_equal(u, expected)
    seg = zarr.open_group(str(store.artifact_dir("segments", keys["segments"]) / "data.zarr"),
                          mode="r")
    x = seg["x"][...]
    assert seg["x"].attrs["units"] == "mm"
    # chunked cumulative sums of 5 rows, exactly
    np.testing.assert_array_equal(x[5:10], np.cumsum(expected[5:10], axis=0))
    manifest = store.manifest("segments", keys["segments"])
    for field in ("schema_version", "stage", "code_digest", "parameters", "inputs",
                  "package_version", "git_commit", "created_at", "wall_time_s", "config",
                  "config_digest", "files"):
        assert field in manifest
    assert manifest["inputs"] == {"source": keys["source"]}
    assert manifest["parameters"] == {"segments": config["segments"]}
    assert manifest["config"] == str(config.path)
    assert manifest["config_digest"] == config.digest
    assert all(set(v) == {"sha256", "size", "mtime_ns"} for v in manifest["files"].values())
    assert "data.zarr/x/zarr.json" in manifest["files"]


def test_identical_inputs_give_byte_identical_artifacts(tmp_path):
    config = config_with(tmp_path, BASE)
    a, b = Store(tmp_path / "a"), Store(tmp_path / "b")
    run(config, a, graph=Graph(toy_stages.STAGES))
    run(config, b, graph=Graph(toy_stages.STAGES))
    for stage, key in a.resolve(config.ref_name).items():
        assert contents(a.manifest(stage, key)) == contents(b.manifest(stage, key))


def test_failed_stage_leaves_no_artifact_and_resumes_from_finished_chunks(
        tmp_path, monkeypatch):
    graph, store = Graph(toy_stages.STAGES), Store(tmp_path / "store")
    config = config_with(tmp_path, BASE)
    log = tmp_path / "chunks.log"
    monkeypatch.setenv("TOY_LOG", str(log))
    monkeypatch.setenv("TOY_FAIL_AT", "segment-0003")
    with pytest.raises(StageFailed, match="stage 'segments' failed: RuntimeError: toy failure"):
        run(config, store, graph=graph)
    key = graph.keys(config)["segments"].key
    assert not store.exists("segments", key)
    assert not list((store.root / "segments").glob(".tmp-*"))
    assert store.chunk_area("segments", key).names() == [f"segment-{i:04d}" for i in range(3)]
    assert set(store.read_ref(config.ref_name)["stages"]) == {"source"}

    monkeypatch.delenv("TOY_FAIL_AT")
    log.write_text("")
    results = run(config, store, graph=graph)
    assert {r.stage: r.status for r in results}["source"] == "cached"
    assert log.read_text().split() == ["segment-0003", "segment-0004"]
    assert not store.chunk_area("segments", key).path.exists()  # cleared once published
    # resuming gave the same bytes as an uninterrupted run
    fresh = Store(tmp_path / "fresh")
    run(config, fresh, graph=graph)
    assert contents(fresh.manifest("segments", key)) == contents(store.manifest("segments", key))


def test_rerun_detects_a_non_reproducible_stage(tmp_path):
    graph, store = Graph(toy_stages.NOISY), Store(tmp_path / "store")
    config = config_with(tmp_path, BASE)
    run(config, store, graph=graph)
    before = sorted(p.relative_to(store.root) for p in store.root.rglob("*"))
    results = {r.stage: r for r in rerun(config, store, graph=graph)}
    assert results["noisy"].status == "differs" and results["noisy"].differences == ["data.h5"]
    assert all(r.status == "same" for name, r in results.items() if name != "noisy")
    after = sorted(p.relative_to(store.root) for p in store.root.rglob("*"))
    assert before == after  # nothing published, nothing left behind


def test_missing_robot_table_is_a_config_error_before_anything_runs(tmp_path):
    from softrom.pipeline.config import ConfigError

    def nothing(ctx):
        ctx.write("x", [1.0], units="1", description="x")

    graph = Graph([Stage("first", nothing), Stage("needs_robot", nothing, inputs=("first",),
                                                  uses=("robot",))])
    store = Store(tmp_path / "store")
    (tmp_path / "toy.toml").write_text("")
    with pytest.raises(ConfigError, match=r"robot: missing table \(toy.toml\)"):
        run(load_config(tmp_path / "toy.toml", graph=graph), store, graph=graph)
    assert not store.root.exists()


def test_progress_bars_and_events_reach_the_caller(tmp_path):
    bars: list[dict] = []

    class Bar:
        def __init__(self, total, desc):
            self.record = {"total": total, "desc": desc, "done": 0, "closed": False}
            bars.append(self.record)

        def update(self, n=1):
            self.record["done"] += n

        def close(self):
            self.record["closed"] = True

    events: list[tuple[str, str]] = []

    def on_event(kind, info):
        events.append((kind, info["result"].stage if kind == "done" else info.get("stage", "")))

    run(config_with(tmp_path, BASE), Store(tmp_path / "s"), graph=Graph(toy_stages.STAGES),
        progress=lambda total=None, desc="": Bar(total, desc), on_event=on_event)
    assert bars == [{"total": 5, "desc": "segments", "done": 5, "closed": True}]
    order = ["source", "segments", "reduce", "side", "final"]
    assert [s for kind, s in events if kind == "start"] == order
    assert [s for kind, s in events if kind == "done"] == order


def test_a_missing_parameter_file_is_a_config_error_naming_the_stage(tmp_path):
    from softrom.pipeline.config import ConfigError

    def nothing(ctx):
        pass

    graph = Graph([Stage("csv", nothing, table={"file": PathField("gone.csv", help="a file")})])
    (tmp_path / "toy.toml").write_text("")
    with pytest.raises(ConfigError, match="csv: parameters of stage 'csv': parameter file not "
                                          "found: .*gone.csv"):
        run(load_config(tmp_path / "toy.toml", graph=graph), Store(tmp_path / "s"), graph=graph)


def test_explain_says_what_changed_and_never_built_is_missing(tmp_path):
    graph, store = Graph(toy_stages.STAGES), Store(tmp_path / "store")
    base = config_with(tmp_path, BASE)
    # another config's artifacts in the store do not make this one's stages stale
    other = config_with(tmp_path, BASE.replace("23", "24") + "[model]\nname = \"other\"\n",
                        name="other")
    run(other, store, graph=graph)
    assert graph.previous(base, store) == {} and graph.explain(base, store) == {}

    run(base, store, graph=graph)
    assert graph.explain(base, store) == {}
    old = {n: k.key for n, k in graph.keys(base).items()}
    changed = config_with(tmp_path, BASE + "[reduce]\nscale = 0.25\n[side]\noffset = 7\n")
    new = {n: k.key for n, k in graph.keys(changed).items()}
    assert graph.explain(changed, store) == {
        "reduce": ["reduce.scale: 5e-05 → 0.25"],
        "side": ["side.offset: 200.0 → 7.0"],
        "final": [f"input reduce changed: key {old['reduce'][:12]} → {new['reduce'][:12]}",
                  f"input side changed: key {old['side'][:12]} → {new['side'][:12]}"]}

    # a changed line of code is named by its module (manifests keep per-module digests)
    body = edited_code("toy_stages", lambda t: t.replace("u.sum(axis=1) +",
                                                         "u.sum(axis=1) * 1 +"))
    why = graph.explain(base, store, graph.keys(base, code=body))
    assert set(why) == ALL
    assert why["source"] == ["code of toy_stages changed"]
    assert why["segments"][0] == "code of toy_stages changed"
    assert why["segments"][1].startswith("input source changed: key ")

    # the ref is updated by a partial run; the older artifacts of this config still count
    run(changed, store, ["reduce"], graph=graph)
    assert set(store.read_ref(changed.ref_name)["stages"]) == {"source", "segments", "reduce"}
    assert graph.previous(changed, store)["side"] == old["side"]
    assert set(graph.explain(changed, store)) == {"side", "final"}


def test_explain_names_an_input_file_by_path_and_digest(tmp_path):
    def nothing(ctx):
        ctx.write("x", [1.0], units="1")

    outputs = ArtifactContract("csv", (Dataset("x", ("n",), "1", "x"),))
    graph = Graph([Stage("csv", nothing, table={"file": PathField("in.csv", help="a file")},
                         outputs=outputs)])
    data = tmp_path / "in.csv"
    data.write_text("t,x\n0,1\n")
    (tmp_path / "toy.toml").write_text("[model]\nname = \"files\"\n")
    config = load_config(tmp_path / "toy.toml", graph=graph)
    store = Store(tmp_path / "s")
    run(config, store, graph=graph)
    before = graph.keys(config)["csv"].parameters["csv"]["file"]["sha256"]
    data.write_text("t,x\n0,2\n")
    after = graph.keys(config)["csv"].parameters["csv"]["file"]["sha256"]
    assert graph.explain(config, store) == {
        "csv": [f"input file csv.file ({data}): sha256 {before[:8]} → {after[:8]}"]}
