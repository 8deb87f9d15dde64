"""Adapter node end to end: router, adapter (UDP), reference simulator and an assistance-like publisher,
all real processes. Kill the assistance: the torque at the simulator must be zero within 100 ms."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
from _proc import ADAPTER_RT, UDP_MAP, UDP_SIM, frozen_s, simulator_fifo, spawn_assist, spawn_python, spawn_router, \
    stop, torque_log, udp_port, wait_for, wait_line

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

RIG = "adaptertest"


def _wait_rows(path: Path, pred, timeout=20.0):
    """The simulator's torque log once ``pred(rows)`` holds (readiness on data, bounded)."""
    return wait_for(lambda: (lambda r: pred(r) and r)(torque_log(path)), timeout, f"the condition on {path}")


@pytest.mark.slow
def test_assistance_kill_fades_torque_within_100ms(tmp_path):
    """Killed, the assistance's torque is zero at the simulator within 100 ms, and never rises
    above where it was. The fade goes down all the way unless the adapter itself stalled (a
    loaded machine): then it judged the assistance silent by its 20 ms timeout before it had
    read the commands already queued, and those resumed it (``STALE_INPUT`` by timeout, then
    ``RESUMED``, both reported) until the liveliness loss faded it; no other rise is allowed."""
    from schemas import safety_pb2
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.typed import TypedSubscriber

    router = spawn_router(RIG)
    ep = router.endpoint
    procs = []
    session = open_session(ep)
    events = []
    sub_ev = TypedSubscriber(session, keys.safety_event(RIG), safety_pb2.SafetyEvent,
                             lambda m, k, n: events.append((time.monotonic(), m)))
    try:
        adapter = spawn_python("-m", "services.adapters.node", "--rig", RIG, "--router", ep, "--source", "udp",
                               "--udp-listen", "127.0.0.1:0", "--channel-map", str(UDP_MAP), *ADAPTER_RT)
        procs.append(adapter)
        ready = wait_line(adapter, r"^ecopilot-adapter ready")
        port = udp_port(ready)

        log, sends = tmp_path / "torque.csv", tmp_path / "sent.csv"
        sim = spawn_python(str(UDP_SIM), "--adapter", f"127.0.0.1:{port}", "--rate", "1000",
                           "--duration", "60", "--torque-log", str(log), "--send-log", str(sends))
        procs.append(sim)
        wait_line(sim, r"^READY")
        print(f"\n{ready.strip()}; simulator {simulator_fifo(sim)}")

        assist = spawn_assist(RIG, ep, 2.0)
        procs.append(assist)

        # the assistance torque reaches the simulator through the supervisor (slew-limited ramp)
        _wait_rows(log, lambda r: len(r) > 200 and all(abs(x[1] - 2.0) < 1e-9 for x in r[-100:]))

        t_kill = time.monotonic()
        assist.send_signal(signal.SIGKILL)
        rows = _wait_rows(log, lambda r: any(t > t_kill and tq == 0.0 for t, tq in r), timeout=10)
        t_zero = next(t for t, tq in rows if t > t_kill and tq == 0.0)
        fade = t_zero - t_kill
        after = [tq for t, tq in rows if t > t_kill and t <= t_zero]
        # the machine itself frozen meanwhile (the simulator, above the adapter's priority, did not
        # run: two CI runs at 109.6 and 131.6 ms had 22 and 62 torque samples in the window) is not
        # the adapter's time; a stalled adapter leaves the simulator sending, and counts
        frozen = frozen_s(sends, t_kill, t_zero, 1e-3)
        print(f"\nfade after assistance kill: {fade * 1e3:.1f} ms ({len(after)} torque samples), the machine "
              f"frozen {frozen * 1e3:.1f} ms of it (the simulator sent nothing)")
        near = [(round((t - t_kill) * 1e3, 2), tq) for t, tq in rows if t_kill < t <= t_zero]
        assert fade - frozen <= 0.100, f"torque zero only {fade * 1e3:.1f} ms after the kill " \
            f"({frozen * 1e3:.1f} ms frozen): (ms after the kill, N m) {near}"
        assert all(abs(tq) <= 3.0 for _, tq in rows)
        assert max(after) <= 2.0 + 1e-12, after
        # stays at zero
        rows = _wait_rows(log, lambda r: r[-1][0] > t_zero + 0.2)
        assert all(tq == 0.0 for t, tq in rows if t > t_zero)
        if any(b > a + 1e-12 for a, b in zip(after, after[1:])):
            # a rise inside the fade: only a stall (above) may explain it, told by the adapter's own
            # events before the liveliness loss: an input judged silent by its timeout (the
            # assistance's commands or the simulator's frames, queued unread), then fresh again
            wait_for(lambda: [m for _, m in list(events) if m.source == "assist" and "liveliness" in m.reason],
                     10, "the adapter's event of the liveliness loss")
            seen = [(e.source, e.kind, e.reason) for t, e in list(events)
                    if e.source in ("assist", "driver") and t > t_kill - 0.2]
            i = next(i for i, e in enumerate(seen) if e[0] == "assist" and "liveliness" in e[2])
            kinds = [(src, k) for src, k, _ in seen[:i]]
            explained = any((src, safety_pb2.SafetyEvent.STALE_INPUT) in kinds[:j] for j, (src, k) in enumerate(kinds)
                            if k == safety_pb2.SafetyEvent.RESUMED)
            near = [(round((t - t_kill) * 1e3, 2), tq) for t, tq in rows if t_kill - 0.05 < t <= t_zero]
            assert explained, f"the fade rose with no stall reported: (ms after the kill, N m) {near}; events {seen}"
            print(f"the fade rose after a stall the adapter reported: {seen[:i + 1]}")
    finally:
        stop(*reversed(procs))
        sub_ev.undeclare()
        session.close()
        router.stop()


@pytest.mark.slow
def test_estop_command_latency_topic_and_events(tmp_path):
    """E-stop and release as SafetyCommand on safety/command, reported as SafetyEvents; a stop
    *event* on safety/event is a report and does not stop; the probe's LatencyStats on metrics/latency."""
    from schemas import metrics_pb2, safety_pb2
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import wait_for_services, wait_matching
    from services.bus.typed import TypedPublisher, TypedSubscriber

    router = spawn_router(RIG)
    ep = router.endpoint
    procs = []
    session = open_session(ep)
    events, latency = [], []
    sub_ev = TypedSubscriber(session, keys.safety_event(RIG), safety_pb2.SafetyEvent,
                             lambda m, k, n: events.append(m))
    sub_lat = TypedSubscriber(session, keys.metrics_latency(RIG), metrics_pb2.LatencyStats,
                              lambda m, k, n: latency.append(m))
    try:
        adapter = spawn_python("-m", "services.adapters.node", "--rig", RIG, "--router", ep, "--source", "udp",
                               "--channel-map", str(UDP_MAP), *ADAPTER_RT)
        procs.append(adapter)
        ready = wait_line(adapter, r"^ecopilot-adapter ready")
        port = udp_port(ready)
        wait_for_services(session, RIG, ["udp-adapter"], 20)
        log, sends = tmp_path / "torque.csv", tmp_path / "sent.csv"
        sim = spawn_python(str(UDP_SIM), "--adapter", f"127.0.0.1:{port}", "--duration", "60",
                           "--torque-log", str(log), "--send-log", str(sends))
        procs.append(sim)
        wait_line(sim, r"^READY")
        print(f"\n{ready.strip()}; simulator {simulator_fifo(sim)}")
        assist = spawn_assist(RIG, ep, -1.5)
        procs.append(assist)
        _wait_rows(log, lambda r: len(r) > 100 and r[-1][1] == -1.5)

        # a stop *event* is a report, not an order: published first (same session, same priority,
        # so it reaches the adapter before the command), it must not be what latches the stop
        evp = TypedPublisher(session, keys.safety_event(RIG), safety_pb2.SafetyEvent, sender="launcher")
        pub = TypedPublisher(session, keys.safety_command(RIG), safety_pb2.SafetyCommand, sender="session")
        wait_matching(evp, 20)
        wait_matching(pub, 20)
        evp.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.EMERGENCY_STOP, reason="old-style report",
                                       source="estop"))
        # operator e-stop on the command topic: latched zero
        t_stop = time.monotonic()
        pub.put(safety_pb2.SafetyCommand(command=safety_pb2.SafetyCommand.EMERGENCY_STOP, reason="operator key",
                                         operator="alice"))
        rows = _wait_rows(log, lambda r: any(t > t_stop and tq == 0.0 for t, tq in r))
        t_zero = next(t for t, tq in rows if t > t_stop and tq == 0.0)
        frozen = frozen_s(sends, t_stop, t_zero, 1e-3)   # the machine frozen: see the kill test
        print(f"e-stop command to zero torque at the simulator: {(t_zero - t_stop) * 1e3:.1f} ms, the machine "
              f"frozen {frozen * 1e3:.1f} ms of it")
        assert t_zero - t_stop - frozen < 0.1
        rows = _wait_rows(log, lambda r: r[-1][0] > t_zero + 0.3)
        assert all(tq == 0.0 for t, tq in rows if t > t_zero)  # latched although the assistance still asks
        # an unknown command value is ignored: the stop stays latched (the release below is what
        # restores the torque, and it is reported once)
        pub.put(safety_pb2.SafetyCommand(command=7, reason="garbage", operator="alice"))
        pub.put(safety_pb2.SafetyCommand(command=safety_pb2.SafetyCommand.RELEASE, reason="operator",
                                         operator="bob"))
        _wait_rows(log, lambda r: r[-1][1] == -1.5)

        # the adapter reported what it did on each command, naming the operator
        deadline = time.monotonic() + 10
        mine = []
        while time.monotonic() < deadline:
            mine = [(e.kind, e.source, e.reason) for e in list(events) if e.header.sender == "udp-adapter"
                    and e.kind in (safety_pb2.SafetyEvent.EMERGENCY_STOP, safety_pb2.SafetyEvent.RESUMED)
                    and e.source == "command"]
            if len(mine) >= 2:
                break
            time.sleep(0.02)
        assert mine[0] == (safety_pb2.SafetyEvent.EMERGENCY_STOP, "command", "alice (session): operator key"), mine
        # the release says that the torque ramps back in from zero (issue 10 item 4c)
        assert len(mine) == 2 and mine[1][:2] == (safety_pb2.SafetyEvent.RESUMED, "command"), mine
        assert mine[1][2].startswith("bob (session): operator; torque ramps in from zero at "), mine

        # the latency probe is published on metrics/latency (~1 Hz)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(m.samples > 100 for m in list(latency)):
            time.sleep(0.05)
        full = [m for m in list(latency) if m.samples > 100]
        assert full, [(m.samples, m.p50_ms) for m in latency]
        m = full[-1]
        print(f"\nlatency probe: p50 {m.p50_ms:.3f} p99 {m.p99_ms:.3f} max {m.max_ms:.3f} mean {m.mean_ms:.3f} ms, "
              f"n={m.samples} lost={m.lost} window {m.window_s:.2f} s")
        assert m.header.sender == "udp-adapter" and m.header.stamp_ns > 0
        assert 0.0 < m.p50_ms <= m.p99_ms <= m.max_ms < 100.0 and 0.0 < m.mean_ms <= m.max_ms
        assert 0.0 < m.window_s < 60.0 and m.lost >= 0
        seqs = [x.header.seq for x in latency]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    finally:
        stop(*reversed(procs))
        sub_ev.undeclare()
        sub_lat.undeclare()
        session.close()
        router.stop()


@pytest.mark.slow
def test_wheel_adapter_node_applies_torque_and_zeroes_on_sigterm(tmp_path):
    """fake-wheel source: the FF level follows the assistance; SIGTERM leaves a zero level, effect erased."""
    from services.adapters.wheel import WheelCalibration

    router = spawn_router(RIG)
    ep = router.endpoint
    log = tmp_path / "ff.log"
    procs = []
    try:
        adapter = spawn_python("-m", "services.adapters.node", "--rig", RIG, "--router", ep, "--source",
                               "fake-wheel", "--fake-wheel-log", str(log), "--rate", "500")
        procs.append(adapter)
        wait_line(adapter, r"^ecopilot-adapter ready")
        assist = spawn_assist(RIG, ep, 1.0, free=True)
        procs.append(assist)
        want = WheelCalibration().level(1.0)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            ups = [ln.split() for ln in log.read_text().splitlines() if ln.startswith("upload")]
            if ups and int(ups[-1][2]) == want:
                break
            time.sleep(0.02)
        else:
            raise AssertionError(f"level {want} never reached; last uploads {ups[-3:]}")
        adapter.send_signal(signal.SIGTERM)
        adapter.wait(10)
        lines = log.read_text().splitlines()
        ups = [ln.split() for ln in lines if ln.startswith("upload")]
        assert len({u[1] for u in ups}) == 1  # one effect id throughout
        assert int(ups[-1][2]) == 0 and any(ln.startswith("erase") for ln in lines) and lines[-1] == "close"
        assert ("autocenter 0") in lines
    finally:
        stop(*reversed(procs))
        router.stop()
