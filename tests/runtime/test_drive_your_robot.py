"""The README's "Drive your robot" loop runs as written, against a simulated robot.

The model is the tiny config's TPWL model (built once for the module); the robot is its FEM,
settled at rest first, measured in positions only; the snippet's own I/O functions read its
measured nodes and step it.
"""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

REPO = Path(__file__).resolve().parents[2]
STEPS = 200


def readme_snippet() -> str:
    text = (REPO / "README.md").read_text()
    section = re.search(r"## Drive your robot\n(.*?)\n## ", text, re.S)
    assert section, "README lost its 'Drive your robot' section"
    code = re.search(r"```python\n(.*?)```", section.group(1), re.S)
    assert code, "the 'Drive your robot' section has no Python block"
    return code.group(1)


def test_the_loop_is_at_most_twenty_lines_of_softrom_runtime():
    code = readme_snippet()
    assert len(code.strip().splitlines()) <= 20
    imports = re.findall(r"^from (\S+) import", code, re.M)
    assert imports == ["softrom.runtime"]


def test_every_name_the_readme_imports_from_softrom_runtime_is_exported():
    import softrom.runtime as runtime

    text = (REPO / "README.md").read_text() + (REPO / "runtime" / "README.md").read_text()
    names = set()
    for block in re.findall(r"from softrom\.runtime import \(?([^)\n]*(?:\n[^)\n]*)*?)\)?\n",
                            text):
        names |= {n.strip() for n in block.replace("\n", ",").split(",") if n.strip()}
    assert {"controller_for", "load", "make_task", "FEMPlant"} <= names
    for name in names:
        assert name in runtime.__all__, name
        assert getattr(runtime, name) is not None


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    from softrom.pipeline.cli import main

    root = tmp_path_factory.mktemp("drive") / "store"
    res = CliRunner().invoke(main, ["run", "lqr", "--config", "tiny", "--store", str(root),
                                    "--jobs", "2", "--quiet"])
    assert res.exit_code == 0, res.output
    return root


def test_the_readme_loop_drives_the_tiny_robot(store):
    from softrom.fem import FEM
    from softrom.pipeline.config import load_config
    from softrom.runtime import FEMPlant

    robot = load_config("tiny").robot
    plant = FEMPlant(FEM(robot), robot.measured_nodes, robot.end_effector, 0.1, 0)
    for _ in range(100):                     # at rest when the user starts
        plant.step(np.zeros(4))
    k_nodes = len(robot.measured_nodes)
    log = {"u": [], "tip": []}

    def read_markers():
        return plant.measure()[3 * k_nodes:].reshape(k_nodes, 3)

    def write_motors(u):
        log["u"].append(np.array(u))
        log["tip"].append(plant.end_effector()[3:5])
        plant.step(u)

    def running():
        return len(log["u"]) < STEPS

    code = readme_snippet().replace('"artifacts", "diamond-paper"', f'"{store}", "tiny"')
    out = io.StringIO()
    scope = {"read_markers": read_markers, "write_motors": write_motors, "running": running}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "<README.md: Drive your robot>", "exec"), scope)
    ctrl = scope["ctrl"]
    u = np.array(log["u"])
    assert u.shape == (STEPS + 1, 4)         # the loop's inputs, then the safe ones
    assert np.all(u >= ctrl.u_min) and np.all(u <= ctrl.u_max) and np.all(np.isfinite(u))
    np.testing.assert_array_equal(u[-1], np.zeros(4))      # on_stale = "zero"
    assert ctrl.inputs == ("A", "B", "C", "D") and ctrl.n_measured == 5
    assert ctrl.stats.calls == STEPS and ctrl.stats.rejected == 0
    assert ctrl.stats.replans >= 5
    assert out.getvalue().splitlines()[0] == ("('A', 'B', 'C', 'D') [0. 0. 0. 0.] "
                                              "[6000. 6000. 6000. 6000.] 5")
    # The robot was moved along the figure-8: the tip left its rest position by millimetres.
    tip = np.array(log["tip"])
    assert np.ptp(tip[:STEPS], axis=0).max() > 2.0
    assert np.max(u[:STEPS]) > 100.0
