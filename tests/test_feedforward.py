"""Trajectory generator: vectorised == stepwise, bumpless model swap, consistent references,
default model identified from the virtual driver (cached)."""

from __future__ import annotations

import numpy as np
import pytest

from services.assistance.feedforward import (ALL_OUTPUTS, STATE_NAMES, TrajectoryGenerator, default_model,
                                             previewed_curvature)
from services.errors import InputError
from services.identification.oe import OEModel, coeffs_from_numerators, identify, sections_from_denominator
from services.road.tracks import get_track

DT = 0.01


def _model(den, scale=1.0, outputs=ALL_OUTPUTS):
    """A model with a given denominator and DC-consistent numerators (all strictly proper)."""
    den = np.asarray(den, float)
    n = den.size - 1
    secs = sections_from_denominator(den)
    rng = np.random.default_rng(n)
    nums = rng.uniform(-1, 1, (len(outputs), n)) * scale
    nums[:, -1] = np.abs(nums[:, -1]) + 0.5
    m = OEModel(outputs=tuple(outputs), sections=secs, coeffs=coeffs_from_numerators(secs, nums), dt=DT)
    m.sigma = {o: 0.1 for o in outputs}
    return m


@pytest.fixture(scope="module")
def curvature():
    tr = get_track("circuit")
    s = np.arange(0, tr.length, 18.0 * DT)
    return tr.curvature_at(s)


M2 = _model(np.polymul([1, 0.78], [1, 4.71]))
M4 = _model(np.polymul([1, 1.0, 8.0], [1, 0.5, 0.1]), scale=2.0)


@pytest.mark.parametrize("consistent", [False, True])
@pytest.mark.parametrize("model", [M2, M4], ids=["order2", "order4"])
def test_run_equals_step(model, consistent, curvature):
    g1 = TrajectoryGenerator(model, DT, alpha_ant=0.5, consistent=consistent)
    g2 = TrajectoryGenerator(model, DT, alpha_ant=0.5, consistent=consistent)
    R = g1.run(curvature)
    S = [g2.step(c) for c in curvature]
    X = np.array([s.x_ref for s in S])
    G = np.array([s.gamma_ref for s in S])
    scale = np.max(np.abs(X), axis=0)
    assert np.max(np.abs(R.x_ref - X) / scale) < 1e-12
    assert np.max(np.abs(R.gamma_ref - G)) < 1e-12 * np.max(np.abs(G))
    assert np.allclose(R.gamma_a_ref, 0.5 * R.gamma_ref, rtol=0, atol=0)
    # a run continues from the state where steps left it, and vice versa
    g3 = TrajectoryGenerator(model, DT, consistent=consistent)
    a = g3.run(curvature[:500])
    b = [g3.step(c) for c in curvature[500:700]]
    c = g3.run(curvature[700:])
    X3 = np.vstack([a.x_ref, [r.x_ref for r in b], c.x_ref])
    assert np.max(np.abs(X3 - X) / scale) < 1e-12


def test_outputs_follow_the_model(curvature):
    """From rest the generator reproduces the model's own FOH simulation."""
    g = TrajectoryGenerator(M4, DT, start="rest")
    R = g.run(curvature)
    Y = M4.simulate(curvature)
    assert np.allclose(R.gamma_ref, Y[:, 0], atol=1e-10 * np.max(np.abs(Y[:, 0])))
    assert np.allclose(R.x_ref, Y[:, 1:], atol=1e-10 * np.max(np.abs(Y)))


def test_steady_start_has_no_transient():
    g = TrajectoryGenerator(M2, DT, start="steady")
    R = g.run(np.full(300, 0.01))
    assert np.allclose(R.x_ref, R.x_ref[0], rtol=1e-9, atol=1e-12)
    assert abs(R.gamma_ref[0] - M2.dc_gain("driver_torque") * 0.01) < 1e-9


@pytest.mark.parametrize("consistent", [False, True])
def test_bumpless_swap(consistent, curvature):
    g = TrajectoryGenerator(M2, DT, consistent=consistent)
    k = 3000
    a = g.run(curvature[:k])
    g.swap_model(M4, blend_time=0.5)
    b = g.run(curvature[k:])
    X = np.vstack([a.x_ref, b.x_ref])
    Gm = np.concatenate([a.gamma_ref, b.gamma_ref])
    steps = np.abs(np.diff(X, axis=0))
    typical = np.max(steps, axis=0)
    # the step across the swap is no larger than a tenth of the largest step elsewhere
    assert np.all(steps[k - 1] <= 0.1 * typical + 1e-15), steps[k - 1] / typical
    assert abs(Gm[k] - Gm[k - 1]) <= 0.1 * np.max(np.abs(np.diff(Gm)))
    # after the blend and the free response of the new model, it is the new model's own response
    g_new = TrajectoryGenerator(M4, DT, consistent=consistent)
    ref_new = g_new.run(curvature)
    late = slice(k + 4000, None)   # the slowest pole of M4 is about -0.25 1/s
    # the new model's state differs in its free response; compare after both have decayed
    err = np.max(np.abs(X[late] - ref_new.x_ref[late]), axis=0)
    assert np.all(err < 0.02 * np.max(np.abs(ref_new.x_ref), axis=0) + 1e-12), err
    # stepping through a swap equals running through it
    g2 = TrajectoryGenerator(M2, DT, consistent=consistent)
    for c in curvature[:k]:
        g2.step(c)
    g2.swap_model(M4, blend_time=0.5)
    S = np.array([g2.step(c).x_ref for c in curvature[k:k + 300]])
    assert np.max(np.abs(S - b.x_ref[:300]) / np.max(np.abs(b.x_ref), axis=0)) < 1e-12


def test_consistent_references(curvature):
    g = TrajectoryGenerator(M4, DT, consistent=True, l_s=5.0)
    R = g.run(curvature)
    beta, psi, y, delta, ddot = (R.x_ref[:, j] for j in (0, 2, 3, 4, 5))
    assert np.array_equal(psi, -beta) and np.allclose(y, -5.0 * beta, rtol=1e-15, atol=0)
    # delta_d_dot is the derivative of delta_d: the trapezoid integral of the rate gives the angle
    integ = delta[0] + np.concatenate([[0], np.cumsum(0.5 * (ddot[1:] + ddot[:-1]) * DT)])
    assert np.max(np.abs(integ - delta)) < 1e-3 * np.max(np.abs(delta))
    # the same with a generator whose model has no psi_L, y_L, delta_d_dot outputs
    few = [o for o in ALL_OUTPUTS if o not in ("heading_error", "lateral_offset", "steering_rate")]
    m = _model(np.polymul([1, 1.0, 8.0], [1, 0.5, 0.1]), outputs=few)
    TrajectoryGenerator(m, DT, consistent=True).run(curvature[:100])
    with pytest.raises(InputError, match="lacks output"):
        TrajectoryGenerator(m, DT, consistent=False)


def test_bad_arguments():
    with pytest.raises(InputError, match="dt"):
        TrajectoryGenerator(M2, 0.0)
    with pytest.raises(InputError, match="start"):
        TrajectoryGenerator(M2, DT, start="warm")
    g = TrajectoryGenerator(M2, DT)
    with pytest.raises(InputError, match=r"curvature\[2\] must be finite"):
        g.run([0.0, 0.0, np.nan])
    with pytest.raises(InputError, match="blend_time"):
        g.swap_model(M4, blend_time=-1)


def test_previewed_curvature():
    tr = get_track("circuit")
    s = np.array([0.0, 100.0, 500.0])
    assert np.allclose(previewed_curvature(tr, s, 18.0, 0.5), tr.curvature_at(s + 9.0))


def test_default_model_cached_and_driver_like(tmp_path):
    m = default_model(speed=18.0, order=4, cache_dir=tmp_path)
    assert "miss" in m.info["cache"]
    again = default_model(speed=18.0, order=4, cache_dir=tmp_path)
    assert "hit" in again.info["cache"] and np.allclose(again.numerators, m.numerators)
    assert set(m.outputs) == set(ALL_OUTPUTS) and m.order == 4
    # the virtual driver's torque and steering angle are reproduced from curvature alone
    assert m.fit["driver_torque"] > 90 and m.fit["steering_angle"] > 90
    # a different speed is a different cache entry
    other = default_model(speed=15.0, order=1, cache_dir=tmp_path)
    assert "miss" in other.info["cache"]
    assert len(list(tmp_path.glob("ff-*.json"))) == 2
    g = TrajectoryGenerator(m, DT, consistent=True)
    r = g.step(0.01)
    assert r.x_ref.shape == (6,) and np.isfinite(r.gamma_ref)
    assert STATE_NAMES[4] == "steering_angle"
