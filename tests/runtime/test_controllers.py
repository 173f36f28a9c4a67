"""The controller registry: one entry per controller, its colour and label in the plots."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.colors as mcolors  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from softrom.runtime.closed_loop import Run  # noqa: E402
from softrom.runtime.controller import Controller, ControllerBase  # noqa: E402
from softrom.runtime.controllers import (  # noqa: E402
    BOX_COLOUR,
    CONTROLLERS,
    ControllerSpec,
)
from softrom.runtime.experiment import build_controller  # noqa: E402
from softrom.runtime.plots import plot_comparison, style  # noqa: E402
from softrom.runtime.settings import ControlSettings  # noqa: E402
from softrom.runtime.ssmr import SSMRController  # noqa: E402
from softrom.runtime.tasks import make_task  # noqa: E402


def test_the_registry_holds_the_controllers_in_the_papers_order_then_ssmr_hrom_and_arx():
    assert tuple(CONTROLLERS) == ("rompc", "koopman", "tpwl", "ssmr", "hrom", "arx")
    assert [s.label for s in CONTROLLERS.values()] == ["ROMPC", "Koopman", "TPWL + SCP", "SSMR",
                                                       "HROM + SCP", "ARX"]
    assert CONTROLLERS["tpwl"].model_stages == ("pod", "tpwl", "discretize", "lqr")
    assert CONTROLLERS["ssmr"].model_stages == ("pod", "ssm")
    assert CONTROLLERS["arx"].model_stages == ("arx",)
    assert CONTROLLERS["hrom"].model_stages == ("pod", "simulate", "ecsw")
    # The SSMR controller is built on the public base, as the others.
    assert issubclass(SSMRController, ControllerBase)


def test_every_colour_is_distinct_and_none_is_the_boxs():
    rgb = [mcolors.to_rgb(s.colour) for s in CONTROLLERS.values()] + [mcolors.to_rgb(BOX_COLOUR)]
    assert len(set(rgb)) == len(rgb)
    spec = CONTROLLERS["tpwl"]
    for colour in (spec.colour, BOX_COLOUR):
        with pytest.raises(ValueError, match=r"colour .* give it a colour of its own"):
            CONTROLLERS.register(ControllerSpec("other", "Other", colour, spec.model_stages,
                                                spec.load, spec.make))
    with pytest.raises(ValueError, match="'tpwl' is registered already"):
        CONTROLLERS.register(spec)
    assert "other" not in CONTROLLERS


def test_an_unknown_controller_names_the_known_ones(tmp_path):
    with pytest.raises(ValueError, match=r"unknown controller 'lqg'; known: rompc, koopman, "
                                         r"tpwl, ssmr"):
        build_controller("lqg", tmp_path, "toy", ControlSettings(), make_task("figure8"))


class _Hold(ControllerBase):
    """A constant input after the settling: the smallest :class:`Controller`."""

    name = "hold"

    def __init__(self, settings, reference, n_inputs, u):
        super().__init__(settings, reference, n_inputs)
        self.u = np.asarray(u, dtype=float)

    @property
    def estimate(self):
        return np.zeros(0)

    def reset(self):
        self.calls, self.plans = [], []

    def __call__(self, t, y):
        return self.u if self._tick(t) >= self._start_tick else np.zeros(self.m)


def test_a_minimal_controller_is_a_controller():
    assert isinstance(_Hold(ControlSettings(), make_task("figure8"), 2, [1.0, 2.0]), Controller)


def _run(kind, offset):
    s = ControlSettings(duration=4.0)
    t = np.arange(401) * 0.01
    ref = make_task("figure8")
    z = np.zeros((t.size, 6))
    z[:, 3:5] = ref(t) + offset
    return Run(kind, t, z, z, np.zeros((t.size, 4)), ref(t), [], [], 1.0, s)


def test_the_comparison_plot_draws_each_controller_in_its_colour_and_the_box(tmp_path,
                                                                             monkeypatch):
    drawn = {}

    def record(fig, *args, **kwargs):
        for line in fig.axes[0].get_lines():
            drawn[line.get_label()] = (mcolors.to_rgb(line.get_color()), line.get_linestyle())

    monkeypatch.setattr(Figure, "savefig", record)
    runs = {kind: _run(kind, 0.1 * i) for i, kind in enumerate(CONTROLLERS)}
    plot_comparison(runs, tmp_path / "c.png")
    for kind, spec in CONTROLLERS.items():
        assert drawn[spec.label][0] == mcolors.to_rgb(spec.colour)
        assert style(kind) == (spec.colour, spec.label)
    assert drawn["constraint box"] == (mcolors.to_rgb(BOX_COLOUR), "--")
    colours = [c for c, _ in drawn.values() if c != mcolors.to_rgb("k")]
    assert len(set(colours)) == len(CONTROLLERS) + 1
