"""The README's "bring your own robot" config is a working example: it builds a model."""

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from softrom.pipeline.cli import main
from softrom.store import Store

REPO = Path(__file__).resolve().parents[1]
FINGER = REPO.parent / "shared" / "data" / "meshes" / "finger.vtk"


def _readme_config() -> str:
    text = (REPO / "README.md").read_text()
    block = re.search(r"```toml\n(# my-finger\.toml.*?)```", text, re.S)
    assert block, "README lost its worked robot config"
    return block.group(1)


@pytest.mark.skipif(not FINGER.exists(), reason=f"reference mesh not found: {FINGER}")
def test_readme_finger_config_builds_a_model(tmp_path):
    shutil.copy(FINGER, tmp_path / "finger.vtk")
    (tmp_path / "my-finger.toml").write_text(_readme_config())
    store = tmp_path / "store"
    res = CliRunner().invoke(main, ["run", "--config", str(tmp_path / "my-finger.toml"),
                                    "--store", str(store), "--quiet"])
    assert res.exit_code == 0, res.output
    s = Store(store)
    keys = s.resolve("my-finger")
    r = s.open("pod", keys["pod"]).h5()["basis"].shape[1]
    assert 3 <= r <= 20
    val = s.open("validate", keys["validate"]).h5()
    travel = np.ptp(val["ee_fem"][()], axis=0).max()
    # The tendon swings the tip by centimetres; the ROM follows it to a few percent.
    assert travel > 20.0
    assert val.attrs["rms_mm"] < 0.1 * travel
