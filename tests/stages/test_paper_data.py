"""The reduced equilibrium linearisation against SOFA's (../shared/data/sofa)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.fixture(scope="module")
def paper():
    if not (DATA / "sofa" / "equilibrium_linearization.npz").is_file() or \
            not (DATA / "meshes" / "diamond.vtu").is_file():
        pytest.skip(f"reference data not found in {DATA.resolve()} (only in a developer "
                    f"checkout beside ../shared/data)")
    from softrom.pipeline.config import load_config

    cfg = load_config("diamond-paper", mesh=DATA / "meshes" / "diamond.vtu")
    return cfg, np.load(DATA / "sofa" / "pod_basis.npz"), \
        np.load(DATA / "sofa" / "equilibrium_linearization.npz")


def test_equilibrium_linearization_matches_sofa(paper):
    from softrom.stages.discretize import zoh
    from softrom.stages.simulate import equilibrium, make_fem
    from softrom.stages.tpwl import reduce_linearization

    cfg, basis, ref = paper
    model = make_fem(cfg.robot)
    q_eq = equilibrium(model)
    # docs/fem.md: node 1354 at t = 2 s under gravity (settled to ~1e-7 mm by then).
    np.testing.assert_allclose(q_eq.reshape(-1, 3)[1354],
                               [-5.61416614, 1.48867085, 114.99146841], atol=2e-6)
    U, q_ref = basis["U"], basis["q_ref"]
    p = reduce_linearization(model.linearize(q_eq), U, q_eq, np.zeros_like(q_eq), q_ref)
    r = U.shape[1]

    def rel(a, b):
        return np.linalg.norm(a - b) / np.linalg.norm(b)

    assert rel(p.x[r:], ref["q"]) < 1e-5
    assert rel(p.K, ref["K"]) < 1e-8
    assert rel(p.D, ref["D"]) < 1e-8
    assert rel(p.M, ref["M"]) < 1e-12
    assert rel(p.H, ref["H"]) < 1e-5
    assert rel(p.A_c, ref["A_c"]) < 1e-8
    assert rel(p.B_c, ref["B_c"]) < 1e-5
    assert rel(p.d_c, ref["d_c"]) < 1e-4
    # At an equilibrium the reduced force is (nearly) zero, in both.
    assert np.linalg.norm(p.F) < 1e-3 and np.linalg.norm(ref["f"]) < 1e-3
    # Stiff spectrum as docs/method.md says: -10 ... -7e5.
    lam = np.linalg.eigvals(p.A_c).real
    assert -8e5 < lam.min() < -6e5 and -11 < lam.max() < -9
    # And the discrete model at 0.01 s predicts SOFA's recorded next state from its state.
    Ad, Bd, dd = zoh(p.A_c, p.B_c, p.d_c, 0.01)
    x = np.concatenate([ref["v"], ref["q"]])
    pred = Ad @ x + Bd @ ref["u"] + dd
    assert np.linalg.norm(pred[r:] - ref["q+"]) < 1e-3 * max(1.0, np.linalg.norm(ref["q+"]))
