"""Safety supervisor (services/adapters/safety.py): limits, watchdogs, override, e-stop, ISO 11270."""

from __future__ import annotations

import math
import re

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.adapters.safety import (
    REORDER_WINDOW, SafetyConfig, SafetySupervisor, accel_per_torque_from_vehicle,
)
from services.errors import InputError

DT = 0.001


def run(sup: SafetySupervisor, t0: float, t1: float, assist=None, driver=0.0, ay=None):
    """Step the supervisor at 1 kHz from t0 to t1 feeding constant inputs; return [(t, out)]."""
    outs = []
    n = int(round((t1 - t0) / DT))
    for k in range(n + 1):
        t = t0 + k * DT
        if driver is not None:
            sup.on_driver(driver, t)
        if assist is not None:
            sup.on_assist(assist, t)
        if ay is not None:
            sup.on_vehicle(ay(t) if callable(ay) else ay, t)
        outs.append((t, sup.step(t)))
    return outs


def kinds(outs):
    return [e.kind for _, o in outs for e in o.events]


# ---------------------------------------------------------------- configuration
def test_config_defaults_and_validation():
    c = SafetyConfig()
    assert c.torque_cap == 3.0 and c.assist_timeout == 0.020
    assert c.assist_timeout + c.fade_time <= 0.100
    with pytest.raises(InputError, match="torque_cap"):
        SafetyConfig(torque_cap=12.0, device_hard_cap=10.0)
    with pytest.raises(InputError, match="slew_rate"):
        SafetyConfig(slew_rate=5.0)
    with pytest.raises(InputError, match=r"safety\.fade_time.*nan"):
        SafetyConfig(fade_time=float("nan"))
    with pytest.raises(InputError, match="'bogus'"):
        SafetyConfig.from_mapping({"bogus": 1})
    with pytest.raises(InputError, match="torque_cap"):
        SafetyConfig.from_mapping({"torque_cap": "three"})
    assert SafetyConfig.from_mapping({"torque_cap": 2}).torque_cap == 2.0


def test_effective_cap_includes_iso_bound():
    g = accel_per_torque_from_vehicle()
    assert 0.1 < g < 5.0
    c = SafetyConfig(accel_per_torque=1.5)
    assert c.effective_cap == pytest.approx(2.0)
    assert c.rise_rate == pytest.approx(5.0 / 1.5)


# ---------------------------------------------------------------- nominal behaviour
def test_follows_request_within_cap_and_slew():
    cfg = SafetyConfig()
    sup = SafetySupervisor(cfg)
    outs = run(sup, 0.0, 0.4, assist=1.5)
    torques = [o.torque for _, o in outs]
    assert torques[-1] == pytest.approx(1.5)
    # the first engagement ramps in at the ISO 11270 rise rate (5 m/s^3 / 0.79 = 6.3 N m/s)
    assert cfg.ramp_rate == pytest.approx(5.0 / 0.79)
    assert torques[10] == pytest.approx(10 * DT * cfg.ramp_rate, abs=1e-9)
    assert outs[-1][1].mode == "active"
    outs = run(sup, 0.401, 1.0, assist=50.0)
    assert max(abs(o.torque) for _, o in outs) == pytest.approx(3.0)
    assert "TORQUE_LIMIT" in kinds(outs)
    assert kinds(outs).count("TORQUE_LIMIT") == 1  # one event per engagement, not per step
    # once engaged, the slew limit (60 N m/s) bounds the changes
    outs = run(sup, 1.001, 1.2, assist=-3.0)
    ts = [o.torque for _, o in outs]
    assert ts[-1] == pytest.approx(-3.0)
    assert max(abs(b - a) for a, b in zip(ts, ts[1:])) == pytest.approx(60.0 * DT)


def test_no_driver_input_means_zero():
    sup = SafetySupervisor()
    outs = run(sup, 0.0, 0.1, assist=2.0, driver=None)
    assert all(o.torque == 0.0 for _, o in outs)
    assert outs[-1][1].mode == "input_stale"


def test_assist_watchdog_fades_within_80ms():
    """README: "assistance silent for 20 ms: fade to zero within 80 ms" (one 1 ms step of slack)."""
    sup = SafetySupervisor()
    run(sup, 0.0, 0.6, assist=-3.0)
    assert sup.torque == pytest.approx(-3.0)
    last_cmd = 0.6
    outs = run(sup, 0.601, 0.8, assist=None)
    zero_at = next(t for t, o in outs if o.torque == 0.0)
    assert zero_at - last_cmd <= 0.080 + DT + 1e-9
    # the fade starts only after the 20 ms timeout: torque held until then
    assert all(o.torque == pytest.approx(-3.0) for t, o in outs if t - last_cmd <= 0.020 - 1e-9)
    # a linear, monotonic fade
    mags = [abs(o.torque) for _, o in outs]
    assert all(b <= a + 1e-12 for a, b in zip(mags, mags[1:]))
    assert "STALE_INPUT" in kinds(outs)
    # assistance back: re-engages through the ramp (no step) and reports it
    outs = run(sup, 0.801, 1.2, assist=1.0)
    assert sup.torque == pytest.approx(1.0) and "RESUMED" in kinds(outs)
    ts = [o.torque for _, o in outs]
    assert max(b - a for a, b in zip(ts, ts[1:])) <= SafetyConfig().ramp_rate * DT + 1e-12


def test_driver_input_silent_zeroes_fast():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.6, assist=3.0)
    assert sup.torque == pytest.approx(3.0)
    outs = run(sup, 0.601, 0.8, assist=3.0, driver=None)
    zero_at = next(t for t, o in outs if o.torque == 0.0)
    # 50 ms input timeout + 3 N m at 60 N m/s = 100 ms
    assert zero_at - 0.6 <= 0.1 + 1e-9
    assert outs[-1][1].mode == "input_stale"


def test_assist_lost_starts_fade_immediately():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.6, assist=3.0)
    assert sup.torque == pytest.approx(3.0)
    sup.assist_lost(0.6)
    outs = run(sup, 0.601, 0.7, assist=None)
    zero_at = next(t for t, o in outs if o.torque == 0.0)
    assert zero_at - 0.6 <= 0.060 + 1e-9
    # the loss is a stale input until the assistance is back (a restart or a lapse, told then)
    assert "STALE_INPUT" in kinds(outs) and "SERVICE_RESTART" not in kinds(outs)


def test_driver_override_fades_and_releases():
    cfg = SafetyConfig()
    sup = SafetySupervisor(cfg)
    run(sup, 0.0, 0.4, assist=2.0, driver=0.5)
    assert sup.torque == pytest.approx(2.0)
    # a short opposing push does not override
    run(sup, 0.401, 0.4 + cfg.override_time / 2, assist=2.0, driver=-4.0)
    run(sup, 0.5, 0.6, assist=2.0, driver=0.0)
    assert sup.mode == "active"
    # a sustained one does, and the torque fades within fade_time
    outs = run(sup, 0.601, 1.1, assist=2.0, driver=-4.0)
    ev = [(t, e) for t, o in outs for e in o.events if e.kind == "DRIVER_OVERRIDE"]
    assert len(ev) == 1
    t_ov = ev[0][0]
    assert t_ov - 0.601 == pytest.approx(cfg.override_time, abs=2 * DT)
    assert all(o.torque == 0.0 for t, o in outs if t >= t_ov + cfg.fade_time + DT)
    # pushing along with the assistance is never an override
    sup2 = SafetySupervisor(cfg)
    outs = run(sup2, 0.0, 1.0, assist=2.0, driver=5.0)
    assert "DRIVER_OVERRIDE" not in kinds(outs)
    # letting go re-engages after release_time, through the ramp
    outs = run(sup, 1.101, 1.1 + cfg.release_time + 0.5, assist=2.0, driver=0.0)
    assert "RESUMED" in kinds(outs) and sup.torque == pytest.approx(2.0)


def test_emergency_stop_latched():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.6, assist=3.0)
    assert sup.torque == pytest.approx(3.0)
    sup.emergency_stop(reason="operator key")
    outs = run(sup, 0.601, 1.0, assist=3.0)
    assert outs[-1][1].torque == 0.0 and outs[-1][1].mode == "estop"
    assert kinds(outs).count("EMERGENCY_STOP") == 1
    assert next(t for t, o in outs if o.torque == 0.0) - 0.6 <= 3.0 / 60.0 + 2 * DT
    sup.clear_emergency_stop()
    run(sup, 1.001, 1.6, assist=3.0)
    assert sup.torque == pytest.approx(3.0)


def test_iso_model_bound_limits_torque_and_rise_rate():
    g = 1.2  # m/s^2 per N m
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=g))
    outs = run(sup, 0.0, 2.0, assist=3.0)
    ts = [o.torque for _, o in outs]
    assert max(ts) * g <= 3.0 + 1e-9
    rates = [(b - a) / DT for a, b in zip(ts, ts[1:])]
    assert max(rates) * g <= 5.0 + 1e-6


def _vehicle_gain(g, lag=0.1):
    """a_y of a vehicle with steady gain ``g`` [m/s^2 per N m] from column torque, first-order
    lag ``lag`` [s]: a stand-in fed by the supervisor's own output and the driver's torque."""
    state = {"ay": 0.0, "g": g}

    def ay(sup, driver, dt=DT):
        state["ay"] += dt / (lag + dt) * (state["g"] * (sup.torque + driver) - state["ay"])
        return state["ay"]

    ay.state = state
    return ay


def drive(sup, t0, t1, assist, driver, vehicle):
    """Like :func:`run`, the a_y from ``vehicle`` (closed on the supervisor's output)."""
    outs = []
    n = int(round((t1 - t0) / DT))
    for k in range(n + 1):
        t = t0 + k * DT
        d = driver(t) if callable(driver) else driver
        sup.on_driver(d, t)
        sup.on_assist(assist(t) if callable(assist) else assist, t)
        sup.on_vehicle(vehicle(sup, d), t)
        outs.append((t, sup.step(t)))
    return outs


def test_iso_measured_lateral_acceleration_fades_assistance():
    """The vehicle's torque-to-a_y gain becomes 2.2 times the model's (another simulator
    vehicle, a steering ratio changed): the assistance's 2 N m then induce 3.5 m/s^2."""
    sup = SafetySupervisor()
    veh = _vehicle_gain(0.79)
    outs = drive(sup, 0.0, 1.0, assist=2.0, driver=0.0, vehicle=veh)
    assert not {"LATERAL_ACCELERATION", "LATERAL_JERK"} & set(kinds(outs)), kinds(outs)
    veh.state["g"] = 1.75
    outs = drive(sup, 1.001, 4.0, assist=2.0, driver=0.0, vehicle=veh)
    ev = [(t, e) for t, o in outs for e in o.events if e.kind == "LATERAL_ACCELERATION"]
    assert ev, kinds(outs)
    assert ev[0][1].value > 3.0 and "measured gain" in ev[0][1].reason
    assert ev[0][0] - 1.0 < 1.5                        # detected within 1.5 s (the 1 s gain window)
    assert next(t for t, o in outs if t > ev[0][0] and o.torque == 0.0) - ev[0][0] <= 0.061 + 2 * DT
    # the nominal vehicle (gain 0.79: the model's): 3 N m induce 2.4 m/s^2, no intervention
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=0.79))
    outs = drive(sup, 0.0, 6.0, assist=3.0, driver=0.0, vehicle=_vehicle_gain(0.79))
    assert not {"LATERAL_ACCELERATION", "LATERAL_JERK"} & set(kinds(outs)), kinds(outs)
    assert sup.torque == pytest.approx(3.0)
    assert sup.measured_gain() == pytest.approx(0.79, rel=0.02)


def test_iso_measured_jerk():
    """The ramp-in at the model's ISO rise rate on a vehicle of twice the gain induces 10 m/s^3."""
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=0.79))
    veh = _vehicle_gain(1.6)
    drive(sup, 0.0, 5.0, assist=0.0, driver=1.0, vehicle=veh)    # the gain is learnt from the driver
    assert sup.measured_gain() == pytest.approx(1.6, rel=0.05)
    outs = drive(sup, 5.001, 5.6, assist=1.8, driver=1.0, vehicle=veh)
    assert "LATERAL_JERK" in kinds(outs)


def test_gain_learnt_from_one_vehicle_incarnation_is_forgotten_at_its_restart():
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=0.79))
    veh = _vehicle_gain(1.6)
    seq = 0
    for k in range(5000):
        t = k * DT
        seq += 1
        sup.on_driver(1.0, t, seq)
        sup.on_vehicle(veh(sup, 1.0), t, seq)
        sup.step(t)
    assert sup.measured_gain() == pytest.approx(1.6, rel=0.05)
    t = 5.0
    sup.on_driver(1.0, t, 1)           # the simulator restarted: its sequence back at 1
    sup.on_vehicle(0.0, t, 1)
    out = sup.step(t)
    assert "SERVICE_RESTART" in [e.kind for e in out.events]
    assert sup.measured_gain() is None


def test_iso_monitor_counts_only_the_assistance_share_of_a_bend():
    """A driver cornering at 4 m/s^2 is not an ISO 11270 fault of a 0.5 N m assistance.

    The lab e2e found it: on the built-in circuit the total a_y exceeds 3 m/s^2 on every bend,
    and a monitor of the total faded the assistance there (P_m 0.0004 at 25 % authority).
    ISO 11270 limits the *induced* acceleration: the gain measured from the total column
    torque times the assistance's torque.
    """
    veh = _vehicle_gain(1.33)   # 3 N m in all hold the bend at 4 m/s^2
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=0.79))
    outs = drive(sup, 0.0, 2.0, assist=0.5, driver=2.5, vehicle=veh)
    assert not {"LATERAL_ACCELERATION", "LATERAL_JERK"} & set(kinds(outs)), kinds(outs)
    assert outs[-1][1].mode == "active" and sup.torque == pytest.approx(0.5)
    # a driver holding back part of the assistance's push on the same vehicle: the assistance's
    # 2.4 N m induce 3.2 m/s^2 -> faded
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=0.79))
    outs = drive(sup, 0.0, 2.0, assist=2.4, driver=-0.5, vehicle=_vehicle_gain(1.33))
    assert {"LATERAL_ACCELERATION", "LATERAL_JERK"} & set(kinds(outs))   # the ramp's jerk first
    # driver and assistance balanced (no torque at the column to measure a gain from): the
    # model's gain stands in, 1 N m induce 0.79 m/s^2, no intervention
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=0.79))
    outs = drive(sup, 0.0, 2.0, assist=1.0, driver=-0.95, vehicle=_vehicle_gain(1.33))
    assert sup.measured_gain() is None
    assert not {"LATERAL_ACCELERATION", "LATERAL_JERK"} & set(kinds(outs)), kinds(outs)


def test_rejections_non_finite_future_duplicate_reordered():
    sup = SafetySupervisor()
    sup.step(0.0)
    assert not sup.on_assist(float("nan"), 0.0)
    assert not sup.on_assist(1.0, float("inf"))
    assert not sup.on_assist("x", 0.0)
    assert not sup.on_assist(1.0, 10.0)  # future stamp (no clock given: the last step time)
    assert sup.on_assist(1.0, 0.0, seq=5)
    assert not sup.on_assist(2.0, 0.0, seq=5)  # duplicate
    assert not sup.on_assist(2.0, 0.0, seq=4)  # reordered
    out = sup.step(0.001)
    ks = [e.kind for e in out.events]
    assert ks.count("NON_FINITE_INPUT") == 2 and ks.count("BAD_MESSAGE") == 2
    assert out.requested == 1.0


def test_clock_not_advancing_holds_torque():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.1, assist=2.0)
    before = sup.torque
    for bad in (float("nan"), 0.05, float("-inf")):
        assert sup.step(bad).torque == before


# ---------------------------------------------------------------- issue 10: restarts, timing, re-arm
def run_seq(sup, t0, t1, assist, seq0, driver=0.0, dseq0=None):
    """Like :func:`run` with sequence numbers: assistance from ``seq0``, driver from ``dseq0``."""
    outs = []
    n = int(round((t1 - t0) / DT))
    for k in range(n + 1):
        t = t0 + k * DT
        sup.on_driver(driver, t, None if dseq0 is None else dseq0 + k)
        if assist is not None:
            sup.on_assist(assist, t, seq0 + k)
        outs.append((t, sup.step(t)))
    return outs


def events_of(outs, kind):
    return [(t, e) for t, o in outs for e in o.events if e.kind == kind]


def assert_ramp_from_zero(outs, rate, cap):
    """The torque goes to zero first, then rises at most ``rate`` [N m/s] per step."""
    ts = [o.torque for _, o in outs]
    k0 = next(i for i, x in enumerate(ts) if x == 0.0)
    assert all(abs(b) <= abs(a) + 1e-12 for a, b in zip(ts[:k0], ts[1:k0 + 1])), "no rise before zero"
    rises = [abs(b) - abs(a) for a, b in zip(ts[k0:], ts[k0 + 1:])]
    assert max(rises) <= rate * DT + 1e-12
    return k0


def test_restarted_assistance_seq_back_at_1_is_accepted_with_ramp_and_event():
    """Issue 10 item 3: a restarted assistance starts again at seq 1 and was locked out
    silently until its seq passed the old one."""
    cfg = SafetyConfig()
    sup = SafetySupervisor(cfg)
    run_seq(sup, 0.0, 1.0, 2.0, seq0=24000)
    assert sup.torque == pytest.approx(2.0)
    outs = run_seq(sup, 1.001, 2.0, 2.0, seq0=1)   # same stream, restarted sender
    ev = events_of(outs, "SERVICE_RESTART")
    assert len(ev) == 1 and ev[0][1].source == "assist"
    assert ev[0][1].value == 1.0 and ev[0][1].limit == 25000.0
    assert "ramps in from zero" in ev[0][1].reason and "ISO 11270" in ev[0][1].reason
    assert sup.restarts["assist"] == 1
    # re-engaged through a ramp from zero (the torque fades to zero first)
    assert_ramp_from_zero(outs, cfg.ramp_rate, cfg.effective_cap)
    assert sup.torque == pytest.approx(2.0)
    # a sample a few behind is a reordered one, not a restart: rejected, no event
    assert not sup.on_assist(2.5, 2.0, 1000 - 3)
    assert sup.step(2.001).events == [] and sup.restarts["assist"] == 1


def test_restart_after_liveliness_loss_and_back():
    cfg = SafetyConfig()
    sup = SafetySupervisor(cfg)
    run_seq(sup, 0.0, 1.0, -2.0, seq0=1)
    sup.assist_lost(1.0, "assistance liveliness token gone")
    outs = run_seq(sup, 1.001, 1.2, None, 0)
    assert sup.torque == 0.0 and not events_of(outs, "SERVICE_RESTART")
    assert [e.source for _, e in events_of(outs, "STALE_INPUT")] == ["assist"]
    sup.assist_alive(1.2, "assistance liveliness token back")
    outs = run_seq(sup, 1.201, 2.0, -2.0, seq0=1)
    ev = events_of(outs, "SERVICE_RESTART")
    assert len(ev) == 1 and "liveliness token back" in ev[0][1].reason
    assert re.search(r"start again at 1 after \d+", ev[0][1].reason) and sup.lapses == 0
    assert_ramp_from_zero(outs, cfg.ramp_rate, cfg.effective_cap)
    assert sup.torque == pytest.approx(-2.0)
    # liveliness "up" of a service never lost is not a restart
    sup.assist_alive(2.0)
    assert sup.step(2.001).events == []


def test_liveliness_lapse_of_a_running_assistance_is_not_a_restart():
    """Under load the assistance's liveliness lease lapsed and came back while the process ran on:
    the adapter reported SERVICE_RESTART, and the session console marks a trial with a restart
    invalid. Its commands go on numbering after the loss: a lapse, counted, no restart; the
    fade and the ramp back from zero are the same as for a restart."""
    cfg = SafetyConfig()
    sup = SafetySupervisor(cfg)
    run_seq(sup, 0.0, 1.0, 2.0, seq0=1)
    sup.assist_lost(1.0, "assistance liveliness token gone")
    outs = run_seq(sup, 1.001, 1.3, None, 0)                 # the process stalls (no command)
    assert sup.torque == 0.0
    sup.assist_alive(1.3, "assistance liveliness token back")
    outs += run_seq(sup, 1.301, 2.5, 2.0, seq0=1400)         # ... and goes on where it was
    assert not events_of(outs, "SERVICE_RESTART") and sup.lapses == 1 and sup.restarts["assist"] == 0
    kinds_ = [(e.kind, e.source) for _, o in outs for e in o.events]
    assert ("STALE_INPUT", "assist") in kinds_ and ("RESUMED", "assist") in kinds_, kinds_
    assert_ramp_from_zero(outs, cfg.ramp_rate, cfg.effective_cap)
    assert sup.torque == pytest.approx(2.0)
    # the commands came back before the token: told at the token
    sup.assist_lost(2.5)
    run_seq(sup, 2.501, 2.6, None, 0)
    outs = run_seq(sup, 2.601, 2.7, 2.0, seq0=2700)
    sup.assist_alive(2.7)
    outs += run_seq(sup, 2.701, 2.8, 2.0, seq0=2801)
    assert not events_of(outs, "SERVICE_RESTART") and sup.lapses == 2
    # a process restarted meanwhile (numbering from 1 again) is a restart, told the same way
    sup.assist_lost(2.8)
    run_seq(sup, 2.801, 2.9, None, 0)
    sup.assist_alive(2.9)
    outs = run_seq(sup, 2.901, 3.0, 2.0, seq0=1)
    ev = events_of(outs, "SERVICE_RESTART")
    assert len(ev) == 1 and sup.restarts["assist"] == 1 and sup.lapses == 2


def test_restarted_simulator_driver_seq_resyncs():
    """A restarted simulator: the driver input's sequence drops back to 1."""
    sup = SafetySupervisor()
    run_seq(sup, 0.0, 1.0, 1.0, seq0=1, dseq0=25000 - 1000)
    outs = run_seq(sup, 1.001, 1.8, 1.0, seq0=1001, dseq0=1)
    ev = events_of(outs, "SERVICE_RESTART")
    assert [e.source for _, e in ev] == ["driver"] and sup.restarts["driver"] == 1
    assert outs[-1][1].mode == "active" and sup.torque == pytest.approx(1.0)


def test_future_check_uses_the_clock_at_receipt_not_the_last_step():
    """Item 4a: a loop running 12 ms late stamped fresh commands "in the future"."""
    clock = [0.0]
    sup = SafetySupervisor(clock=lambda: clock[0])
    for k in range(101):
        clock[0] = k * DT
        sup.on_driver(0.0, clock[0])
        sup.on_assist(1.0, clock[0])
        sup.step(clock[0])
    assert sup.mode == "active"
    clock[0] = 0.112                     # the loop is late: receipt 12 ms after the last step
    assert sup.on_assist(1.5, 0.112, None)
    assert sup.on_driver(0.0, 0.112)
    out = sup.step(0.112)
    assert [e.kind for e in out.events] == [] and out.requested == 1.5
    # a stamp really ahead of the clock is still rejected with an event
    assert not sup.on_assist(1.0, 0.112 + 0.05)
    assert [e.kind for e in sup.step(0.113).events] == ["BAD_MESSAGE"]


def test_stall_does_not_become_a_torque_step():
    """Item 4b: after a 24.5 ms stall one step went from 0 to 1.47 N m (60 N m/s * 24.5 ms)."""
    cfg = SafetyConfig(rearm_rate=60.0)
    clock = [0.1245]
    sup = SafetySupervisor(cfg, period=DT, clock=lambda: clock[0])
    run(sup, 0.0, 0.1, assist=0.0)
    sup.on_driver(0.0, 0.1245)
    sup.on_assist(3.0, 0.1245)
    out = sup.step(0.1245)
    assert 0.0 < out.torque <= 60.0 * 2 * DT + 1e-12     # at most two periods of rise
    # a fade still uses the whole elapsed time (the deadline holds through a stall)
    clock[0] = 1.0
    t_last = run(sup, 0.1255, 0.3, assist=3.0)[-1][0]
    assert sup.torque == pytest.approx(3.0)
    sup.assist_lost(t_last)
    clock[0] = t_last + 0.0245
    sup.on_driver(0.0, clock[0])
    out = sup.step(clock[0])
    assert out.torque == pytest.approx(3.0 - cfg.fade_rate * 0.0245)


def test_estop_release_ramps_in_from_zero_at_iso_rate_and_says_so():
    """Item 4c: after RELEASE the torque went straight toward the request at the slew rate."""
    cfg = SafetyConfig(accel_per_torque=0.79)
    sup = SafetySupervisor(cfg)
    run(sup, 0.0, 1.0, assist=3.0)
    sup.emergency_stop(reason="key e")
    run(sup, 1.001, 1.02, assist=3.0)    # released before the torque reached zero
    assert sup.torque > 0.0
    sup.clear_emergency_stop(reason="alice (session): key r")
    outs = run(sup, 1.021, 2.0, assist=3.0)
    ev = events_of(outs, "RESUMED")
    assert len(ev) == 1 and ev[0][1].source == "command"
    assert ev[0][1].reason.startswith("alice (session): key r; torque ramps in from zero at 6.33 N m/s")
    k0 = assert_ramp_from_zero(outs, cfg.ramp_rate, cfg.effective_cap)
    t0 = outs[k0][0]
    # 3 N m at 5 m/s^3 / 0.79 (m/s^2)/(N m): 0.47 s, not the 50 ms of the slew limit
    t_full = next(t for t, o in outs if o.torque == pytest.approx(3.0))
    assert t_full - t0 == pytest.approx(3.0 / cfg.ramp_rate, abs=2 * DT)


# ---------------------------------------------------------------- properties
# The scenario strategy draws programs of segments, each hundreds of 1 kHz steps long: drive
# (requests up to twice the cap), assistance silence, liveliness loss and return, input
# silence, e-stop and release, driver override, ISO-limit lateral acceleration, clock jumps
# and clocks that do not advance, sequence restarts and 64-bit wraps of the assistance and of
# the simulator, and garbage (NaN, inf, strings, future stamps, duplicates). Every step is
# checked against the bounds; every example records what it reached, and the test fails if
# the stated shares are not met (a strategy that stops exploring fails).
#
# Number of examples: 200 scenarios, median ~3700 steps (~0.7 M supervisor steps in all), take
# ~11 s here at load 6 on 2 cores (44 s at load 15), so a few tens of seconds in CI: enough that every segment kind occurs in well over a hundred
# examples in many orders and configurations, and the shares below are measured over a sample
# whose binomial standard deviation is ~3.5 points (thresholds >= 15 points below the measured
# shares, so a pass is not luck and a strategy that stops exploring fails).
PROPERTY_EXAMPLES = 200

SEGMENTS = ("drive", "big", "silence", "lost", "input_silence", "estop", "override", "lateral",
            "clock_jump", "clock_freeze", "restart", "wrap", "sim_restart", "garbage")


@st.composite
def scenarios(draw):
    cfg = draw(st.builds(
        SafetyConfig,
        torque_cap=st.floats(0.5, 3.0),
        slew_rate=st.floats(60.0, 500.0),
        accel_per_torque=st.one_of(st.just(0.0), st.floats(0.2, 2.0)),
        rearm_rate=st.one_of(st.just(0.0), st.floats(5.0, 100.0)),
    ))
    cap = cfg.effective_cap
    n_ramp = int(cap / cfg.ramp_rate / DT) + 50        # steps for a ramp from zero to the cap
    request = st.one_of(st.floats(0.8 * cap, 2.0 * cap), st.floats(-2.0 * cap, -0.8 * cap),
                        st.floats(-cap, cap))
    first = draw(st.tuples(st.just("drive"), st.integers(n_ramp, 2 * n_ramp + 200),
                           st.sampled_from([1.5 * cap, -1.5 * cap])))
    # a random half (at least) of the fault kinds, in random order, each after a drive that
    # may or may not reach the cap first
    order = draw(st.permutations(SEGMENTS[1:]))
    k = draw(st.integers(len(order) // 2, len(order)))
    segs = [first]
    for kind in order[:k]:
        n = draw(st.integers(20, 400))
        req = draw(request)
        if draw(st.booleans()):
            segs.append(("drive", n_ramp, math.copysign(1.5 * cap, req or 1.0)))
        else:
            segs.append(("drive", draw(st.integers(20, 2 * n_ramp)), draw(request)))
        segs.append((kind, n, req))
    return cfg, segs, draw(st.integers(0, 2**32 - 1))


class Checker:
    """Runs a scenario through a supervisor and checks every step against the bounds."""

    def __init__(self, cfg: SafetyConfig, seed: int) -> None:
        import random

        self.cfg, self.cap = cfg, cfg.effective_cap
        self.rng = random.Random(seed)
        self.clock = 0.0
        self.sup = SafetySupervisor(cfg, period=DT, clock=lambda: self.clock)
        self.now = 0.0
        self.prev = 0.0
        self.aseq = 0
        self.dseq = 0
        self.last_assist = -math.inf     # stamp of the last accepted command
        self.lost_at = -math.inf
        self.estop_at = None
        self.driver_silent_since = None
        self.envelope = None             # external ramp model after restart / release events
        self.seen = {k: False for k in ("cap", "fade_from_cap", "restart", "resumed_after_restart",
                                        "estop_release", "override", "jump", "freeze", "lateral",
                                        "sim_restart", "wrap", "bad")}
        self.steps = 0

    def feed(self, request, driver=0.0, ay=None, assist=True, drive=True, garbage=False, dt=None):
        """One control period (or a stall of ``dt``): samples received in between, then the step."""
        if dt is None:
            dt = DT * self.rng.uniform(0.5, 1.5)
            t_recv = self.now + dt * self.rng.uniform(0.0, 1.0)
        else:  # a stalled loop: the samples arrived during the stall
            t_recv = self.now + dt * self.rng.uniform(0.9, 1.0)
        self.clock = t_recv
        if drive:
            self.dseq += 1
            self.sup.on_driver(driver, t_recv, self.dseq)
        if assist:
            self.aseq += 1
            if self.sup.on_assist(request, t_recv, self.aseq):
                self.last_assist = t_recv
        if ay is not None:
            self.sup.on_vehicle(ay, t_recv, self.dseq)
        if garbage:
            g = self.rng.choice([math.nan, math.inf, -math.inf, "x", None, 1e308])
            self.sup.on_assist(g, t_recv, self.aseq + 1)
            self.sup.on_driver(g, t_recv)
            self.sup.on_assist(request * 10, t_recv + 0.5, self.aseq + 2)   # future stamp
            self.sup.on_assist(request * 10, t_recv, self.aseq - 2)         # reordered
            self.sup.on_vehicle(g, t_recv)
        self.step(self.now + dt)

    def step(self, t, advance=True):
        c, sup = self.cfg, self.sup
        self.clock = max(self.clock, t) if math.isfinite(t) else self.clock
        out = sup.step(t)
        self.steps += 1
        T = out.torque
        ok_clock = math.isfinite(t) and t >= self.now
        dt = t - self.now if ok_clock else 0.0
        assert math.isfinite(T) and abs(T) <= self.cap + 1e-12, (T, self.cap)
        assert abs(T - self.prev) <= c.slew_rate * dt + 1e-9, (self.prev, T, dt)
        shrinking = abs(T) <= abs(self.prev) and T * self.prev >= 0.0
        if not shrinking:  # ISO 11270 rise rate, over at most two periods of elapsed time
            assert abs(T - self.prev) <= c.rise_rate * min(dt, 2 * DT) + 1e-9, (self.prev, T, dt)
        kinds_ = [e.kind for e in out.events]
        for e in out.events:
            if (e.kind == "SERVICE_RESTART" and e.source in ("assist", "driver")) or \
                    (e.kind == "RESUMED" and e.source == "command"):
                self.envelope = ("hold", 0.0)
            if e.kind == "DRIVER_OVERRIDE":
                self.seen["override"] = True
            if e.kind in ("LATERAL_ACCELERATION", "LATERAL_JERK"):
                self.seen["lateral"] = True
            if e.kind in ("BAD_MESSAGE", "NON_FINITE_INPUT"):
                self.seen["bad"] = True
        # ramp from zero after a restart or a release (external model of the promise)
        if self.envelope is not None:
            state, env = self.envelope
            if state == "hold":
                assert shrinking, "the torque rises before going through zero after a re-arm"
                if self.prev == 0.0 or T == 0.0:
                    self.envelope = ("ramp", 0.0) if T == 0.0 else ("ramp", abs(T))
                    assert abs(T) <= c.ramp_rate * min(dt, 2 * DT) + 1e-9
            else:
                env += c.ramp_rate * min(dt, 2 * DT)
                assert abs(T) <= env + 1e-9, (T, env)
                self.envelope = None if env >= self.cap else ("ramp", env)
        # deadlines of the watchdogs, e-stop and liveliness loss; q: one control period (the
        # longest of the jittered 1 kHz steps) of quantisation: the step after the deadline
        if ok_clock:
            q = 1.5 * DT + 1e-9
            if t - self.last_assist > c.assist_timeout + c.fade_time + q:
                assert T == 0.0, ("assistance silent", t - self.last_assist, T)
            if t - self.lost_at > c.fade_time + q and self.last_assist < self.lost_at:
                assert T == 0.0, ("assistance lost", T)
            if self.estop_at is not None and t - self.estop_at[0] > self.estop_at[1] / c.slew_rate + q:
                assert T == 0.0, ("e-stop", T)
            if self.driver_silent_since is not None and \
                    t - self.driver_silent_since > c.input_timeout + self.cap / c.slew_rate + q:
                assert T == 0.0, ("input silent", T)
            self.now = t
        if abs(T) >= self.cap * (1 - 1e-9):
            self.seen["cap"] = True
        if self.seen["restart"] and abs(T) > 0.0 and "SERVICE_RESTART" not in kinds_:
            self.seen["resumed_after_restart"] = True
        self.prev = T
        return out

    def run(self, segs):
        c = self.cfg
        for kind, n, req in segs:
            if kind in ("drive", "big"):
                r = req * (3.0 if kind == "big" else 1.0)
                for _ in range(n):
                    self.feed(r, driver=0.3 * math.copysign(1.0, r))
            elif kind in ("silence", "lost"):
                at_cap = abs(self.prev) >= 0.9 * self.cap
                if kind == "lost":
                    self.sup.assist_lost(self.now)
                    self.lost_at = self.now
                for _ in range(n):
                    self.feed(req, assist=False)
                if at_cap and self.prev == 0.0:
                    self.seen["fade_from_cap"] = True
                if kind == "lost":
                    self.sup.assist_alive(self.now)
                    self.aseq = 0
            elif kind == "input_silence":
                self.driver_silent_since = self.last_driver_stamp()
                for _ in range(n):
                    self.feed(req, drive=False)
                self.driver_silent_since = None
            elif kind == "estop":
                self.sup.emergency_stop(reason="property")
                self.estop_at = (self.now, abs(self.prev))
                for _ in range(n):
                    self.feed(req)
                self.estop_at = None
                self.sup.clear_emergency_stop(reason="property")
                self.seen["estop_release"] = True
            elif kind == "override":
                for _ in range(n + int(c.override_time / DT)):
                    self.feed(req, driver=-math.copysign(c.override_torque * 1.3, req))
            elif kind == "lateral":
                # at least 1.5 s: the monitor measures the torque-to-a_y gain over a 1 s window
                for _ in range(max(n, int(1.5 / DT))):
                    self.feed(req, ay=math.copysign(c.max_lateral_accel * 1.2, self.prev or req))
            elif kind == "clock_jump":
                # a stall in the middle of a rise (a reversal of the request), samples fresh at
                # its end, or a bare jump of the clock
                self.seen["jump"] = True
                for _ in range(min(n, 30)):
                    self.feed(-req)
                stall = self.rng.choice([0.0245, 0.1, 2.0, 1e4])
                if self.rng.random() < 0.75:
                    self.feed(req, dt=stall)
                else:
                    self.step(self.now + stall)
            elif kind == "clock_freeze":
                self.seen["freeze"] = True
                for _ in range(min(n, 50)):
                    self.feed_frozen(req)
            elif kind in ("restart", "wrap"):
                self.seen["restart"] = True
                if kind == "wrap":
                    self.seen["wrap"] = True
                    self.aseq = 2**64 - 3
                    for _ in range(3):
                        self.feed(req)
                self.aseq = 0          # next command carries seq 1
            elif kind == "sim_restart":
                self.seen["sim_restart"] = True
                for _ in range(n // 4):  # the simulator is down for a while, then starts again at 1
                    self.feed(req, drive=False)
                self.dseq = 0
            elif kind == "garbage":
                for _ in range(n):
                    self.feed(req, garbage=True)

    def last_driver_stamp(self):
        return self.clock

    def feed_frozen(self, req):
        self.sup.on_driver(0.0, self.now, None)
        self.step(self.rng.choice([self.now, self.now - 0.01, math.nan, -math.inf]))


def test_property_bounds_deadlines_and_ramps_over_long_scenarios():
    """Within the cap, the slew bound and the ISO rise rate at every step; watchdog, e-stop and
    liveliness deadlines met; ramps from zero after restarts and releases; and the examples
    really reached the cap, faded from it, restarted and came back."""
    counts: dict[str, int] = {}
    steps: list[int] = []

    @settings(max_examples=PROPERTY_EXAMPLES, deadline=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(scn=scenarios())
    def prop(scn):
        cfg, segs, seed = scn
        chk = Checker(cfg, seed)
        chk.run(segs)
        steps.append(chk.steps)
        counts["examples"] = counts.get("examples", 0) + 1
        for k, v in chk.seen.items():
            counts[k] = counts.get(k, 0) + int(v)

    prop()
    n = counts["examples"]
    share = {k: counts[k] / n for k in counts if k != "examples"}
    print(f"\n{n} examples, steps median {sorted(steps)[len(steps) // 2]} min {min(steps)}; shares "
          + " ".join(f"{k}={v:.2f}" for k, v in sorted(share.items())))
    assert sorted(steps)[len(steps) // 2] >= 1000 and min(steps) >= 300
    # stated shares (measured at 150 examples: cap 1.00, fade_from_cap 0.37, restart 0.92,
    # resumed_after_restart 0.87, the others 0.62-0.89)
    assert share["cap"] >= 0.9, share
    assert share["fade_from_cap"] >= 0.2, share
    assert share["restart"] >= 0.6 and share["resumed_after_restart"] >= 0.6, share
    for k in ("estop_release", "override", "jump", "freeze", "sim_restart", "wrap", "bad"):
        assert share[k] >= 0.4, (k, share)
    # lateral: 0.39-0.64 over 5 runs of 200 examples (the draws are not replayed): 0.4 failed 1 in 5
    assert share["lateral"] >= 0.25, share


@settings(max_examples=200, deadline=None)
@given(last=st.integers(REORDER_WINDOW + 2, 2**64 - 1), first=st.integers(1, REORDER_WINDOW + 1),
       value=st.floats(-3.0, 3.0))
def test_property_restart_never_locks_out(last, first, value):
    """Whatever the last sequence number of the old incarnation, the new one (from 1, or its
    first samples lost) is accepted at once, with an event."""
    sup = SafetySupervisor()
    sup.on_driver(0.0, 0.0)
    assert sup.on_assist(0.0, 0.0, last)
    sup.step(0.0)
    accepted = sup.on_assist(value, 0.001, first if first <= 1 or last - first > REORDER_WINDOW else 1)
    assert accepted
    assert [e.kind for e in sup.step(0.001).events] == ["SERVICE_RESTART"]


def test_liveliness_back_after_the_first_commands_does_not_dip_the_ramp():
    """The new incarnation's commands may arrive before its liveliness token: the ramp they
    started goes on (no second fade), and the restart is still recorded."""
    cfg = SafetyConfig()
    sup = SafetySupervisor(cfg)
    run_seq(sup, 0.0, 1.0, 2.0, seq0=500)
    sup.assist_lost(1.0)
    run_seq(sup, 1.001, 1.2, None, 0)
    outs = run_seq(sup, 1.201, 1.3, 2.0, seq0=1)
    before = sup.torque
    assert 0.0 < before < 2.0
    sup.assist_alive(1.3)
    outs += run_seq(sup, 1.301, 1.8, 2.0, seq0=101)
    ts = [o.torque for _, o in outs]
    assert all(b >= a for a, b in zip(ts, ts[1:])), "the ramp dipped"
    ev = events_of(outs, "SERVICE_RESTART")
    assert len(ev) == 1 and "already ramp in from zero" in ev[0][1].reason
    assert sup.torque == pytest.approx(2.0)
