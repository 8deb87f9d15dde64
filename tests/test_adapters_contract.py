"""Adapter contract frames, latency probe, and the SafetyEvent mapping of the node."""

from __future__ import annotations

import math

import pytest

from services.adapters.contract import InputFrame
from services.adapters.latency import LatencyProbe
from services.adapters.safety import SafetyEvent
from services.errors import InputError


def test_input_frame_check_names_field():
    InputFrame(t=0.0, driver_torque=1.0, curvature=0.01, vehicle={"speed": 18.0}).check()
    with pytest.raises(InputError, match="driver_torque"):
        InputFrame(t=0.0, driver_torque=math.nan).check()
    with pytest.raises(InputError, match="curvature"):
        InputFrame(t=0.0, curvature=math.inf).check()
    with pytest.raises(InputError, match="differ in length"):
        InputFrame(t=0.0, preview_distances=(1.0,)).check()
    with pytest.raises(InputError, match="'warp'"):
        InputFrame(t=0.0, vehicle={"warp": 1.0}).check()


def test_latency_probe_exact_and_fallback():
    p = LatencyProbe(window=100)
    for k in range(1, 51):
        p.sent(k, k * 1e-3)
        assert p.received(k, k * 1e-3 + 0.0004) == pytest.approx(0.0004)
    p.sent(100, 1.0)
    p.sent(101, 1.001)
    assert p.received(101, 1.0015) == pytest.approx(0.0005)
    assert p.unanswered == 1  # 100 was overtaken
    assert p.received(999, 2.0) is None  # unknown key
    s = p.stats()
    assert s.count == 51 and s.p50 == pytest.approx(0.0004) and s.max == pytest.approx(0.0005)
    assert s.mean == pytest.approx((50 * 0.0004 + 0.0005) / 51)
    assert s.span == pytest.approx(1.0015 - 0.0014)  # first answer at 1e-3 + 4e-4, last at 1.0015
    assert "p50=0.400" in s.line()
    q = LatencyProbe()
    assert q.received(None, 0.0) is None and math.isnan(q.stats().p50)
    q.sent(1, 0.0)
    q.sent(2, 0.001)
    assert q.received(None, 0.003) == pytest.approx(0.003)  # oldest pending: an upper bound
    with pytest.raises(InputError, match="window"):
        LatencyProbe(window=0)


def test_latency_probe_forgets_round_trips_older_than_max_age():
    """A lab PC at 1 kHz on a loaded machine (newcomer run): the commands stopped answering the
    samples and the console showed the same p50/p99 for 18 s, the last 2000 round trips it had.
    With max_age the statistics hold only what was answered lately, and none when nothing was."""
    p = LatencyProbe(max_age=2.0)
    for k in range(1, 101):                       # 1 s of answers, 0.4 ms each
        p.sent(k, k * 0.01)
        p.received(k, k * 0.01 + 0.0004)
    assert p.stats(1.5).count == 100
    for k in range(101, 201):                     # then 1 s of answers 0.8 s late
        p.sent(k, k * 0.01)
        p.received(k, k * 0.01 + 0.8)
    st = p.stats(3.6)                             # the first second's answers are older than 2 s
    assert st.count == 100 and st.p50 == pytest.approx(0.8)
    for k in range(201, 301):                     # then nothing answered
        p.sent(k, k * 0.01)
    st = p.stats(6.0)
    assert st.count == 0 and math.isnan(st.p50) and st.unanswered == 0   # still pending, not yet lost
    from services.adapters.node import latency_message
    from services.session.console import OperatorConsole

    msg = latency_message(st)
    assert msg.samples == 0 and msg.p50_ms == 0.0
    line = OperatorConsole(0.0).status(6.0, 45.0, None, latency=msg)
    assert "rtt: no command answered lately" in line and "rtt p50" not in line, line
    late = LatencyProbe(max_age=2.0)
    late.sent(1, 0.0)
    late.received(1, 0.8)
    assert "rtt p50 800.00" in OperatorConsole(0.0).status(6.0, 45.0, None, latency=latency_message(late.stats(1.0)))
    assert LatencyProbe().stats(100.0).count == 0
    p2 = LatencyProbe()                           # no max_age: the last window, however old
    p2.sent(1, 0.0)
    p2.received(1, 0.001)
    assert p2.stats(100.0).count == 1
    with pytest.raises(InputError, match="max_age"):
        LatencyProbe(max_age=0)


def test_event_message_kinds():
    from schemas import safety_pb2
    from services.adapters.node import event_message
    from services.adapters.safety import EVENT_KINDS

    m = event_message(SafetyEvent(0.0, "EMERGENCY_STOP", "operator", source="command"))
    assert m.kind == safety_pb2.SafetyEvent.EMERGENCY_STOP and m.reason == "operator"
    m = event_message(SafetyEvent(0.0, "LATERAL_ACCELERATION", "iso", value=3.5, limit=3.0, source="vehicle"))
    assert m.kind == safety_pb2.SafetyEvent.LATERAL_ACCELERATION and m.reason == "iso"
    assert (m.value, m.limit, m.source) == (3.5, 3.0, "vehicle")
    m = event_message(SafetyEvent(0.0, "LATERAL_JERK", "iso", value=-6.0, limit=5.0))
    assert m.kind == safety_pb2.SafetyEvent.LATERAL_JERK and m.value == -6.0
    m = event_message(SafetyEvent(0.0, "STALE_INPUT", "x", value=math.nan, limit=math.inf))
    assert m.value == 0.0 and m.limit == 0.0
    # every supervisor kind has its own schema value: nothing goes out unspecified
    for k in EVENT_KINDS:
        m = event_message(SafetyEvent(0.0, k, "r"))
        assert m.kind != safety_pb2.SafetyEvent.KIND_UNSPECIFIED and safety_pb2.SafetyEvent.Kind.Name(m.kind) == k
        assert m.reason == "r"
    # a name the schema does not know is not dropped: unspecified, name kept in the reason
    m = event_message(SafetyEvent(0.0, "FUTURE_MONITOR", "new"))
    assert m.kind == safety_pb2.SafetyEvent.KIND_UNSPECIFIED and m.reason == "FUTURE_MONITOR: new"


def test_latency_message_in_ms_and_finite_when_empty():
    from schemas import metrics_pb2
    from services.adapters.node import latency_message
    from services.bus.typed import non_finite_fields

    p = LatencyProbe()
    p.sent(1, 0.0)
    p.sent(2, 0.5)  # never answered once 3 is: lost
    p.sent(3, 1.0)
    p.received(1, 0.002)
    p.received(3, 1.004)
    m = latency_message(p.stats())
    assert isinstance(m, metrics_pb2.LatencyStats)
    assert m.samples == 2 and m.lost == 1
    assert m.max_ms == pytest.approx(4.0) and m.mean_ms == pytest.approx(3.0)
    assert m.p50_ms == pytest.approx(3.0) and 3.0 < m.p99_ms <= 4.0
    assert m.window_s == pytest.approx(1.002)
    empty = latency_message(LatencyProbe().stats())
    assert empty.samples == 0 and empty.p50_ms == 0.0 and empty.max_ms == 0.0 and not non_finite_fields(empty)
