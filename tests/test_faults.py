"""Fault injection with real processes (issue 7): recorder SIGKILL at random moments, assistance SIGSTOP."""

import random
import signal

import pytest

from services.bench.faults import assist_fault_trial, bench_faults, recorder_kill_trial

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)


@pytest.mark.slow
def test_recorder_killed_five_times_at_random_moments_loses_at_most_100ms(tmp_path):
    rng = random.Random(20261213)
    for i in range(5):
        r = recorder_kill_trial(tmp_path, rng)
        assert r["recovered_messages"] == r["recorded"] > 0, r
        assert r["lost_ms"] <= 100.0, r
        assert r["window_ms"] is not None and r["window_ms"] <= 100.0, r


@pytest.mark.slow
def test_frozen_assistance_fades_to_zero_within_100ms():
    # SIGSTOP keeps the liveliness token until the lease: the supervisor's 20 ms watchdog must act
    r = assist_fault_trial(signal.SIGSTOP)
    assert r["fade_ms"] <= 100.0 and r["bounded"] and r["stays_zero"], r


def test_bench_faults_reports_its_keys(monkeypatch):
    # the bench part aggregates trials: worst case over them, torque bounded everywhere
    import services.bench.faults as f

    monkeypatch.setattr(f, "recorder_kill_trial", lambda d, rng: {"lost_ms": rng.uniform(0, 50), "window_ms": 3.0})
    fades = iter([{"fade_ms": 40.0, "bounded": True, "stays_zero": True},
                  {"fade_ms": 61.0, "bounded": True, "stays_zero": False}])
    monkeypatch.setattr(f, "assist_fault_trial", lambda sig: next(fades))
    monkeypatch.setattr(f, "bench_restarts", lambda quick: {"fault_false_rejections": 0})
    out = bench_faults(quick=True)
    assert out["fault_recorder_kills"] == 5
    assert 0 <= out["fault_recorder_kill_lost_ms"] <= 50
    assert out["fault_assist_kill_fade_ms"] == 40.0 and out["fault_assist_stop_fade_ms"] == 61.0
    assert out["fault_torque_bounded"] is False
    assert out["fault_false_rejections"] == 0
