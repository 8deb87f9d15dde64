"""The trajectory generator (services.assistance.generator), the one every caller runs: vectorised ==
stepwise, identified / exact / steady-state generators, bumpless model swap, consistent references,
alpha_ant in the controller, default model identified from the virtual driver (cached)."""

from __future__ import annotations

import numpy as np
import pytest

from services.assistance.controller import SharedController
from services.assistance.generator import (DERIVED, OUTPUTS, consistent_references, default_model, exact_generator,
                                           from_oe, steady_state_generator)
from services.errors import InputError
from services.identification.oe import OEModel, coeffs_from_numerators, sections_from_denominator
from services.road.tracks import get_track
from services.vehicle.model import STATES

DT = 0.01


def _model(den, scale=1.0, outputs=OUTPUTS):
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
GENS = {"order2": from_oe(M2), "order4": from_oe(M4), "order4_consistent": consistent_references(from_oe(M4), 5.0),
        "exact": exact_generator(), "steady_state": steady_state_generator()}


def _y(g, x):
    return np.column_stack([g, x])


@pytest.mark.parametrize("name", sorted(GENS))
def test_run_equals_step(name, curvature):
    gen = GENS[name]
    Y = _y(*gen.run(curvature, DT))
    st = gen.stepper(DT)
    S = np.array([np.concatenate([[g], x]) for g, x in (st.step(c) for c in curvature)])
    scale = np.maximum(np.max(np.abs(S), axis=0), 1e-300)
    assert np.max(np.abs(Y - S) / scale) < 1e-12
    # a run continues from the state where steps left it, and vice versa
    st3 = gen.stepper(DT)
    a = _y(*st3.run(curvature[:500]))
    b = np.array([np.concatenate([[g], x]) for g, x in (st3.step(c) for c in curvature[500:700])])
    c = _y(*st3.run(curvature[700:]))
    assert np.max(np.abs(np.vstack([a, b, c]) - S) / scale) < 1e-12


def test_outputs_follow_the_model(curvature):
    """From rest the identified model's generator reproduces the model's own FOH simulation."""
    Y = M4.simulate(curvature)
    R = _y(*from_oe(M4).run(curvature, DT))
    assert np.allclose(R, Y, atol=1e-10 * np.max(np.abs(Y)))


def test_alpha_ant_scales_the_feedforward(curvature):
    gen = from_oe(M4)
    g_ref, _ = gen.run(curvature, DT)
    ctrl = SharedController(np.zeros(6), gen, alpha_ant=0.3)
    ctrl.reset(DT)
    ff = []
    for c in curvature[:400]:
        ctrl.step(np.zeros(6), c)
        ff.append(ctrl.last_feedforward)
    assert np.max(np.abs(np.array(ff) - 0.3 * g_ref[:400])) < 1e-12 * np.max(np.abs(g_ref))
    assert SharedController(np.zeros(6), gen, 0.3, feedforward=False).alpha_ant == 0.0
    with pytest.raises(InputError, match="alpha_ant"):
        SharedController(np.zeros(6), gen, alpha_ant=1.5)


@pytest.mark.parametrize("consistent", [False, True])
def test_bumpless_swap(consistent, curvature):
    def gen(m):
        g = from_oe(m, consistent)
        return consistent_references(g, 5.0) if consistent else g

    st = gen(M2).stepper(DT)
    k = 3000
    a = _y(*st.run(curvature[:k]))
    st.swap_model(gen(M4), blend_time=0.5)
    b = _y(*st.run(curvature[k:]))
    Y = np.vstack([a, b])
    steps = np.abs(np.diff(Y, axis=0))
    typical = np.max(steps, axis=0)
    # the step across the swap is no larger than a tenth of the largest step elsewhere, in every output
    assert np.all(steps[k - 1] <= 0.1 * typical + 1e-15), steps[k - 1] / typical
    # value, slope and second derivative continue: the second difference at the swap is ordinary
    acc = np.abs(np.diff(Y, 2, axis=0))
    assert np.all(acc[k - 2:k] <= 0.1 * np.max(acc, axis=0) + 1e-15), acc[k - 2:k] / np.max(acc, axis=0)
    # after the blend and the free response of the new model, it is the new model's own response
    ref_new = _y(*gen(M4).run(curvature, DT))
    late = slice(k + 4000, None)   # the slowest pole of M4 is about -0.25 1/s
    err = np.max(np.abs(Y[late] - ref_new[late]), axis=0)
    assert np.all(err < 0.02 * np.max(np.abs(ref_new), axis=0) + 1e-12), err
    # stepping through a swap equals running through it
    st2 = gen(M2).stepper(DT)
    for c in curvature[:k]:
        st2.step(c)
    st2.swap_model(gen(M4), blend_time=0.5)
    S = np.array([np.concatenate([[g], x]) for g, x in (st2.step(c) for c in curvature[k:k + 300])])
    assert np.max(np.abs(S - b[:300]) / np.max(np.abs(b), axis=0)) < 1e-12


def test_controller_take_over_is_bumpless(curvature):
    """The assistance node's swap: the new controller warm-started on the same samples continues
    the old one's references (value, slope, curvature) and then follows its own."""
    old = SharedController(np.zeros(6), from_oe(M2), 0.5)
    new = SharedController(np.zeros(6), from_oe(M4), 0.5)
    k = 3000
    old.reset(DT)
    ff = [(old.step(np.zeros(6), c), old.last_feedforward)[1] for c in curvature[:k]]
    new.reset(DT)
    new.advance(curvature[:k])
    jump = abs(new.last_feedforward - ff[-1])
    new.take_over(old, 0.5)
    ff += [(new.step(np.zeros(6), c), new.last_feedforward)[1] for c in curvature[k:k + 3000]]
    d = np.abs(np.diff(ff))
    assert jump > 10 * np.max(d[:k - 1]), "the two models agree: the check below would prove nothing"
    assert d[k - 1] <= 0.1 * np.max(d), (d[k - 1], np.max(d))
    own = 0.5 * from_oe(M4).run(curvature[:k + 3000], DT)[0]
    assert abs(ff[-1] - own[-1]) < 1e-6 * np.max(np.abs(own))


def test_consistent_references(curvature):
    gen = consistent_references(from_oe(M4), 5.0)
    _, X = gen.run(curvature, DT)
    beta, psi, y, delta, ddot = (X[:, STATES.index(s)] for s in
                                 ("slip_angle", "heading_error", "lateral_offset", "steering_angle", "steering_rate"))
    tol = 1e-12 * np.max(np.abs(beta))     # the rows are -C_beta and -l_s C_beta: equal to rounding
    assert np.allclose(psi, -beta, rtol=0, atol=tol) and np.allclose(y, -5.0 * beta, rtol=0, atol=5 * tol)
    # delta_d_dot is the derivative of delta_d: the trapezoid integral of the rate gives the angle
    integ = delta[0] + np.concatenate([[0], np.cumsum(0.5 * (ddot[1:] + ddot[:-1]) * DT)])
    assert np.max(np.abs(integ - delta)) < 1e-3 * np.max(np.abs(delta))
    # the same with a model that has no psi_L, y_L, delta_d_dot outputs
    m = _model(np.polymul([1, 1.0, 8.0], [1, 0.5, 0.1]), outputs=[o for o in OUTPUTS if o not in DERIVED])
    consistent_references(from_oe(m, consistent=True), 5.0).run(curvature[:100], DT)
    with pytest.raises(InputError, match="missing"):
        from_oe(m, consistent=False)


def test_bad_arguments():
    gen = from_oe(M2)
    with pytest.raises(InputError, match="dt"):
        gen.stepper(0.0)
    st = gen.stepper(DT)
    with pytest.raises(InputError, match=r"curvature\[2\] must be finite"):
        st.run([0.0, 0.0, np.nan])
    st.step(0.01)
    with pytest.raises(InputError, match="blend_time"):
        st.swap_model(from_oe(M4), blend_time=-1)


def test_default_model_cached_and_driver_like(tmp_path):
    m = default_model(speed=18.0, order=4, cache_dir=tmp_path)
    assert "miss" in m.info["cache"]
    again = default_model(speed=18.0, order=4, cache_dir=tmp_path)
    assert "hit" in again.info["cache"] and np.allclose(again.numerators, m.numerators)
    assert set(m.outputs) == set(OUTPUTS) and m.order == 4
    # the virtual driver's torque and steering angle are reproduced from curvature alone
    assert m.fit["driver_torque"] > 90 and m.fit["steering_angle"] > 90
    # a different speed is a different cache entry
    other = default_model(speed=15.0, order=1, cache_dir=tmp_path)
    assert "miss" in other.info["cache"]
    assert len(list(tmp_path.glob("ff-*.json"))) == 2
    g, x = from_oe(m, True).stepper(DT).step(0.01)
    assert x.shape == (6,) and np.isfinite(g)
    assert OUTPUTS[1:] == STATES
