"""The ground-floor LTI layer against analytic results: ZOH/FOH, the delay line, the recursion,
the torque bound, the compiled affine maps."""

import math

import numpy as np
import pytest

from services.lti import (Limits, affine, bound_torque, c2d_foh, c2d_zoh, delay_line, first_order, state_names,
                          unpack)


def test_zoh_of_a_first_order_system_and_a_double_integrator():
    # x' = a x + b u: Phi = e^{a dt}, Gamma = b (e^{a dt} - 1) / a
    a, b, dt = -2.5, 3.0, 0.2
    Phi, Gam = c2d_zoh(np.array([[a]]), np.array([[b]]), dt)
    assert Phi[0, 0] == pytest.approx(math.exp(a * dt), rel=1e-14)
    assert Gam[0, 0] == pytest.approx(b * math.expm1(a * dt) / a, rel=1e-13)
    # double integrator: Phi = [[1, dt], [0, 1]], Gamma = [dt^2 / 2, dt]
    Phi, Gam = c2d_zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), dt)
    np.testing.assert_allclose(Phi, [[1.0, dt], [0.0, 1.0]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(Gam[:, 0], [dt ** 2 / 2, dt], rtol=1e-14)


def test_foh_of_a_double_integrator():
    # x1' = x2, x2' = u, u linear from u0 to u1: x2 += dt (u0 + u1) / 2, x1 += x2 dt + dt^2 (u0 / 3 + u1 / 6)
    dt = 0.3
    Phi, G0, G1 = c2d_foh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), dt)
    np.testing.assert_allclose(Phi, [[1.0, dt], [0.0, 1.0]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(G0[:, 0], [dt ** 2 / 3, dt / 2], rtol=1e-13)
    np.testing.assert_allclose(G1[:, 0], [dt ** 2 / 6, dt / 2], rtol=1e-13)


def test_foh_is_exact_for_ramps_and_zoh_is_not():
    # x' = -x + u with u = t: x(t) = t - 1 + e^-t from rest
    A, B, dt = np.array([[-1.0]]), np.array([[1.0]]), 0.5
    Phi, G0, G1 = c2d_foh(A, B, dt)
    Pz, Gz = c2d_zoh(A, B, dt)
    assert Pz[0, 0] == Phi[0, 0]
    x = xz = t = 0.0
    for _ in range(10):
        x = Phi[0, 0] * x + G0[0, 0] * t + G1[0, 0] * (t + dt)
        xz = Pz[0, 0] * xz + Gz[0, 0] * t
        t += dt
    exact = t - 1 + math.exp(-t)
    assert x == pytest.approx(exact, rel=1e-12)
    assert abs(xz - exact) > 0.1   # the hold matters: ZOH lags a ramp by about dt / 2


def _run(Phi, G, u):
    X = np.zeros(Phi.shape[0])
    out = []
    for uk in u:
        X = Phi @ X + G @ uk
        out.append(X[0])
    return np.array(out)   # x[1..N]


@pytest.mark.parametrize("ratio", [1.0, 1.3, 2.0, 3.75, 12.0])
@pytest.mark.parametrize("hold", ["h0", "h1"])
def test_delay_line_delays_by_whole_and_fractional_samples(ratio, hold):
    # x[k+1] = w[k] (h0) or w[k+1] (h1), w(t) = c(t - delay), c[k] = u[k]:
    # w[k] = (1 - f) c[k - m] + f c[k - m - 1], with c = 0 before the start
    dt = 0.01
    delay = ratio * dt
    m = int(math.floor(ratio + 1e-9))
    f = ratio - m
    one, zero = np.array([1.0]), np.array([0.0])
    h0, h1 = (one, zero) if hold == "h0" else (zero, one)
    Phi, G = delay_line(np.zeros((1, 1)), np.zeros((1, 1)), h0, h1, np.zeros(1), np.ones(1), delay, dt)
    assert Phi.shape == (m + 2, m + 2) and G.shape == (m + 2, 1)
    u = np.random.default_rng(1).standard_normal(60)
    x = _run(Phi, G, u[:, None])
    c = lambda j: u[j] if j >= 0 else 0.0   # noqa: E731
    lag = 0 if hold == "h0" else 1
    expect = [(1 - f) * c(k + lag - m) + f * c(k + lag - m - 1) for k in range(u.size)]
    np.testing.assert_allclose(x, expect, rtol=0, atol=1e-14)


def test_delay_line_closes_the_loop_through_a_state_output():
    # x' = -x + w, w = c(t - 2 dt), c = x + u (ZOH u): compare to the same recursion written out
    dt, delay = 0.05, 0.1
    Phi_x, Gx = c2d_zoh(np.array([[-1.0]]), np.zeros((1, 1)), dt)
    _, h0, h1 = c2d_foh(np.array([[-1.0]]), np.array([[1.0]]), dt)
    Phi, G = delay_line(Phi_x, Gx, h0[:, 0], h1[:, 0], np.ones(1), np.ones(1), delay, dt)
    u = np.sin(np.arange(80) * 0.3)
    x = _run(Phi, G, u[:, None])
    xs, cs = [0.0], []
    for k in range(u.size):
        cs.append(xs[k] + u[k])
        w = cs[k - 2] if k >= 2 else 0.0
        wn = cs[k - 1] if k >= 1 else 0.0
        xs.append(Phi_x[0, 0] * xs[k] + h0[0, 0] * w + h1[0, 0] * wn)
    np.testing.assert_allclose(x, xs[1:], rtol=1e-13, atol=1e-15)
    assert np.max(np.abs(x)) > 0.1


def test_delay_line_rejects_a_delay_below_one_sample():
    with pytest.raises(ValueError, match="shorter than the sample time"):
        delay_line(np.zeros((1, 1)), np.zeros((1, 1)), np.ones(1), np.ones(1), np.ones(1), np.ones(1), 0.005, 0.01)


@pytest.mark.parametrize("pole", [0.9, -0.5, 0.8 * np.exp(0.4j)])
def test_first_order_recursion(pole):
    d = np.random.default_rng(2).standard_normal(50) * (1 + 0.5j if np.iscomplexobj(pole) else 1)
    x, ref = 0.7, []
    for dk in d:
        x = pole * x + dk
        ref.append(x)
    np.testing.assert_allclose(first_order(pole, d, 0.7), ref, rtol=1e-13, atol=1e-14)


def test_bound_torque_slews_then_caps_and_flags_which():
    assert bound_torque(1.0, 0.0, 10.0, 2.0) == (1.0, False, False)
    assert bound_torque(5.0, 0.0, 10.0, 2.0) == (2.0, True, False)
    assert bound_torque(-5.0, 9.5, 10.0, 2.0) == (7.5, True, False)
    assert bound_torque(11.0, 9.5, 10.0, 2.0) == (10.0, False, True)
    assert bound_torque(30.0, 9.5, 10.0, 2.0) == (10.0, True, True)
    assert bound_torque(math.nan, 3.0, 10.0, 2.0) == (3.0, False, False)   # NaN holds the previous torque
    assert bound_torque(math.inf, 3.0, 10.0, 2.0) == (3.0, False, False)
    assert bound_torque(-math.inf, 0.0, math.inf, math.inf) == (0.0, False, False)
    assert Limits(10.0, 200.0).apply(5.0, 0.0, 0.01) == 2.0
    assert Limits().apply(123.0, 0.0, 0.01) == 123.0


def test_bound_torque_holds_under_any_command_sequence():
    rng = np.random.default_rng(5)
    cap, slew, dt = 3.0, 300.0, 0.01
    prev, hits_cap, hits_slew, n = 0.0, 0, 0, 20_000
    cmds = rng.standard_normal(n) * 6.0
    cmds[rng.integers(0, n, 200)] = np.nan
    for c in cmds:
        a, rate, mag = bound_torque(float(c), prev, cap, slew * dt)
        assert abs(a) <= cap and abs(a - prev) <= slew * dt * (1 + 1e-12)
        assert a == Limits(cap, slew).apply(float(c), prev, dt)
        hits_cap += mag
        hits_slew += rate
        prev = a
    # the sequence explored both bounds
    assert hits_cap > 0.2 * n and hits_slew > 0.2 * n


def test_affine_compiles_to_numpy_to_rounding():
    rng = np.random.default_rng(4)
    M = rng.standard_normal((5, 7)) * (rng.random((5, 7)) < 0.5)
    N = rng.standard_normal((5, 2))
    M[2], N[2] = 0.0, 0.0   # an all-zero row compiles to 0.0
    M[3, 1] = 1.0           # a unit coefficient is written without a product
    f = affine([(M, state_names(7)), (N, ["a", "b"])], ["x", "a", "b"], prelude=[unpack(7)], name="t")
    x = rng.standard_normal(7)
    y = f(tuple(x.tolist()), 0.3, -1.2)
    assert isinstance(y, tuple) and len(y) == 5 and y[2] == 0.0
    np.testing.assert_allclose(y, M @ x + N @ [0.3, -1.2], rtol=1e-14, atol=1e-14)
    dot = affine([(M[0], state_names(7))], ["x"], prelude=[unpack(7)], scalar=True)
    assert dot(tuple(x.tolist())) == pytest.approx(float(M[0] @ x), rel=1e-14, abs=1e-14)
    one = affine([(np.array([[2.0]]), state_names(1))], ["x"], prelude=[unpack(1)])
    assert one((1.5,)) == (3.0,)
    with pytest.raises(ValueError, match="inconsistent group shapes"):
        affine([(M, state_names(6))], ["x"])


def test_models_stand_on_the_lti_layer_alone():
    """The steppers (and their fast forms, the remnant) load neither the simulator nor the runtime."""
    import subprocess
    import sys

    code = ("import sys, services.lti, services.vehicle.stepper, services.driver.stepper; "
            "print(sorted(m for m in sys.modules if m.startswith(('services.simulation', 'services.runtime'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
