"""TPWL point selection on a small nonlinear system with exact linearisations."""

import numpy as np
import pytest
from softrom.stages import tpwl
from softrom.stages.discretize import zoh
from softrom.stages.errors import StageError

R = 2                      # reduced size; state x = [v; q]
DT = 0.01


def _forces(q):
    """A stiffening spring chain: f(q) = -k q - c q^3 (componentwise) + a constant load."""
    return -50.0 * q - 400.0 * q**3 + np.array([1.0, -0.5])


def _point(q, v):
    K = np.diag(50.0 + 1200.0 * q**2)               # -df/dq
    M = np.eye(R)
    D = 0.1 * M + 0.01 * K
    H = np.array([[1.0, 0.2], [0.0, 1.0]])
    A, B, d = tpwl.continuous_model(_forces(q), K, D, M, H, q)
    return tpwl.ReducedPoint(x=np.concatenate([v, q]), F=_forces(q), K=K, D=D, M=M, H=H,
                             A_c=A, B_c=B, d_c=d)


def _trajectory(n=600, seed=0, segments=2):
    """Fine-step trajectories of the nonlinear system (the 'stored snapshots')."""
    rng = np.random.default_rng(seed)
    xs, us, step_from = [], [], []
    offset = 0
    for _ in range(segments):
        u = np.repeat(rng.uniform(0, 40, size=(n // 20, 2)), 20, axis=0)
        u[:30] = 0.0                                  # a settling phase with zero input
        x = np.zeros((n + 1, 2 * R))
        for k in range(n):
            q, v = x[k, R:], x[k, :R]
            for _ in range(20):                       # fine explicit substeps
                a = _forces(q) - (0.1 + 0.01 * (50 + 1200 * q**2)) * v + \
                    np.array([[1.0, 0.2], [0.0, 1.0]]) @ u[k]
                v = v + DT / 20 * a
                q = q + DT / 20 * v
            x[k + 1] = np.concatenate([v, q])
        xs.append(x)
        us.append(u)
        step_from.append(offset + np.arange(n))
        offset += n + 1
    return np.vstack(xs), np.vstack(us), np.concatenate(step_from)


def _reference_selection(x, u, step_from, threshold, variant):
    """The algorithm written plainly, one step at a time (docs/method.md)."""
    states = [int(step_from[0])]
    models = [zoh(*(lambda p: (p.A_c, p.B_c, p.d_c))(_point(x[states[0], R:],
                                                             x[states[0], :R])), DT)]
    for j in range(u.shape[0]):
        if variant == "code" and not np.any(u[j] != 0):
            continue
        s = step_from[j]
        dist = [np.sum((x[s, R:] - x[p, R:]) ** 2) for p in states]
        A, B, d = models[int(np.argmin(dist))]
        pred = A @ x[s] + B @ u[j] + d
        e = np.linalg.norm(x[s + 1, :R] - pred[:R])
        if e > threshold:
            new = s + 1 if variant == "code" else s
            if new not in states:
                states.append(int(new))
                p = _point(x[new, R:], x[new, :R])
                models.append(zoh(p.A_c, p.B_c, p.d_c, DT))
    return states


def _model_at(x):
    return lambda i: _point(x[i, R:], x[i, :R])


@pytest.mark.parametrize("variant", ["code", "text"])
def test_selection_matches_plain_algorithm(variant):
    x, u, step_from = _trajectory()
    sel = tpwl.select_points(x, u, step_from, _model_at(x), dt=DT, threshold=0.05,
                             variant=variant, window=37)
    ref = _reference_selection(x, u, step_from, 0.05, variant)
    assert sel.states.tolist() == ref
    assert sel.states[0] == 0
    assert 5 < len(ref) < 300
    stats = sel.stats
    assert stats["n_points"] == len(ref)
    if variant == "code":
        assert stats["n_skipped"] == np.sum(~np.any(u != 0, axis=1)) > 0
    else:
        assert stats["n_skipped"] == 0
    # Every point after the first was added by an error above the threshold.
    assert np.sum(sel.errors > 0.05) >= len(ref) - 1
    assert stats["error_max"] > 0.05


def test_fewer_points_for_larger_threshold():
    x, u, step_from = _trajectory(n=400, segments=1)
    counts = [tpwl.select_points(x, u, step_from, _model_at(x), dt=DT, threshold=t).states.size
              for t in (0.02, 0.05, 0.2)]
    assert counts[0] > counts[1] > counts[2] >= 2


def test_threshold_selecting_nothing_is_clear():
    x, u, step_from = _trajectory(n=200, segments=1)
    with pytest.raises(StageError, match="tpwl.threshold.*no point beyond the first"):
        tpwl.select_points(x, u, step_from, _model_at(x), dt=DT, threshold=1e9)
    with pytest.raises(StageError, match="tpwl.variant"):
        tpwl.select_points(x, u, step_from, _model_at(x), dt=DT, threshold=1.0,
                           variant="paper")


def test_continuous_model_is_the_linearisation():
    q = np.array([0.1, -0.2])
    v = np.array([0.3, 0.1])
    p = _point(q, v)
    # At the point itself, A x + B u + d equals the true derivative (exact there).
    u = np.array([2.0, 3.0])
    x = np.concatenate([v, q])
    K = np.diag(50.0 + 1200.0 * q**2)
    true_a = _forces(q) - (0.1 * np.eye(2) + 0.01 * K) @ v + p.H @ u
    np.testing.assert_allclose(p.A_c @ x + p.B_c @ u + p.d_c, np.concatenate([true_a, v]),
                               rtol=1e-12)
    arrays = tpwl.stack_points([p, p])
    assert arrays["A_c"].shape == (2, 4, 4) and arrays["M"].shape == (2, 2)
    np.testing.assert_array_equal(tpwl.metric_weights(2), [0, 0, 1, 1])
