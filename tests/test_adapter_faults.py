"""Faults of the wheel adapter itself (issue 10), torque measured at the device boundary.

The adapter runs as a real process (``--source fake-wheel --fake-wheel-socket``) against a
:class:`~services.adapters.wheel_fake.FakeFFServer` living in the test process: the device
models replay-length expiry and the kernel's erase when the event file closes (process death
included), and records the exact instant its force reaches zero.
"""

from __future__ import annotations

import signal
import threading
import time

import pytest

from services.adapters.node import LOOP_STALL_S, SESSION_LEASE_MS
from services.adapters.wheel import MAX_REPLAY_LENGTH, WheelCalibration
from services.bench.faults import WheelFaultRig, adapter_fault_trial

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPLAY_MS = WheelCalibration().replay_length * 1e3
# the fake device is served by a thread of this (busy) process: a refresh the adapter sent just
# before its SIGSTOP may be applied a little later than a kernel ioctl would be
SERVER_SLACK_MS = 20.0


@pytest.mark.slow
def test_sigstop_at_cap_device_torque_zero_within_replay_length():
    r = adapter_fault_trial(signal.SIGSTOP)
    assert r["zero_ms"] <= REPLAY_MS + SERVER_SLACK_MS and r["zero_ms"] <= MAX_REPLAY_LENGTH * 1e3, r
    assert r["stays_zero"] and r["bounded"] and r["resumed"], r
    # after SIGCONT the torque restarts from zero: no level at the device above what resume_slew
    # allows since SIGCONT (plus one device level). A fixed "first level <= 25 % of the cap"
    # assumed four uploads within the 33 ms ramp; under load the adapter's loop uploads less
    # often and it failed on a correct ramp ([0, 0, 22912, 22912, 26214]).
    from services.adapters.wheel import WheelCalibration

    cal = WheelCalibration()
    assert r["resume_forces"] and r["resume_forces"][-1] == max(r["resume_forces"]), r["resume_forces"]
    per_nm = r["resume_forces"][-1] / 2.0            # device levels per N m (the trial's 2 N m cap)
    for t, f in zip(r["resume_forces_t"], r["resume_forces"]):
        assert abs(f) <= cal.resume_slew * t * per_nm + 1, (t, f, r["resume_forces"], r["resume_forces_t"])


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT])
def test_signal_inside_upload_exits_clean_with_zero_torque_and_effect_erased(sig):
    r = adapter_fault_trial(sig)
    assert not r["deadlock"], f"{sig.name} during an upload: the adapter hangs in its handler {r}"
    assert r["exit_code"] == 128 + sig, r
    assert r["zero_ms"] <= 100.0 and r["zero_cause"] == "upload", r  # the handler's zero upload
    assert r["erased_by_adapter"] and r["last_calls"][-3:] == ["stop 0", "erase 0", "close"], r
    assert r["last_calls"][-4].startswith("upload 0 0 "), r
    assert r["bounded"], r


@pytest.mark.slow
def test_sigkill_device_torque_zero_at_once():
    r = adapter_fault_trial(signal.SIGKILL)
    assert r["exit_code"] == -signal.SIGKILL and r["erased"] and r["last_calls"][-1] == "close", r
    # zero by the erase of the closed file (at once), not by the replay length running out
    assert r["zero_cause"] == "close" and r["zero_ms"] < REPLAY_MS, r
    assert r["bounded"], r


def _observer(rig):
    """A session in the test process following the adapter's liveliness and health."""
    from schemas import health_pb2
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import AliveMonitor
    from services.bus.typed import TypedSubscriber

    s = open_session(rig.router.endpoint)
    health: list[tuple[float, int, str]] = []
    cond = threading.Condition()

    def on_health(msg, key, ns):
        with cond:
            health.append((time.monotonic(), msg.state, msg.detail))
            cond.notify_all()

    sub = TypedSubscriber(s, keys.health(rig.rig, rig.service), health_pb2.ServiceHealth, on_health)
    mon = AliveMonitor(s, rig.rig)
    return s, sub, mon, health, cond


def _wait_health(cond, health, pred, timeout):
    deadline = time.monotonic() + timeout
    with cond:
        while not any(pred(h) for h in health):
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            cond.wait(left)
        return next(h for h in health if pred(h))


@pytest.mark.slow
def test_blocking_device_call_withdraws_liveliness_and_reports_stall():
    from schemas import health_pb2

    READY, DEGRADED = health_pb2.ServiceHealth.READY, health_pb2.ServiceHealth.DEGRADED
    with WheelFaultRig() as rig:
        s, sub, mon, health, cond = _observer(rig)
        try:
            mon.wait([rig.service], 20)
            rig.at_cap()
            assert _wait_health(cond, health, lambda h: h[1] == READY, 5), health
            t0 = time.monotonic()
            rig.server.stall()  # every device call now blocks: the loop is stuck in an ioctl
            mon.wait([rig.service], 3, alive=False)  # the process and its session are still up
            t_gone = time.monotonic() - t0
            stalled = _wait_health(cond, health, lambda h: h[0] > t0 and h[1] == DEGRADED
                                   and h[2].startswith("loop stalled"), 3)
            assert stalled is not None, health[-3:]
            assert t_gone <= LOOP_STALL_S + 1.0, t_gone  # (the heartbeat may be older than t0)
            assert int(stalled[2].split()[2]) >= LOOP_STALL_S * 1e3, stalled  # "loop stalled <ms> ms"
            # no refresh reaches the device either: its torque died by itself
            zero = rig.server.zero_since()
            assert zero is not None and (zero - t0) * 1e3 <= REPLAY_MS + SERVER_SLACK_MS
            assert rig.adapter.poll() is None
            t1 = time.monotonic()
            rig.server.resume()
            mon.wait([rig.service], 5)  # the loop beats again: declared again
            assert _wait_health(cond, health, lambda h: h[0] > t1 and h[1] == READY, 5), health[-3:]
            assert rig.server.snapshot()["max_abs"] <= rig.level_cap
        finally:
            sub.subscriber.undeclare()
            mon.close()
            s.close()


@pytest.mark.slow
def test_stopped_adapter_loses_liveliness_within_its_lease():
    with WheelFaultRig() as rig:
        s, sub, mon, health, cond = _observer(rig)
        try:
            mon.wait([rig.service], 20)
            rig.at_cap()
            t0 = time.monotonic()
            rig.adapter.send_signal(signal.SIGSTOP)
            n0 = len(health)
            mon.wait([rig.service], 3 * SESSION_LEASE_MS / 1000.0, alive=False)
            with cond:
                assert all(h[0] <= t0 + 0.05 for h in health[n0:]), health[n0:]  # a stopped loop reports nothing
            assert rig.server.zero_since() is not None
            rig.adapter.send_signal(signal.SIGCONT)
        finally:
            sub.subscriber.undeclare()
            mon.close()
            s.close()


def test_bench_faults_adapter_reports_its_keys(monkeypatch):
    import services.bench.faults as f

    runs = {signal.SIGSTOP: iter([{"zero_ms": 80.0, "bounded": True, "stays_zero": True}]),
            signal.SIGHUP: iter([{"zero_ms": 2.0, "bounded": True, "exit_code": 129, "erased_by_adapter": True}])}
    monkeypatch.setattr(f, "adapter_fault_trial", lambda sig: next(runs[sig]))
    out = f.bench_faults_adapter(quick=True)
    assert out == {"fault_adapter_stop_torque_ms": 80.0, "fault_adapter_hup_torque_ms": 2.0,
                   "fault_adapter_trials": 2, "fault_adapter_ok": True}
    runs[signal.SIGSTOP] = iter([{"zero_ms": 80.0, "bounded": True, "stays_zero": True}])
    runs[signal.SIGHUP] = iter([{"zero_ms": 90.0, "bounded": True, "exit_code": None, "erased_by_adapter": False}])
    assert f.bench_faults_adapter(quick=True)["fault_adapter_ok"] is False


def test_wheel_rate_too_low_to_refresh_the_effect_is_refused():
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-m", "services.adapters.node", "--rig", "x", "--router", "tcp/127.0.0.1:9",
                        "--source", "fake-wheel", "--rate", "20"], capture_output=True, text=True, cwd=repo,
                       timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        "adapter: error: adapter.rate must be >= 1 / wheel.keepalive = 50 Hz for a wheel source, got 20.0"]


@pytest.mark.slow
def test_signal_while_the_device_call_blocks_still_ends_the_adapter():
    # the handler's own device calls block too: SIGALRM (EXIT_GUARD_TIMEOUT_S) ends the process,
    # the closed file erases the effect, and the replay length had already stopped it
    from services.adapters.wheel import EXIT_GUARD_TIMEOUT_S

    with WheelFaultRig() as rig:
        rig.at_cap()
        rig.server.stall()
        t0 = time.monotonic()
        rig.adapter.send_signal(signal.SIGHUP)
        code = rig.adapter.wait(10)
        t_exit = time.monotonic() - t0
        assert code == -signal.SIGALRM and t_exit <= EXIT_GUARD_TIMEOUT_S + 1.0, (code, t_exit)
        zero = rig.server.zero_since()
        assert zero is not None and (zero - t0) * 1e3 <= REPLAY_MS + SERVER_SLACK_MS
        assert rig.server.wait(lambda d: not d.effects, 5)  # erased when the file closed
        assert rig.server.snapshot()["max_abs"] <= rig.level_cap
