"""H2/H-infinity static output feedback synthesis: norms, gradients, verified designs, bad input."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from services.assistance.design_model import Weights, design_plant, s_input_ss
from services.assistance.synthesis import (
    InfeasibleMarginError, h2_cost, h2_cost_generic, hinf_norm, sinput_norm, spectral_abscissa, synthesize,
    verify,
)
from services.driver.params import DriverParams
from services.errors import InputError


def _small_plant(seed: int = 3):
    """A well-conditioned 4-state plant with 2 measurements, 1 control, 2 disturbances."""
    rng = np.random.default_rng(seed)
    A = -np.diag([1.0, 2.0, 3.0, 4.0]) + 0.3 * rng.standard_normal((4, 4))
    B1 = rng.standard_normal((4, 2))
    B2 = rng.standard_normal((4, 1))
    C1 = np.vstack([rng.standard_normal((2, 4)), np.zeros((1, 4))])
    D12 = np.array([[0.0], [0.0], [1.0]])
    C2 = rng.standard_normal((2, 4))
    return A, B1, B2, C1, D12, C2


def test_h2_gradient_matches_central_differences():
    A, B1, B2, C1, D12, C2 = _small_plant()
    K = np.array([[0.1, -0.2]])
    assert np.max(np.linalg.eigvals(A + B2 @ K @ C2).real) < -0.2
    J, G = h2_cost_generic(A, B1, B2, C1, D12, C2, K)
    h = 1e-6
    fd = np.zeros_like(K)
    for j in range(K.size):
        E = np.zeros_like(K)
        E.flat[j] = h
        fd.flat[j] = (h2_cost_generic(A, B1, B2, C1, D12, C2, K + E)[0]
                      - h2_cost_generic(A, B1, B2, C1, D12, C2, K - E)[0]) / (2 * h)
    assert np.allclose(G, fd, rtol=1e-6, atol=1e-9 * abs(J))


def test_h2_norm_matches_control_on_known_systems():
    # 1/(s+1): ||.||_2^2 = 1/2
    J, _ = h2_cost_generic(np.array([[-1.0]]), np.array([[1.0]]), np.zeros((1, 1)), np.array([[1.0]]),
                           np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)))
    assert J == pytest.approx(0.5, rel=1e-12)
    A, B1, B2, C1, D12, C2 = _small_plant()
    K = np.array([[0.1, -0.2]])
    J, _ = h2_cost_generic(A, B1, B2, C1, D12, C2, K)
    sys = control.ss(A + B2 @ K @ C2, B1, C1 + D12 @ K @ C2, np.zeros((3, 2)))
    assert math.sqrt(J) == pytest.approx(control.norm(sys, 2), rel=1e-8)


def test_hinf_norm_analytic_second_order():
    zeta = 0.2  # 1/(s^2 + 2 zeta s + 1): peak 1/(2 zeta sqrt(1 - zeta^2)) at w = sqrt(1 - 2 zeta^2)
    sys = control.ss(control.tf([1.0], [1.0, 2 * zeta, 1.0]))
    g, w = hinf_norm(sys.A, sys.B, sys.C, sys.D)
    assert g == pytest.approx(1 / (2 * zeta * math.sqrt(1 - zeta**2)), rel=1e-8)
    assert w == pytest.approx(math.sqrt(1 - 2 * zeta**2), rel=1e-5)


@pytest.fixture(scope="module")
def integral_plant():
    return design_plant(dp=DriverParams(K_i=0.5), weights=Weights(c4=30.0, c_da=-10.0))


def test_design_plant_gradients(integral_plant):
    p = integral_plant
    K = np.array([-100.0, -30.0, -40.0, -2.0, 10.0, 0.5])
    J, G = h2_cost(p, K)
    s, gs, w0 = sinput_norm(p, K)
    a, ga = spectral_abscissa(p, K)
    # relative central differences along each coordinate
    for j in range(6):
        h = 1e-5 * max(abs(K[j]), 1.0)
        E = np.zeros(6)
        E[j] = h
        fdJ = (h2_cost(p, K + E, grad=False)[0] - h2_cost(p, K - E, grad=False)[0]) / (2 * h)
        assert G[j] == pytest.approx(fdJ, rel=1e-4, abs=1e-6 * J / max(abs(K[j]), 1.0))
        fda = (spectral_abscissa(p, K + E)[0] - spectral_abscissa(p, K - E)[0]) / (2 * h)
        assert ga[j] == pytest.approx(fda, rel=1e-3, abs=1e-8)
    # the H-infinity gradient at the peak frequency, checked on the frequency response
    S = s_input_ss(p, K)
    assert abs(S(1j * w0)) == pytest.approx(s, rel=1e-6)
    E = np.zeros(6)
    E[2] = 1e-4 * abs(K[2])
    fd = (sinput_norm(p, K + E, grad=False)[0] - sinput_norm(p, K - E, grad=False)[0]) / (2 * E[2])
    assert gs[2] == pytest.approx(fd, rel=1e-3)


def test_synthesis_is_stable_meets_margin_and_deterministic(integral_plant):
    r = synthesize(integral_plant, mm_min=0.5, starts=4, seed=7, bounds=True)
    assert r.closed_loop_stable and np.max(r.closed_loop_poles.real) < 0
    # independent re-check: eigenvalues and a dense frequency sweep of |S_input|
    Acl, _, _ = integral_plant.closed_loop(r.K)
    assert np.max(np.linalg.eigvals(Acl).real) < 0
    S = s_input_ss(integral_plant, r.K)
    w = np.logspace(-3, 4, 20000)
    assert 1.0 / np.max(np.abs(S(1j * w))) >= 0.5 * (1 - 1e-4)
    assert r.input_modulus_margin == pytest.approx(1 / control.norm(S, "inf"), rel=1e-6)
    # the design improves on the driver alone and stays above the full-order lower bound
    assert r.h2_norm < r.h2_open_loop
    assert r.lqr_lower_bound is not None and r.lqr_lower_bound <= r.h2_norm * (1 + 1e-9)
    v = verify(integral_plant, r.K)
    assert v.stable and v.h2_norm == pytest.approx(r.h2_norm, rel=1e-9)
    r2 = synthesize(integral_plant, mm_min=0.5, starts=4, seed=7, bounds=False)
    assert np.array_equal(r.K, r2.K)


def test_margin_constraint_is_active_when_binding(integral_plant):
    loose = synthesize(integral_plant, mm_min=0.3, starts=2, seed=0, bounds=False)
    tight = synthesize(integral_plant, mm_min=0.6, starts=2, seed=0, bounds=False)
    assert tight.input_modulus_margin >= 0.6 * (1 - 1e-6)
    assert tight.h2_norm >= loose.h2_norm * (1 - 1e-9)


def test_infeasible_margin_reports_best_margin(integral_plant):
    with pytest.raises(InfeasibleMarginError) as exc:
        synthesize(integral_plant, mm_min=1.2, starts=2, seed=0, bounds=False)
    assert "best input modulus margin found" in str(exc.value)
    assert 0.9 < exc.value.best_margin <= 1.0 + 1e-9
    with pytest.raises(InputError):
        synthesize(integral_plant, mm_min=-0.5)


def test_damping_floor_is_met_and_verified(integral_plant):
    from services.assistance.synthesis import damping_margin, min_damping

    free = synthesize(integral_plant, mm_min=0.5, starts=2, seed=0, bounds=False)
    assert free.min_damping_ratio < 0.35  # the floor below is binding
    r = synthesize(integral_plant, mm_min=0.5, starts=2, seed=0, bounds=False, zeta_min=0.35)
    Acl = integral_plant.A_io + integral_plant.B_io @ r.K[None, :] @ integral_plant.C_io
    ev = np.linalg.eigvals(Acl)
    ev = ev[np.abs(ev.imag) > 1e-9]
    assert np.min(-ev.real / np.abs(ev)) >= 0.35 * (1 - 1e-4)
    assert r.min_damping_ratio == pytest.approx(min_damping(integral_plant, r.K))
    assert r.input_modulus_margin >= 0.5 * (1 - 1e-6) and r.h2_norm >= free.h2_norm * (1 - 1e-9)
    # gradient of the damping margin against central differences
    K = r.K
    v, g = damping_margin(integral_plant, K, 0.35)
    E = np.zeros(6)
    E[0] = 1e-5 * abs(K[0])
    fd = (damping_margin(integral_plant, K + E, 0.35)[0] - damping_margin(integral_plant, K - E, 0.35)[0]) / (2 * E[0])
    assert g[0] == pytest.approx(fd, rel=1e-3, abs=1e-9)


def test_beats_the_prototype_gain_on_its_own_case():
    """REFERENCE section 4: integral driver, exact generator, c = (200, 20, 3, 30, 1), c_da = -5 gave the
    prototype K = [-4.06, -12.74, -34.58, -3.54, 1.40, 0.34] with Mm_i = 0.50. On our plant that gain meets
    the margin; our synthesis must find a verified gain with a lower H2 cost at the same margin."""
    p = design_plant(dp=DriverParams(K_i=0.5), weights=Weights(c4=30.0, c_da=-5.0))
    proto = verify(p, np.array([-4.06, -12.74, -34.58, -3.54, 1.40, 0.34]))
    assert proto.stable and proto.input_modulus_margin == pytest.approx(0.5, abs=0.01)
    r = synthesize(p, mm_min=0.5, starts=4, seed=0, bounds=False)
    assert r.h2_norm < proto.h2_norm
