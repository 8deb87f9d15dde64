"""Safety supervisor (services/adapters/safety.py): limits, watchdogs, override, e-stop, ISO 11270."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.adapters.safety import (
    SafetyConfig, SafetySupervisor, accel_per_torque_from_vehicle,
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
    sup = SafetySupervisor()
    outs = run(sup, 0.0, 0.2, assist=1.5)
    torques = [o.torque for _, o in outs]
    assert torques[-1] == pytest.approx(1.5)
    # 60 N m/s: 1.5 N m takes 25 ms
    assert torques[10] == pytest.approx(0.6, abs=1e-9)
    assert outs[-1][1].mode == "active"
    outs = run(sup, 0.201, 0.4, assist=50.0)
    assert max(abs(o.torque) for _, o in outs) == pytest.approx(3.0)
    assert "TORQUE_LIMIT" in kinds(outs)
    assert kinds(outs).count("TORQUE_LIMIT") == 1  # one event per engagement, not per step


def test_no_driver_input_means_zero():
    sup = SafetySupervisor()
    outs = run(sup, 0.0, 0.1, assist=2.0, driver=None)
    assert all(o.torque == 0.0 for _, o in outs)
    assert outs[-1][1].mode == "input_stale"


def test_assist_watchdog_fades_within_100ms():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.2, assist=-3.0)
    assert sup.torque == pytest.approx(-3.0)
    last_cmd = 0.2
    outs = run(sup, 0.201, 0.4, assist=None)
    zero_at = next(t for t, o in outs if o.torque == 0.0)
    assert zero_at - last_cmd <= 0.100 + 1e-9
    # the fade starts only after the 20 ms timeout: torque held until then
    assert all(o.torque == pytest.approx(-3.0) for t, o in outs if t - last_cmd <= 0.020 - 1e-9)
    # a linear, monotonic fade
    mags = [abs(o.torque) for _, o in outs]
    assert all(b <= a + 1e-12 for a, b in zip(mags, mags[1:]))
    assert "STALE_INPUT" in kinds(outs)
    # assistance back: re-engages with the slew limit and reports it
    outs = run(sup, 0.401, 0.5, assist=1.0)
    assert sup.torque == pytest.approx(1.0) and "RESUMED" in kinds(outs)


def test_driver_input_silent_zeroes_fast():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.2, assist=3.0)
    outs = run(sup, 0.201, 0.4, assist=3.0, driver=None)
    zero_at = next(t for t, o in outs if o.torque == 0.0)
    # 50 ms input timeout + 3 N m at 60 N m/s = 100 ms
    assert zero_at - 0.2 <= 0.1 + 1e-9
    assert outs[-1][1].mode == "input_stale"


def test_assist_lost_starts_fade_immediately():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.1, assist=3.0)
    sup.assist_lost(0.1)
    outs = run(sup, 0.101, 0.2, assist=None)
    zero_at = next(t for t, o in outs if o.torque == 0.0)
    assert zero_at - 0.1 <= 0.060 + 1e-9
    assert "SERVICE_RESTART" in kinds(outs)


def test_driver_override_fades_and_releases():
    cfg = SafetyConfig()
    sup = SafetySupervisor(cfg)
    run(sup, 0.0, 0.1, assist=2.0, driver=0.5)
    assert sup.torque == pytest.approx(2.0)
    # a short opposing push does not override
    run(sup, 0.101, 0.1 + cfg.override_time / 2, assist=2.0, driver=-4.0)
    run(sup, 0.2, 0.3, assist=2.0, driver=0.0)
    assert sup.mode == "active"
    # a sustained one does, and the torque fades within fade_time
    outs = run(sup, 0.301, 0.8, assist=2.0, driver=-4.0)
    ev = [(t, e) for t, o in outs for e in o.events if e.kind == "DRIVER_OVERRIDE"]
    assert len(ev) == 1
    t_ov = ev[0][0]
    assert t_ov - 0.301 == pytest.approx(cfg.override_time, abs=2 * DT)
    assert all(o.torque == 0.0 for t, o in outs if t >= t_ov + cfg.fade_time + DT)
    # pushing along with the assistance is never an override
    sup2 = SafetySupervisor(cfg)
    outs = run(sup2, 0.0, 1.0, assist=2.0, driver=5.0)
    assert "DRIVER_OVERRIDE" not in kinds(outs)
    # letting go re-engages after release_time
    outs = run(sup, 0.801, 0.8 + cfg.release_time + 0.1, assist=2.0, driver=0.0)
    assert "RESUMED" in kinds(outs) and sup.torque == pytest.approx(2.0)


def test_emergency_stop_latched():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.1, assist=3.0)
    sup.emergency_stop(reason="operator key")
    outs = run(sup, 0.101, 0.5, assist=3.0)
    assert outs[-1][1].torque == 0.0 and outs[-1][1].mode == "estop"
    assert kinds(outs).count("EMERGENCY_STOP") == 1
    assert next(t for t, o in outs if o.torque == 0.0) - 0.1 <= 3.0 / 60.0 + 2 * DT
    sup.clear_emergency_stop()
    run(sup, 0.501, 0.7, assist=3.0)
    assert sup.torque == pytest.approx(3.0)


def test_iso_model_bound_limits_torque_and_rise_rate():
    g = 1.2  # m/s^2 per N m
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=g))
    outs = run(sup, 0.0, 2.0, assist=3.0)
    ts = [o.torque for _, o in outs]
    assert max(ts) * g <= 3.0 + 1e-9
    rates = [(b - a) / DT for a, b in zip(ts, ts[1:])]
    assert max(rates) * g <= 5.0 + 1e-6


def test_iso_measured_lateral_acceleration_fades_assistance():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.1, assist=2.0, ay=1.0)
    outs = run(sup, 0.101, 0.3, assist=2.0, ay=3.5)  # over the limit, same direction as the torque
    assert "LATERAL_ACCELERATION" in kinds(outs)
    assert outs[-1][1].torque == 0.0 and outs[-1][1].mode == "lateral"
    outs = run(sup, 0.301, 1.0, assist=2.0, ay=1.0)
    assert "RESUMED" in kinds(outs) and sup.torque == pytest.approx(2.0)
    # against the torque: the assistance is not the cause, no intervention
    sup = SafetySupervisor()
    outs = run(sup, 0.0, 0.3, assist=2.0, ay=-3.5)
    assert "LATERAL_ACCELERATION" not in kinds(outs)


def test_iso_measured_jerk():
    sup = SafetySupervisor()
    run(sup, 0.0, 0.1, assist=2.0, ay=0.0)
    outs = run(sup, 0.101, 0.5, assist=2.0, ay=lambda t: 20.0 * (t - 0.1) if t < 0.2 else 2.0)
    assert "LATERAL_JERK" in kinds(outs)


def test_rejections_non_finite_future_duplicate_reordered():
    sup = SafetySupervisor()
    sup.step(0.0)
    assert not sup.on_assist(float("nan"), 0.0)
    assert not sup.on_assist(1.0, float("inf"))
    assert not sup.on_assist("x", 0.0)
    assert not sup.on_assist(1.0, 10.0)  # future stamp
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


# ---------------------------------------------------------------- properties
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
value = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0]))
dt_s = st.one_of(st.floats(min_value=0.0, max_value=0.05), st.sampled_from([0.0, 0.001, -0.01, math.nan]))
op = st.one_of(
    st.tuples(st.just("assist"), value, st.floats(-0.2, 0.05), st.one_of(st.none(), st.integers(0, 50))),
    st.tuples(st.just("driver"), value, st.floats(-0.2, 0.05), st.one_of(st.none(), st.integers(0, 50))),
    st.tuples(st.just("vehicle"), value, st.floats(-0.2, 0.05), st.none()),
    st.tuples(st.just("step"), dt_s, st.just(0.0), st.none()),
    st.tuples(st.just("estop"), st.just(0.0), st.just(0.0), st.none()),
    st.tuples(st.just("clear"), st.just(0.0), st.just(0.0), st.none()),
    st.tuples(st.just("lost"), st.just(0.0), st.just(0.0), st.none()),
)
configs = st.builds(
    SafetyConfig,
    torque_cap=st.floats(0.5, 3.0),
    slew_rate=st.floats(60.0, 500.0),
    accel_per_torque=st.one_of(st.just(0.0), st.floats(0.1, 3.0)),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cfg=configs, ops=st.lists(op, max_size=300))
def test_property_torque_always_within_cap_and_slew(cfg, ops):
    sup = SafetySupervisor(cfg)
    now = 0.0
    prev_t, prev_torque = None, 0.0
    cap = cfg.effective_cap
    for kind, v, off, seq in ops:
        if kind == "step":
            cand = now + v if isinstance(v, float) else now
            out = sup.step(cand)
            if math.isfinite(cand) and (prev_t is None or cand >= prev_t):
                advanced = 0.0 if prev_t is None else cand - prev_t
                prev_t = now = cand
            else:
                advanced = 0.0
            assert math.isfinite(out.torque)
            assert abs(out.torque) <= cap + 1e-12
            assert abs(out.torque - prev_torque) <= cfg.slew_rate * advanced + 1e-9
            prev_torque = out.torque
        elif kind == "assist":
            sup.on_assist(v, now + off, seq)
        elif kind == "driver":
            sup.on_driver(v, now + off, seq)
        elif kind == "vehicle":
            sup.on_vehicle(v, now + off, seq)
        elif kind == "estop":
            sup.emergency_stop()
        elif kind == "clear":
            sup.clear_emergency_stop()
        else:
            sup.assist_lost(now)


@settings(max_examples=100, deadline=None)
@given(values=st.lists(value, min_size=1, max_size=200), cut=st.integers(0, 199))
def test_property_silence_always_reaches_zero_within_100ms(values, cut):
    """Whatever the assistance sent before falling silent, the torque is zero 100 ms later."""
    sup = SafetySupervisor()
    t = 0.0
    for k, v in enumerate(values[: cut + 1]):
        t = k * DT
        sup.on_driver(0.0, t)
        sup.on_assist(v, t)
        sup.step(t)
    t_last = t
    while t < t_last + 0.100 - 1e-9:
        t += DT
        sup.on_driver(0.0, t)
        out = sup.step(t)
    assert out.torque == 0.0
