"""The artifact contract: every stage's declaration, the writer's checks, the generated docs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from softrom.core.artifacts import (
    BEGIN,
    CONTRACTS,
    END,
    ArtifactContract,
    ContractError,
    Dataset,
    markdown_table,
)
from softrom.pipeline.config import load_config
from softrom.pipeline.graph import Graph, StageFailed, run
from softrom.runtime.loader import SAME_CONTRACT
from softrom.stages import STAGES
from softrom.stages.base import Stage, StageContext
from softrom.stages.koopman import LOG_STAGE as KOOPMAN_LOG
from softrom.stages.lqr import STAGE as LQR
from softrom.stages.ssm import LOG_STAGE as SSM_LOG
from softrom.store import Store

ROOT = Path(__file__).resolve().parents[2]


def test_every_stage_writes_its_declared_contract():
    stages = {s.name: s for s in STAGES}
    # plant writes what ecsw's contract declares (the runtime reads it as one)
    assert set(stages) == set(CONTRACTS) | set(SAME_CONTRACT)
    for stage in (*STAGES, KOOPMAN_LOG, SSM_LOG):
        if stage.name in SAME_CONTRACT:
            assert stage.outputs == replace(CONTRACTS[SAME_CONTRACT[stage.name]],
                                            stage=stage.name)
        else:
            assert stage.outputs is CONTRACTS[stage.name]
    with pytest.raises(ValueError, match=r"stage 'tpwl': its outputs are the contract of 'pod'"):
        Stage("tpwl", LQR.run, outputs=CONTRACTS["pod"])


def test_design_doc_lists_exactly_the_declared_datasets():
    text = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
    table = text.split(BEGIN, 1)[1].split(END, 1)[0].lstrip("\n")
    assert table == markdown_table(), "docs/design.md is out of date: run `make docs`"
    rows = [line.split(" | ") for line in table.splitlines()[2:]]
    declared = [(c.stage, d.name) for c in CONTRACTS.values() for d in c.datasets]
    listed, stage = [], None
    for row in rows:
        stage = row[0].strip("| `").split("`")[0] or stage
        if row[2] != "attr" and not row[2].startswith("attr of"):
            listed.append((stage, row[1].strip("`")))
    assert listed == declared
    assert ("lqr", "gain") in listed and ("discretize", "dt_{dt}/A") in listed


@pytest.fixture()
def lqr_ctx(tmp_path):
    """A context of the ``lqr`` stage writing into a fresh (unpublished) artifact."""
    writer = Store(tmp_path / "store").begin("lqr", "0" * 64)
    ctx = StageContext(LQR, "0" * 64, None, {}, {}, writer, None, None, None, lambda _: None)
    yield ctx, writer
    writer.abort()


def test_writing_an_undeclared_dataset_names_it(lqr_ctx):
    ctx, _ = lqr_ctx
    with pytest.raises(ContractError,
                       match=r"lqr: dataset 'gains' is not declared in the lqr artifact contract"
                             r".*declares gain, Q, R"):
        ctx.write("gains", np.zeros((5, 4, 46)), units="mN per state unit")


def test_writing_a_declared_dataset_wrongly_names_the_declaration(lqr_ctx):
    ctx, _ = lqr_ctx
    with pytest.raises(ContractError, match=r"lqr/gain: has 2 dimension\(s\) \(4, 46\), the "
                                            r"contract declares \(N, m, 2r\)"):
        ctx.write("gain", np.zeros((4, 46)), units="mN per state unit")
    with pytest.raises(ContractError, match=r"lqr/Q: has length 3 along axis 0, the contract "
                                            r"declares \(6, 6\)"):
        ctx.write("Q", np.eye(3), units="1/mm^2")
    with pytest.raises(ContractError, match=r"lqr/R: has units '1/mN', the contract declares "
                                            r"'1/mN\^2'"):
        ctx.write("R", np.eye(4), units="1/mN")
    with pytest.raises(ContractError, match=r"lqr/R: the lqr artifact is data.h5, not data.zarr"):
        ctx.write_zarr("R", np.eye(4), units="1/mN^2")


def test_written_datasets_carry_the_declared_description(tmp_path):
    from softrom.stages.discretize import STAGE as DISCRETIZE
    from softrom.stages.ssm import STAGE as SSM

    store = Store(tmp_path / "store")
    for stage, path, data, units, description in (
            (DISCRETIZE, "dt_0.05/B", np.zeros((3, 4, 2)), "1/kg s",
             "ZOH input matrices at 0.05 s"),
            (SSM, "B", np.zeros((2, 4)), "1/(s kPa)", "input matrix (r, m), u in kPa")):
        writer = store.begin(stage.name, "1" * 64)
        ctx = StageContext(stage, "1" * 64, None, {}, {}, writer, None, None, None, print)
        ctx.write(path, data, units=units)
        writer.close()
        with h5py.File(writer.dir / "data.h5") as f:
            assert dict(f[path].attrs) == {"units": units, "description": description}
        writer.abort()


def test_a_declared_dataset_missing_at_publish_is_an_error(lqr_ctx):
    ctx, _ = lqr_ctx
    ctx.write("gain", np.zeros((5, 4, 46)), units="mN per state unit")
    ctx.write("Q", np.eye(6), units="1/mm^2")
    with pytest.raises(ContractError, match=r"lqr: the artifact lacks what its contract "
                                            r"declares: dataset 'R', attribute 'dt'$"):
        ctx.check_outputs()
    ctx.write("R", np.eye(4), units="1/mN^2")
    ctx.attrs["dt"] = 0.01
    ctx.check_outputs()


def test_the_engine_publishes_nothing_that_breaks_its_contract(tmp_path):
    contract = ArtifactContract("first", (Dataset("x", ("n",), "mm", "x (n,)"),
                                          Dataset("grp_{i}/y", ("n",), "mm", "y of group {i}")))

    def half(ctx):
        ctx.write("x", [1.0, 2.0], units="mm")

    graph = Graph([Stage("first", half, outputs=contract)])
    (tmp_path / "toy.toml").write_text("")
    store = Store(tmp_path / "store")
    with pytest.raises(StageFailed, match=r"first.*lacks what its contract declares: "
                                          r"dataset 'grp_\{i\}/y'"):
        run(load_config(tmp_path / "toy.toml", graph=graph), store, graph=graph)
    assert not [p for p in (store.root / "first").iterdir() if not p.name.startswith(".")]


def test_a_stage_without_a_contract_cannot_write(tmp_path):
    writer = Store(tmp_path / "store").begin("bare", "2" * 64)
    ctx = StageContext(Stage("bare", print), "2" * 64, None, {}, {}, writer, None, None, None,
                       print)
    with pytest.raises(ContractError, match=r"stage 'bare' declares no outputs"):
        ctx.write("x", [1.0], units="1")
    writer.abort()


def test_rate_group_attributes_are_checked_per_group():
    c = CONTRACTS["discretize"]
    paths = [f"dt_{h}/{k}" for h in ("0.05", "0.01") for k in "ABd"]
    assert c.missing(paths, {"": set(), "dt_0.05": {"dt"}, "dt_0.01": {"dt"}}) == []
    assert c.missing(paths, {"": set(), "dt_0.05": {"dt"}, "dt_0.01": set()}) == [
        "attribute 'dt' of group 'dt_0.01'"]
    assert c.missing(paths[:3], {"": set(), "dt_0.05": {"dt"}}) == []
    assert c.missing([], {"": set()}) == ["dataset 'dt_{dt}/A'", "dataset 'dt_{dt}/B'",
                                          "dataset 'dt_{dt}/d'", "group 'dt_{dt}'"]
