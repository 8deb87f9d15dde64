"""Latency probe (pure core): round trip from an adapter's publication to the torque coming back.

The adapter calls :meth:`LatencyProbe.sent` with a key when it publishes a
sample (the vehicle step, or the driver-input sequence number) and
:meth:`LatencyProbe.received` when an assistance command answers it. When the
command carries the key it answers (``AssistCommand.step``), the match is
exact; otherwise ``received(None, t)`` pairs the command with the oldest
publication not yet answered (an upper bound of the round trip).
Statistics (p50, p99, max, mean, and the time the window spans) are over the last ``window``
round trips answered within ``max_age`` seconds (when given): a loop whose answers stopped
coming shows no round trip, not the last ones it had; the adapter node publishes them about once a second as ``ecopilot.v1.LatencyStats``
on ``ecopilot/<rig>/metrics/latency``.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class LatencyStats:
    """Round-trip statistics over the window.

    Attributes
    ----------
    count : int
        Round trips in the window.
    p50, p99, max, mean : float
        Median, 99th percentile, largest and mean round trip [s]; NaN when ``count`` is 0.
    unanswered : int
        Publications never answered since the probe was created (cumulative).
    span : float
        Time from the earliest to the latest answer in the window [s] (0 with fewer than two).
    """

    count: int
    p50: float
    p99: float
    max: float
    unanswered: int
    mean: float = math.nan
    span: float = 0.0

    def line(self) -> str:
        """One line for logs (milliseconds)."""
        return (f"rtt_ms p50={self.p50 * 1e3:.3f} p99={self.p99 * 1e3:.3f} max={self.max * 1e3:.3f} "
                f"mean={self.mean * 1e3:.3f} n={self.count} unanswered={self.unanswered}")


class LatencyProbe:
    """Continuous round-trip measurement.

    Parameters
    ----------
    window : int
        Number of most recent round trips kept for the statistics.
    max_pending : int
        Publications kept waiting for an answer; older ones count as unanswered.
    max_age : float or None
        Round trips answered longer ago than this [s] before :meth:`stats`'s ``now`` are left out
        (None: the last ``window`` ones, however old).
    """

    def __init__(self, window: int = 2000, max_pending: int = 1000, max_age: float | None = None) -> None:
        if not isinstance(window, int) or window < 1:
            raise InputError(f"latency window must be an integer >= 1, got {window!r}")
        if not isinstance(max_pending, int) or max_pending < 1:
            raise InputError(f"latency max_pending must be an integer >= 1, got {max_pending!r}")
        if max_age is not None and not (isinstance(max_age, (int, float)) and max_age > 0):
            raise InputError(f"latency max_age must be > 0 s or None, got {max_age!r}")
        self.max_age = max_age
        self._rtts: deque[float] = deque(maxlen=window)
        self._answered_at: deque[float] = deque(maxlen=window)
        self._pending: OrderedDict[int, float] = OrderedDict()
        self._max_pending = max_pending
        self.unanswered = 0

    def sent(self, key: int, t: float) -> None:
        """A publication identified by ``key`` left at time ``t`` [s]."""
        if key in self._pending:
            return
        self._pending[key] = t
        while len(self._pending) > self._max_pending:
            self._pending.popitem(last=False)
            self.unanswered += 1

    def received(self, key: int | None, t: float) -> float | None:
        """An answer to ``key`` (None: to the oldest pending) arrived at ``t``; returns the RTT [s]."""
        if key is None:
            if not self._pending:
                return None
            k0, t0 = self._pending.popitem(last=False)
            # the answer covers every publication up to now; drop them without counting loss
            self._pending.clear()
        else:
            t0 = self._pending.pop(key, None)
            if t0 is None:
                return None
            # older publications were answered by a newer one or lost
            for k in [k for k in self._pending if k < key]:
                del self._pending[k]
                self.unanswered += 1
        rtt = t - t0
        if not math.isfinite(rtt) or rtt < 0:
            return None
        self._rtts.append(rtt)
        self._answered_at.append(t)
        return rtt

    def stats(self, now: float | None = None) -> LatencyStats:
        """p50, p99, max, mean and time span of the round trips in the window (those answered
        within ``max_age`` before ``now`` [s, the clock of :meth:`received`] when both are given)."""
        if now is not None and self.max_age is not None:
            while self._answered_at and self._answered_at[0] < now - self.max_age:
                self._answered_at.popleft()
                self._rtts.popleft()
        if not self._rtts:
            return LatencyStats(0, math.nan, math.nan, math.nan, self.unanswered)
        a = np.fromiter(self._rtts, float)
        return LatencyStats(len(a), float(np.percentile(a, 50)), float(np.percentile(a, 99)),
                            float(a.max()), self.unanswered, mean=float(a.mean()),
                            span=float(max(self._answered_at) - min(self._answered_at)))
