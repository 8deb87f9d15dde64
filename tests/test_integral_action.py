"""Integral action designed into the assistance (issue 13): the design plant augmented with
``xi = int (y_L - y_L_ref) dt`` (a 1x7 static output feedback), its DC behaviour against the
analytic result, the one integrator (:class:`services.lti.Integrator`) in the simulator, the
stepwise controller and the assistance service, and its safety (anti-windup, clamp, reset,
non-finite inputs)."""

from __future__ import annotations

import logging
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.assistance.controller import SharedController
from services.assistance.design import DesignSpec, load_gains, run_design, save_gains
from services.assistance.design_model import Weights, design_plant, integral_dc_gain
from services.assistance.synthesis import closed_loop_poles, min_damping, verify
from services.driver.model import dvr_design_ss
from services.driver.params import INTEGRAL, NOMINAL
from services.errors import InputError
from services.lti import Integrator
from services.road.tracks import get_track, track_from_segments
from services.simulation import Scenario, simulate
from services.vehicle.params import LS2N

W_INT = Weights(c2=50.0, c4=25.0, c_da=-8.0, rho_filter_hz=0.2, c_int=50.0)
SPEC = DesignSpec(speed=18.0, alpha_ant=0.5, alpha_comp=0.5, weights=W_INT, preview=0.6, preview_in_design=False,
                  zeta_min=0.35, starts=4)
FIELDS = ("slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle", "steering_rate")


@pytest.fixture(scope="module")
def design():
    return run_design(SPEC, dp=NOMINAL, bounds=False)


@pytest.fixture(scope="module")
def design6():
    return run_design(SPEC.replace(weights=Weights(c2=50.0, c4=25.0, c_da=-8.0, rho_filter_hz=0.2)), dp=NOMINAL,
                      bounds=False)


def _law(d, cap=3.0, slew=60.0):
    from services.assistance.design import build_generator

    return SharedController(d.K, build_generator(d.spec, dp=NOMINAL), d.spec.alpha_ant, preview=d.spec.preview,
                            cap=cap, slew=slew)


# ----------------------------------------------------------------------------- design model


def test_dc_gain_of_the_assistance_on_y_L_is_the_reference_value_and_zero_with_the_integral_driver():
    d = dvr_design_ss(LS2N, NOMINAL, 18.0)
    # REFERENCE section 4: y_CG = 20.9 rho + 0.40 Gamma_a at steady state (nominal driver, 18 m/s)
    assert integral_dc_gain(np.asarray(d.A), np.asarray(d.B)[:, 0]) == pytest.approx(0.40, abs=0.005)
    di = dvr_design_ss(LS2N, INTEGRAL, 18.0)
    assert abs(integral_dc_gain(np.asarray(di.A), np.asarray(di.B)[:, 0])) < 1e-9
    with pytest.raises(InputError, match=r"weights.c_int = 50: integral action on y_L cannot be designed"):
        design_plant(LS2N, INTEGRAL, 18.0, weights=W_INT)


def test_the_augmented_plant_has_the_integrator_as_a_seventh_measurement_and_output():
    p = design_plant(LS2N, NOMINAL, 18.0, weights=W_INT)
    p6 = design_plant(LS2N, NOMINAL, 18.0, weights=Weights(c2=50.0, c4=25.0, c_da=-8.0, rho_filter_hz=0.2))
    assert (p.n, p.ny, p.nz, p.n_int) == (p6.n + 1, 7, 7, 1)
    assert p.states[-1] == "int.xi"
    # xi' = y_L - y_L_ref: the row of the measurement y_L - y_L_ref
    np.testing.assert_array_equal(p.A[-1, :-1], p6.C2[3])
    assert p.C1[-1, -1] == 50.0 and p.C2[-1, -1] == 1.0
    # K = 0 leaves the integrator's pole at 0: not stable
    assert not verify(p, np.zeros(7)).stable


def test_designed_gain_is_verified_on_the_augmented_loop(design):
    r = design.result
    assert design.K.shape == (7,) and design.K[6] < 0          # k_I: steering against a left offset
    assert r.closed_loop_stable and r.input_modulus_margin >= 0.5 * (1 - 1e-6)
    assert min_damping(design.plant, design.K) >= 0.35 * (1 - 1e-4)
    ver = verify(design.plant, design.K)
    assert ver.stable and ver.h2_rel_gap < 1e-6
    assert closed_loop_poles(design.plant, design.K).size == design.plant.n


def _dc_error(plant, K):
    """Steady ``y_L - y_L_ref`` per unit of each exogenous input (curvature, wind) of the closed loop."""
    Acl, Bcl, _ = plant.closed_loop(K)
    x = -np.linalg.solve(Acl, Bcl)
    return plant.C2[3] @ x


def test_with_the_integrator_the_steady_lateral_offset_error_is_zero_without_it_is_not(design, design6):
    # analytic: at DC xi' = 0 forces y_L = y_L_ref under a constant curvature and a constant side
    # force (the bias); the 1x6 design leaves the structural offset 0.40 m/N m x the steady assistance
    e_int = _dc_error(design.plant, design.K)
    e6 = _dc_error(design6.plant, design6.K)
    assert np.max(np.abs(e_int)) < 1e-9 * np.max(np.abs(e6))
    assert abs(e6[0]) > 0.1           # m per 1/m of curvature: 0.01 1/m -> > 1 mm
    # the same in the simulator: a long arc (rho = 0.005 1/m for 3.5 km) and a constant side wind
    # (a bias the feedforward does not know), no limit acting
    track = track_from_segments("arc", [(50.0, 0.0, 0.005), (3500.0, 0.005, 0.005)])
    tails = []
    for d in (design, design6):
        sc = Scenario(track=track, speed=18.0, assist=_law(d, cap=50.0, slew=1e3), torque_cap=50.0,
                      torque_slew=1e3, wind=300.0, duration=180.0)
        r = simulate(sc)
        assert not r["assist_limited"].any()
        tails.append(abs(r["lateral_offset"][-1] - r["ref_lateral_offset"][-1]))
    assert tails[0] < 1e-3 and tails[1] > 0.05, tails
    # and the other side of it (REFERENCE section 4, y_CG = 20.9 rho + 0.40 Gamma_a for this driver):
    # holding y_L at the driver-alone reference on a constant curve leaves no steady assistance torque
    sc = Scenario(track=track, speed=18.0, assist=_law(design, cap=50.0, slew=1e3), torque_cap=50.0,
                  torque_slew=1e3, duration=180.0)
    r = simulate(sc)
    assert abs(r["assist_torque"][-1]) < 1e-3 < abs(r["feedforward_torque"][-1])


def test_gains_file_round_trip_keeps_the_integral_gain(design, tmp_path):
    p = tmp_path / "g.json"
    save_gains(design, p)
    g = load_gains(p)
    np.testing.assert_array_equal(g.K, design.K)
    import json

    d = json.loads(p.read_text())
    d["K"] = d["K"][:6]
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="K must be 7 finite numbers"):
        load_gains(p)


# ----------------------------------------------------------------------------- one integrator


def test_simulator_fast_path_equals_the_stepped_loop_with_the_integrator_and_limits_acting(design):
    for cap in (3.0, 0.5):
        sc = Scenario(track=get_track("circuit"), speed=18.0, assist=_law(design, cap=cap), torque_cap=cap,
                      torque_slew=60.0, remnant_rms=0.2, seed=1)
        a, b = simulate(sc), simulate(sc, force_steps=True)
        assert np.mean(a["assist_limited"]) > 0.02                      # the limits acted
        for k in ("assist_torque", "lateral_offset", "integral_torque"):
            np.testing.assert_allclose(a[k], b[k], atol=1e-9, rtol=0)
        assert a.linear_fraction > 0.3


def test_the_stepwise_controller_reproduces_the_simulator_with_integral_action(design):
    law = _law(design)
    sc = Scenario(track=get_track("circuit"), speed=18.0, assist=law, torque_cap=3.0, torque_slew=60.0,
                  scheme="cosim", duration=30.0)
    r = simulate(sc)
    assert np.max(np.abs(r["integral_torque"])) > 0.1
    law.reset(sc.dt)
    out = []
    for k in range(r.steps):
        x = [r[n][k] for n in FIELDS]
        rho = float(np.asarray(sc.track.curvature_at(np.array([r["s"][k] + sc.speed * law.preview])))[0])
        law.set_last_torque(r["assist_torque"][k - 1] if k else 0.0)
        out.append(law.step(x, rho))
    np.testing.assert_allclose(out, r["assist_torque"], atol=1e-9, rtol=0)


def test_anti_windup_in_the_loop_the_integrator_holds_while_limited_and_never_exceeds_the_cap(design):
    explored = {"limited": 0.0, "clamped": 0.0}
    for cap, slew, duration in ((0.4, 20.0, 120.0), (3.0, 60.0, None)):
        sc = Scenario(track=get_track("circuit"), speed=18.0, assist=_law(design, cap=cap), torque_cap=cap,
                      torque_slew=slew, remnant_rms=0.2, seed=2, duration=duration)
        r = simulate(sc)
        lim = r["assist_limited"].astype(bool)
        it = r["integral_torque"]
        assert np.all(np.abs(r["assist_torque"]) <= cap + 1e-12)
        assert np.all(np.abs(it) <= cap + 1e-12)                          # k_I xi alone never above the cap
        held = lim[:-1]
        np.testing.assert_array_equal(it[1:][held], it[:-1][held])        # no integration on a limited step
        explored["limited"] = max(explored["limited"], lim.mean())
        explored["clamped"] = max(explored["clamped"], np.mean(np.abs(np.abs(it) - cap) < 1e-9))
    assert explored["limited"] > 0.2 and explored["clamped"] > 0.001, explored   # explored: windup and clamp


# ----------------------------------------------------------------------------- Integrator property


_num = st.one_of(st.floats(-5, 5), st.sampled_from([math.nan, math.inf, -math.inf]))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(k_I=st.floats(-20, 20).filter(lambda x: abs(x) > 1e-3), cap=st.floats(0.1, 5),
       seq=st.lists(st.tuples(_num, st.floats(-5, 5), st.sampled_from(["equal", "limited", "nan"]),
                              st.booleans()), min_size=1, max_size=60))
def test_integrator_property_bounded_held_when_limited_reset_to_zero(k_I, cap, seq):
    it = Integrator(k_I, 0.01, cap)
    for e, c, kind, reset in seq:
        a = c if kind == "equal" else (c + 0.5 if kind == "limited" else math.nan)
        before = it.xi
        integrated = it.advance(e * 100.0, c, a)
        STATS["n"] += 1
        if kind != "equal" or not math.isfinite(e):
            assert not integrated and it.xi == before
            STATS["held"] += 1
            STATS["nonfinite"] += not (math.isfinite(e) and math.isfinite(a))
        assert math.isfinite(it.xi) and abs(it.torque) <= cap * (1 + 1e-12)
        if reset:
            it.reset()
            assert it.xi == 0.0 and it.torque == 0.0
            STATS["reset"] += 1
    STATS["clamped"] += it.clamped > 0
    STATS["runs"] += 1


STATS = {"n": 0, "held": 0, "nonfinite": 0, "reset": 0, "clamped": 0, "runs": 0}


def test_integrator_property_explored():
    """Runs after the property test (file order): a stated share of examples reached each case."""
    if STATS["runs"] == 0:
        pytest.skip("the property test did not run")
    assert STATS["held"] / STATS["n"] >= 0.3          # limited or non-finite samples
    assert STATS["nonfinite"] / STATS["n"] >= 0.1
    assert STATS["reset"] / STATS["n"] >= 0.2
    assert STATS["clamped"] / STATS["runs"] >= 0.1     # runs where the clamp acted


# ----------------------------------------------------------------------------- the assistance service


def _state(k: int, y: float = 0.3, bad: bool = False):
    return SimpleNamespace(step=k, speed=18.0, header=SimpleNamespace(sim_time=0.01 * k),
                           **{f: (math.nan if bad else (y if f == "lateral_offset" else 0.0)) for f in FIELDS})


@pytest.fixture(scope="module")
def gains_file(design, tmp_path_factory):
    p = tmp_path_factory.mktemp("g") / "gains_int.json"
    save_gains(design, p)
    return str(p)


@pytest.mark.parametrize("source", ["track", "live"])
def test_service_resets_the_integrator_at_start_trial_stale_state_and_a_manual_trial_is_exactly_zero(
        gains_file, source):
    from services.assistance.service_core import AssistCore
    from services.runtime.profile import RunProfile
    from services.session.conditions import parse_condition

    prof = RunProfile(rig="int", duration=30.0, law="shared", law_options={"gains": gains_file}, track="straight",
                      torque_cap=3.0, torque_slew=60.0, swap_time=0.1, assist_source=source)
    counts: dict = {}
    core = AssistCore(prof, count=lambda n: counts.__setitem__(n, counts.get(n, 0) + 1), log=logging.getLogger("t"))
    if source == "live":
        pv = SimpleNamespace(header=SimpleNamespace(sim_time=0.0), curvature=0.0, preview_distances=[0.0, 50.0],
                             curvatures_ahead=[0.0, 0.0])
        core.on_preview(pv)

    def itq():
        ev = core.ev
        return ev.ctrl.integral_torque if source == "live" else (ev.integ.torque if ev.integ else 0.0)

    # a steady small offset: the integrator winds up (the command stays below the cap)
    for k in range(200):
        core.step(_state(k, y=0.01))
    assert abs(itq()) > 1e-3
    # a non-finite state never reaches the integrator
    core.step(_state(200, bad=True))     # integrates the last good sample (199), not this one
    before = itq()
    assert math.isfinite(before)
    core.step(_state(201, y=0.01))
    assert itq() == before
    # START_TRIAL: reset to exactly 0, a manual trial publishes exactly 0.0 and the integrator stays 0
    core.apply_condition("manual/t1", parse_condition({"assistance": False}))
    assert itq() == 0.0
    out = [core.step(_state(k, y=0.01))[0] for k in range(202, 400)]
    assert all(str(a) == "0.0" for a in out[20:]) and itq() == 0.0
    # an assisted trial: from 0 torque, ramping (slew-bounded), integrator from 0
    cond = parse_condition({"assistance": True})
    gen = core.apply_condition("assisted/t2", cond)
    if gen is not None:
        core.build_condition(gen, cond, "assisted/t2")
    assert itq() == 0.0
    out = [core.step(_state(k, y=0.01))[0] for k in range(400, 600)]
    assert abs(out[0]) <= prof.torque_slew * prof.dt + 1e-12
    assert max(abs(x - y) for x, y in zip(out, out[1:])) <= prof.torque_slew * prof.dt + 1e-12
    assert abs(itq()) > 1e-3
    # a stale state (the vehicle restarted): reset
    assert core.step(_state(10, y=0.01)) is None
    assert itq() == 0.0 and counts["integrator_resets"] >= 3
    # a gap of more than 0.5 s without a vehicle state: reset
    for k in range(600, 700):
        core.step(_state(k, y=0.01))
    assert abs(itq()) > 0
    core.step(_state(800, y=0.01))
    assert itq() == 0.0
