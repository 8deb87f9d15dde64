"""Live indicator windows on a real-time path (services/metrics/live.py).

The lab e2e's console said "no live indicators yet" for whole trials: the simulator's step
counter does not restart at each trial (labsim counts on from its start), and windows were
emitted only from window 0 on and only when every step of a window had arrived, so from the
second trial on, or after one lost datagram, no window was ever complete.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.metrics.indicators import sharing_indicators
from services.metrics.live import MIN_WINDOW_SHARE, LiveIndicators

NAMES = ("lateral_offset_cg", "driver_torque", "assist_torque")


def feed(live, steps, sig, order=None):
    out = []
    for k in steps if order is None else order:
        for j, name in enumerate(NAMES):
            out += live.add(int(k), name, float(sig[j][k]))
    return out


def signals(n, seed=1):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((3, n))


def test_windows_start_where_the_trial_starts_not_at_step_zero():
    sig = signals(60_000)
    live = LiveIndicators(0.01, 1.0)
    out = feed(live, range(51_234, 51_234 + 1_000), sig)     # a later trial: steps from 51234
    # windows on the absolute grid; the first (51200..51299) holds 66 of 100 steps -> emitted
    assert len(out) >= 8, len(out)
    assert out[0]["start"] == pytest.approx(512.0) and out[0]["samples"] == 66
    w = out[1]
    ref = sharing_indicators(sig[2][51_300:51_400], sig[1][51_300:51_400])
    assert w["samples"] == 100 and w["indicators"]["p_c"] == pytest.approx(ref["P_c"], abs=1e-12)


def test_a_lost_sample_does_not_stop_the_windows():
    sig = signals(2_000)
    live = LiveIndicators(0.01, 1.0)
    steps = [k for k in range(1, 1_000) if k not in (150, 151, 420)]   # 3 datagrams lost
    out = feed(live, steps, sig)
    assert [w["start"] for w in out] == pytest.approx([float(i) for i in range(10)])
    assert [w["samples"] for w in out[:5]] == [99, 98, 100, 100, 99]
    # a window with less than the minimum share is skipped and counted, the next ones go on
    live = LiveIndicators(0.01, 1.0)
    steps = [k for k in range(0, 600) if not 200 <= k < 200 + int(100 * (1 - MIN_WINDOW_SHARE)) + 5]
    out = feed(live, steps, sig)
    assert [w["start"] for w in out] == pytest.approx([0.0, 1.0, 3.0, 4.0, 5.0]) and live.skipped == 1


def test_nearly_ordered_arrival_and_a_restarted_counter():
    sig = signals(4_000)
    rng = np.random.default_rng(2)
    order = np.arange(0, 1_000)
    for b in range(0, 1_000, 20):                       # reordered within 20 steps (0.2 s)
        order[b:b + 20] = rng.permutation(order[b:b + 20])
    live = LiveIndicators(0.01, 1.0)
    out = feed(live, None, sig, order=order)
    assert [w["samples"] for w in out] == [100] * 10
    # the simulator restarts (its counter back at 1): windows go on, no sample is lost as a duplicate
    out = feed(live, range(1, 500), sig)
    assert len(out) >= 4 and all(w["samples"] >= 99 for w in out[1:])
    assert live.summary()["samples"] == 1_000 + 499
    assert live.restarts == 1


def test_memory_is_bounded_by_the_open_windows_and_the_summary_is_unchanged():
    """An hour-long stream must not grow the join table: the steps of passed windows leave it
    (kept compactly for the summary, or not at all once the trial was summarised); a topic
    that lost steps leaves no half-joined entries behind. The 30-minute soak grew the metrics
    service from 133 to 514 MB when every step stayed in the join table."""
    import numpy as np

    from services.metrics.live import LiveIndicators, indicators

    rng = np.random.default_rng(0)
    n, dt = 60_000, 0.01
    y, gd, ga = rng.normal(0, 0.3, n), rng.normal(0, 2.0, n), rng.normal(0, 0.8, n)
    live = LiveIndicators(dt, 5.0)
    most = 0
    for k in range(n):
        live.add(k, "lateral_offset_cg", y[k])
        if k % 97:                          # the driver topic lost 1 step in 97
            live.add(k, "driver_torque", gd[k])
        live.add(k, "assist_torque", ga[k])
        most = max(most, len(live.rows) + len(live.partial) + len(live.filled))
    assert most <= 3 * live.per_window, most          # never more than the windows still open
    keep = np.array([k % 97 != 0 for k in range(n)])
    s = live.summary()
    assert s["samples"] == int(keep.sum()) == live.joined
    ref = indicators(y[keep], gd[keep], ga[keep])
    for name, v in ref.items():
        assert s["indicators"][name] == pytest.approx(v, rel=1e-12, abs=1e-15), name
    live.drop_summary()
    assert live.summary() is None and not live._done
    for k in range(n, n + 2000):                    # the rest after the trial: nothing kept
        for f, v in (("lateral_offset_cg", 0.1), ("driver_torque", 1.0), ("assist_torque", 0.2)):
            live.add(k, f, v)
    assert not live._done and len(live.rows) <= 2 * live.per_window
