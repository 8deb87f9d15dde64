"""The adapter's control-loop step (services/adapters/node.py ``AdapterNode.step``) without zenoh.

The publishers are replaced by recorders of what would be put on the bus; the supervisor, the
step and the frames are the real ones. The newcomer trial found ``assist/applied`` messages with
step 0 / sim time 0 (published on loop ticks without a new simulator sample), which the metrics
join matched to the wrong sample.
"""

from __future__ import annotations

import pytest

from services.adapters.contract import InputFrame
from services.adapters.node import AdapterNode
from services.adapters.safety import SafetyConfig, SafetySupervisor


class _Recorder:
    """Stands in for a TypedPublisher: keeps ``(message, sim_time)``."""

    def __init__(self) -> None:
        self.msgs: list = []
        self.seq = 0

    def put(self, msg, sim_time: float = 0.0, **_kw) -> None:
        self.seq += 1
        self.msgs.append((msg, sim_time))


class _Source:
    has_vehicle = True

    def __init__(self) -> None:
        self.written: list = []

    def write(self, out) -> None:
        self.written.append(out)


def _node() -> AdapterNode:
    sup = SafetySupervisor(SafetyConfig(accel_per_torque=0.79), period=0.01)
    node = AdapterNode(_Source(), sup, rig="t", service="udp-adapter", assistance="assistance", rate=100.0)
    for name in ("pub_driver", "pub_road", "pub_vehicle", "pub_applied", "pub_event", "pub_latency"):
        setattr(node, name, _Recorder())
    return node


def test_one_applied_per_sample_and_never_step_zero():
    node = _node()
    # loop ticks before the first simulator sample: nothing to follow, no assist/applied at all
    for _ in range(5):
        node.step(None)
    assert node.pub_applied.msgs == []
    assert len(node.src.written) == 5 and all(o.torque == 0.0 for o in node.src.written)
    # samples, with ticks between them (the loop runs faster than this simulator)
    seqs = []
    for k in range(1, 31):
        f = InputFrame(t=0.01 * k, driver_torque=0.1, seq=k, vehicle={"lateral_acceleration": 0.0})
        seqs.append(k)
        node.step(f)
        node.step(None)
    applied = node.pub_applied.msgs
    # the ticks without a sample publish only when the supervisor acted (its events), so at
    # least one per sample and every one stamped with a sample that exists
    assert len(applied) >= 30
    assert all(m.step >= 1 and t > 0.0 for m, t in applied), [(m.step, t) for m, t in applied if m.step < 1]
    per_sample = [m.step for m, t in applied]
    assert sorted(set(per_sample)) == seqs
    # a tick right after a sample follows it: same step and sim time as the last sample
    m, t = applied[-1]
    assert m.step == node.last_frame.seq and t == pytest.approx(node.last_frame.t)


def test_frameless_tick_publishes_when_the_supervisor_acts_stamped_with_the_last_sample():
    node = _node()
    f = InputFrame(t=1.25, driver_torque=0.0, seq=7, vehicle={"lateral_acceleration": 0.0})
    node.step(f)
    n = len(node.pub_applied.msgs)
    node.sup.emergency_stop(reason="operator key")   # an event without a new sample
    node.step(None)
    assert len(node.pub_applied.msgs) == n + 1
    m, t = node.pub_applied.msgs[-1]
    assert (m.step, t) == (7, pytest.approx(1.25))
    assert any(e.kind == e.EMERGENCY_STOP for e, _ in node.pub_event.msgs)
    # a quiet tick (no sample, no event) publishes nothing
    node.step(None)
    assert len(node.pub_applied.msgs) == n + 1
