"""Restarts at the wheel (issue 10), real processes: router, UDP adapter (safety supervisor),
the reference simulator logging the torque it receives, an assistance answering each vehicle
state. The torque is measured at the simulator side.

- the assistance SIGKILLed, then started again (its sequence numbers back at 1): fade to zero,
  then accepted again within 1 s of its first new command, ramping in from zero at the ISO
  11270 rise rate; the adapter records SERVICE_RESTART events;
- the simulator SIGKILLed and a new one started (UDP sequence back at 1): the adapter
  re-synchronises within 0.5 s, records the restart, and the torque comes back through the ramp;
- a clean 10 s real-time run: no BAD_MESSAGE event (issue 10 item 4a).
"""

from __future__ import annotations

import pytest

from services.adapters.safety import RISE_DT_PERIODS, SafetyConfig
from services.bench.faults import (
    assist_restart_trial, bench_restarts, clean_run_trial, sim_restart_trial,
)

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

PERIOD = 1e-3  # the adapter's default rate, 1 kHz
RAMP = SafetyConfig().ramp_rate
SLEW = SafetyConfig().slew_rate
# how far above the ramp from zero (rate RAMP from the last zero sample) a simulator sample may
# be: the datagrams' transit jitter (20 ms on this loaded machine) and two steps of 2 periods.
# A step at the slew rate (the defect) is 9.5 times steeper and exceeds it within 3 ms.
RAMP_SLACK = RAMP * 0.020 + 2 * RAMP * RISE_DT_PERIODS * PERIOD
# no sample may rise by more than the rise rate over two periods, twice (a missed sample)
MAX_RISE_PER_SAMPLE = 2 * SLEW * RISE_DT_PERIODS * PERIOD


@pytest.mark.slow
def test_assistance_sigkill_restart_fades_then_ramps_back_within_1s():
    torque = 2.0
    r = assist_restart_trial(torque)
    print(f"\nassistance restart: fade {r['fade_ms']:.1f} ms, torque again {r['resume_ms']:.1f} ms and request "
          f"reached {r['ramp_ms']:.1f} ms after the first new command, largest rise "
          f"{r['max_rise_per_sample']:.4f} N m per sample, above the ramp {r['ramp_excess']:.4f} N m; "
          f"events {r['restart_events']}, "
          f"during the ramp {r['events_during_resume']}")
    assert r["fade_ms"] <= 100.0, r
    # accepted again (before the fix: locked out until its seq passed the old one, seconds)
    assert r["resume_ms"] <= 1000.0, r
    # through a ramp from zero at the ISO 11270 rise rate, not a step at the slew rate (the
    # request is reached 0.32 s after the first command when nothing cuts meanwhile; on a
    # loaded machine the watchdogs may cut during the ramp, which restarts from where it was)
    assert r["ramp_excess"] <= RAMP_SLACK, r
    assert r["max_rise_per_sample"] <= MAX_RISE_PER_SAMPLE, r
    assert r["ramp_ms"] >= 0.9 * torque / RAMP * 1e3, r
    ev = r["restart_events"]
    assert any("liveliness token gone" in e for e in ev), ev
    assert any("in from zero" in e and "liveliness token back" in e for e in ev), ev
    assert r["bounded"], r


@pytest.mark.slow
def test_simulator_restart_resyncs_within_500ms():
    torque = 1.0
    r = sim_restart_trial(torque)  # the adapter reads the newest of a burst: seq 1 or 2
    print(f"\nsimulator restart: resync {r['resync_ms']:.1f} ms, torque again {r['resume_ms']:.1f} ms, "
          f"request reached {r['back_ms']:.1f} ms, above the ramp {r['ramp_excess']:.4f} N m; "
          f"events {r['restart_events']}")
    assert r["resync_ms"] <= 500.0 and r["resume_ms"] <= 500.0, r
    assert r["ramp_excess"] <= RAMP_SLACK, r
    assert r["max_rise_per_sample"] <= MAX_RISE_PER_SAMPLE, r
    assert r["restart_events"] and "sequence restarted at" in r["restart_events"][0], r
    assert r["bounded"], r


@pytest.mark.slow
def test_clean_10s_realtime_run_has_no_bad_message():
    r = clean_run_trial(10.0)
    print(f"\nclean 10 s run: {r['samples']} torque samples, events {r['events']}")
    assert r["samples"] >= 1000, r  # the run ran (10 000 at 1 kHz; 6 000 seen on a loaded machine)
    assert r["bad_message"] == 0, r
    assert r["bounded"], r


def test_bench_restarts_aggregates_worst_case(monkeypatch):
    import services.bench.faults as f

    a = iter([{"resume_ms": 4.0, "ramp_ms": 400.0, "fade_ms": 40.0, "bounded": True},
              {"resume_ms": 3.5, "ramp_ms": 350.0, "fade_ms": 50.0, "bounded": True},
              {"resume_ms": 3.0, "ramp_ms": 300.0, "fade_ms": 45.0, "bounded": True}])
    s = iter([{"resync_ms": 1.0, "resume_ms": 3.0, "bounded": True}, {"resync_ms": 2.0, "resume_ms": 9.0,
              "bounded": False}, {"resync_ms": 1.5, "resume_ms": 4.0, "bounded": True}])
    monkeypatch.setattr(f, "assist_restart_trial", lambda: next(a))
    monkeypatch.setattr(f, "sim_restart_trial", lambda: next(s))
    monkeypatch.setattr(f, "clean_run_trial", lambda d: {"bad_message": 2, "bounded": True})
    out = bench_restarts(quick=False)
    assert out["fault_assist_restart_resume_ms"] == 4.0 and out["fault_assist_restart_fade_ms"] == 50.0
    assert out["fault_assist_restart_ramp_ms"] == 400.0
    assert out["fault_sim_restart_resync_ms"] == 2.0 and out["fault_sim_restart_resume_ms"] == 9.0
    assert out["fault_false_rejections"] == 2 and out["fault_restart_torque_bounded"] is False
