"""Live indicators: samples by step, windows and the trial summary (pure core, no zenoh).

:class:`LiveIndicators` receives the three loop signals as they arrive (reordered by less than
half a window, possibly duplicated, possibly non-finite: those are counted and dropped), joins them by step and,
whenever a window of ``window`` seconds of simulated time is complete, returns its
indicators; :meth:`LiveIndicators.summary` gives the indicators over every joined step.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from .indicators import lateral_error, sharing_indicators

FIELDS = ("lateral_offset_cg", "driver_torque", "assist_torque")
#: Share of a window's steps it must hold to be emitted when later samples show it is over.
MIN_WINDOW_SHARE = 0.5


def indicators(y: np.ndarray, gd: np.ndarray, ga: np.ndarray) -> dict[str, float]:
    """The eight indicators of the ``Indicators`` message over aligned samples."""
    sh = sharing_indicators(ga, gd)
    le = lateral_error(y)
    return {"t_co": sh["T_co"], "t_res": sh["T_res"], "t_cont": sh["T_cont"], "p_m": sh["P_m"], "p_c": sh["P_c"],
            "lateral_error_max": le["lateral_error_max_m"], "lateral_error_mean": le["lateral_error_mean_m"],
            "lateral_error_std": le["lateral_error_std_m"]}


class LiveIndicators:
    """Join loop samples by step and cut them into windows.

    Memory is bounded by the windows still open: the steps of a window that is emitted or
    skipped leave the join table; with ``keep_summary`` they are kept for :meth:`summary` in
    compact arrays (24 bytes a step, 43 MB for 30 minutes at 1 kHz), without it not at all (the
    rig between trials: a 30-minute soak grew the service's memory by 380 MB when every step was
    kept in the join table). Half-joined steps older than the next window (a topic that lost
    the step) are dropped.

    Parameters
    ----------
    dt : loop step [s]; ``window`` : window length [s] (>= dt).
    keep_summary : keep the joined steps for :meth:`summary` (default True).
    """

    def __init__(self, dt: float, window: float, keep_summary: bool = True) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise InputError(f"dt must be > 0, got {dt!r}")
        if not (window >= dt and math.isfinite(window)):
            raise InputError(f"window must be >= dt = {dt} s, got {window!r}")
        self.dt = float(dt)
        self.per_window = max(int(round(window / dt)), 1)
        self.partial: dict[int, dict[str, float]] = {}
        self.rows: dict[int, tuple[float, float, float]] = {}
        self.next_window: int | None = None   # index of the next window to emit (set by the first step)
        self.filled: dict[int, int] = {}   # window index -> joined steps in it
        self.rejected = 0
        #: windows passed over with less than MIN_WINDOW_SHARE of their steps
        self.skipped = 0
        #: samples older than the next window to emit (arrived too late), dropped
        self.late = 0
        #: restarts of the step counter (a step far behind the windows already emitted)
        self.restarts = 0
        self._offset = 0          # added to every step since the last restart
        self._max_joined = -1
        self.keep_summary = bool(keep_summary)
        self._done: list[np.ndarray] = []   # (n, 3) arrays of the steps of windows passed, in order
        self._first_step: int | None = None
        self._last_step = -1
        #: steps joined so far (in the join table or passed)
        self.joined = 0

    def add(self, step: int, name: str, value: float) -> list[dict]:
        """Add one sample; returns the windows completed by it (each a dict, see :meth:`window`).

        Windows lie on the grid of ``window`` seconds of steps (``step // per_window``), from the
        first step seen on (a trial may start at any step). A window is complete when all its
        steps are joined, or when a step half a window past its end is: then it is emitted if it
        holds at least :data:`MIN_WINDOW_SHARE` of its steps (lost samples) and otherwise skipped
        (counted in :attr:`skipped`). A step more than a window behind the next window to emit is
        a restarted counter (:attr:`restarts`): the steps that follow are shifted after the last
        one joined. Samples may arrive reordered by less than half a window.
        """
        if name not in FIELDS:
            raise InputError(f"name must be one of {FIELDS}, got {name!r}")
        if not math.isfinite(value) or step < 0:
            self.rejected += 1
            return []
        pw = self.per_window
        k = int(step) + self._offset
        if self.next_window is not None and k < self.next_window * pw:
            if k < (self.next_window - 1) * pw:       # far behind: the counter restarted
                self.restarts += 1
                self._offset = self._max_joined + 1 - int(step)
                k = int(step) + self._offset
                self.partial.clear()
                self.next_window = k // pw
            else:
                self.late += 1
                return []
        if k in self.rows:
            return []
        p = self.partial.setdefault(k, {})
        p[name] = float(value)
        if len(p) < len(FIELDS):
            return []
        self.rows[k] = tuple(p[f] for f in FIELDS)
        del self.partial[k]
        self.joined += 1
        self._first_step = k if self._first_step is None else min(self._first_step, k)
        self._last_step = max(self._last_step, k)
        w = k // pw
        self.filled[w] = self.filled.get(w, 0) + 1
        self._max_joined = max(self._max_joined, k)
        if self.next_window is None:
            self.next_window = w
        out = []
        while True:
            nw = self.next_window
            lo, hi = nw * pw, (nw + 1) * pw
            n = self.filled.get(nw, 0)
            if n < pw and self._max_joined < hi + pw // 2:
                break
            if n >= MIN_WINDOW_SHARE * pw:
                out.append(self.window(lo, hi))
            else:
                self.skipped += 1
            self.next_window = nw + 1
            if not any(self.next_window <= x for x in self.filled) and self._max_joined >= hi + pw:
                # a long silence: jump over the empty windows at once
                jump = max(self._max_joined // pw - 1, self.next_window)
                self.skipped += jump - self.next_window
                self.next_window = jump
        if out or self.filled.get(self.next_window - 1) is not None:
            self._retire(self.next_window * pw)
        return out

    def _retire(self, below: int) -> None:
        """Move the joined steps below ``below`` out of the join table (into the summary arrays
        when kept); drop half-joined steps and window counts that can no longer complete."""
        old = sorted(k for k in self.rows if k < below)
        if old:
            if self.keep_summary:
                self._done.append(np.array([self.rows[k] for k in old], dtype=float).reshape(-1, 3))
            for k in old:
                del self.rows[k]
        for k in [k for k in self.partial if k < below]:
            del self.partial[k]
        lim = below // self.per_window
        for w in [w for w in self.filled if w < lim]:
            del self.filled[w]

    def _arrays(self, steps) -> tuple[np.ndarray, ...]:
        a = np.array([self.rows[k] for k in steps], dtype=float).reshape(-1, 3)
        return a[:, 0], a[:, 1], a[:, 2]

    def window(self, lo: int, hi: int) -> dict:
        """Indicators over steps ``lo..hi-1`` present: ``indicators``, ``start``, ``end`` [s], ``samples``."""
        steps = [k for k in range(lo, hi) if k in self.rows]
        y, gd, ga = self._arrays(steps)
        return {"indicators": indicators(y, gd, ga), "start": lo * self.dt, "end": hi * self.dt,
                "samples": len(steps)}

    def summary(self) -> dict | None:
        """Indicators over every joined step (None if there is none, or if the steps are not kept)."""
        if not self.joined or not self.keep_summary:
            return None
        y, gd, ga = self._arrays(sorted(self.rows))
        if self._done:
            a = np.concatenate(self._done + [np.column_stack([y, gd, ga])])
            y, gd, ga = a[:, 0], a[:, 1], a[:, 2]
        return {"indicators": indicators(y, gd, ga), "start": self._first_step * self.dt,
                "end": (self._last_step + 1) * self.dt, "samples": int(y.size)}

    def drop_summary(self) -> None:
        """Stop keeping steps for :meth:`summary` and free those kept (the trial was summarised)."""
        self.keep_summary = False
        self._done.clear()

    @property
    def last_step(self) -> int:
        return self._last_step


def fill(msg_indicators, ind: dict[str, float]) -> None:
    """Copy an indicator dict into an ``Indicators`` protobuf message (NaN kept as NaN)."""
    for k, v in ind.items():
        setattr(msg_indicators, k, float(v))
