"""Flood and malformed payloads on a running rig (issue 7): real processes, lockstep.

A foreign publisher floods ``driver/input`` at 1 kHz (10x the 100 Hz loop rate) with messages
stamped outside the run, and garbage bytes and NaN fields go to every loop topic, for up to
10 s while the loop runs. No service may die or restart, the recorder must hold every injected
message (typed or on the ``<key>/raw`` channel) beside every loop message, the applied torque
must stay within the cap and slew limit, and the run must still equal its in-process twin.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import pytest

from services.runtime.harness import RunHarness
from services.runtime.profile import RunProfile

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)


@pytest.mark.slow
def test_flood_and_malformed_payloads_change_nothing_and_lose_nothing(tmp_path):
    from schemas import assist_pb2, driver_pb2, vehicle_pb2
    from services.bus import keys
    from services.bus.typed import TypedPublisher
    from services.recorder.reader import iter_messages, topics
    from services.assistance.laws import scenario_of
    from services.simulation import simulate
    from services.laws import law_names

    law = "shared" if "shared" in law_names() else "none"
    run = RunProfile(rig="flood", duration=20.0, law=law, torque_cap=2.0,
                     wait_for=("driver", "assistance", "metrics", "recorder", "tester"))
    n = run.steps()
    rig = run.rig
    r = RunHarness(tmp_path, run, ["metrics", "assistance", "driver", "vehicle"])
    sent_flood = 0
    sent_raw: Counter = Counter()
    sent_nan: Counter = Counter()
    try:
        flood = TypedPublisher(r.session, keys.driver_input(rig), driver_pb2.DriverInput, sender="flood")
        raw = {k: r.session.declare_publisher(k) for k in (keys.vehicle_state(rig), keys.road_preview(rig),
                                                           keys.driver_input(rig), keys.assist_command(rig),
                                                           keys.assist_applied(rig))}
        nan_msgs = {
            keys.vehicle_state(rig): (vehicle_pb2.VehicleState, dict(lateral_offset_cg=float("nan"), step=10**9)),
            keys.assist_command(rig): (assist_pb2.AssistCommand, dict(torque=float("nan"), step=10**9)),
        }
        nan_pubs = {k: TypedPublisher(r.session, k, cls, sender="flood") for k, (cls, _) in nan_msgs.items()}
        t_end = time.monotonic() + 10.0
        next_t = time.monotonic()
        i = 0
        while time.monotonic() < t_end and len(r.col.applied) < n:
            # stamped a million seconds ahead: not a step of this run
            flood.put(driver_pb2.DriverInput(torque=50.0), sim_time=1e6 + i * 1e-3)
            sent_flood += 1
            if i % 50 == 0:
                for key, pub in raw.items():
                    pub.put(b"\xff\x00garbage\x13\x37" * 3)
                    sent_raw[key] += 1
                for key, (cls, fields) in nan_msgs.items():
                    nan_pubs[key].put(cls(**fields))
                    sent_nan[key] += 1
            i += 1
            next_t += 1e-3
            time.sleep(max(0.0, next_t - time.monotonic()))
        assert r.col.wait_applied(n, 180), f"only {len(r.col.applied)} of {n} steps under flood"
        got = r.col.arrays(n)
        status = r.la.status()
    finally:
        codes = r.close()
    assert sent_flood > 1000
    # no service died or restarted
    assert all(c == 0 for c in codes.values()), sorted(codes.items())
    assert all(s["restarts"] == 0 for s in status.values()), sorted(status.items())
    # torque bounds
    a = got["assist_torque"]
    assert np.max(np.abs(a)) <= run.torque_cap + 1e-12
    assert np.max(np.abs(np.diff(a))) <= run.torque_slew * run.dt + 1e-12
    # the run is unchanged: equal to its in-process twin
    twin = simulate(scenario_of(run))
    for k in ("lateral_offset_cg", "driver_torque", "assist_torque"):
        np.testing.assert_allclose(got[k], twin[k][:n], atol=1e-9, err_msg=k)
    # nothing lost: every injected message and every loop message is in the recording
    typed_flood: Counter = Counter()
    raw_got: Counter = Counter()
    loop: Counter = Counter()
    for topic, count in topics(r.rec).items():     # raw channels: counted, not decoded
        if topic.endswith("/raw"):
            raw_got[topic[: -len("/raw")]] += count
    for rec in iter_messages(r.rec):
        if getattr(rec.message, "header", None) is not None and rec.message.header.sender == "flood":
            typed_flood[rec.topic] += 1
        else:
            loop[rec.topic] += 1
    assert typed_flood[keys.driver_input(rig)] == sent_flood
    for key, count in sent_nan.items():
        assert typed_flood[key] == count, key
    for key, count in sent_raw.items():
        assert raw_got[key] == count, key
    for key in (keys.vehicle_state(rig), keys.driver_input(rig), keys.assist_command(rig), keys.assist_applied(rig)):
        assert loop[key] >= n, (key, loop[key])
