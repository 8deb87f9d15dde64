"""Live indicators: samples by step, windows and the trial summary (pure core, no zenoh).

:class:`LiveIndicators` receives the three loop signals as they arrive (any order, possibly
duplicated, possibly non-finite: those are counted and dropped), joins them by step and,
whenever a window of ``window`` seconds of simulated time is complete, returns its
indicators; :meth:`LiveIndicators.summary` gives the indicators over every joined step.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from .indicators import lateral_error, sharing_indicators

FIELDS = ("lateral_offset_cg", "driver_torque", "assist_torque")


def indicators(y: np.ndarray, gd: np.ndarray, ga: np.ndarray) -> dict[str, float]:
    """The eight indicators of the ``Indicators`` message over aligned samples."""
    sh = sharing_indicators(ga, gd)
    le = lateral_error(y)
    return {"t_co": sh["T_co"], "t_res": sh["T_res"], "t_cont": sh["T_cont"], "p_m": sh["P_m"], "p_c": sh["P_c"],
            "lateral_error_max": le["lateral_error_max_m"], "lateral_error_mean": le["lateral_error_mean_m"],
            "lateral_error_std": le["lateral_error_std_m"]}


class LiveIndicators:
    """Join loop samples by step and cut them into windows.

    Parameters
    ----------
    dt : loop step [s]; ``window`` : window length [s] (>= dt).
    """

    def __init__(self, dt: float, window: float) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise InputError(f"dt must be > 0, got {dt!r}")
        if not (window >= dt and math.isfinite(window)):
            raise InputError(f"window must be >= dt = {dt} s, got {window!r}")
        self.dt = float(dt)
        self.per_window = max(int(round(window / dt)), 1)
        self.partial: dict[int, dict[str, float]] = {}
        self.rows: dict[int, tuple[float, float, float]] = {}
        self.next_window = 0        # index of the next window to emit
        self.filled: dict[int, int] = {}   # window index -> joined steps in it
        self.rejected = 0

    def add(self, step: int, name: str, value: float) -> list[dict]:
        """Add one sample; returns the windows completed by it (each a dict, see :meth:`window`)."""
        if name not in FIELDS:
            raise InputError(f"name must be one of {FIELDS}, got {name!r}")
        if not math.isfinite(value) or step < 0:
            self.rejected += 1
            return []
        if step in self.rows:
            return []
        p = self.partial.setdefault(int(step), {})
        p[name] = float(value)
        if len(p) == len(FIELDS):
            self.rows[int(step)] = tuple(p[f] for f in FIELDS)
            del self.partial[int(step)]
            w = int(step) // self.per_window
            self.filled[w] = self.filled.get(w, 0) + 1
        out = []
        while self.filled.get(self.next_window, 0) == self.per_window:
            lo = self.next_window * self.per_window
            out.append(self.window(lo, lo + self.per_window))
            self.next_window += 1
        return out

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
        """Indicators over every joined step (None if there is none)."""
        if not self.rows:
            return None
        steps = sorted(self.rows)
        y, gd, ga = self._arrays(steps)
        return {"indicators": indicators(y, gd, ga), "start": steps[0] * self.dt, "end": (steps[-1] + 1) * self.dt,
                "samples": len(steps)}

    @property
    def last_step(self) -> int:
        return max(self.rows) if self.rows else -1


def fill(msg_indicators, ind: dict[str, float]) -> None:
    """Copy an indicator dict into an ``Indicators`` protobuf message (NaN kept as NaN)."""
    for k, v in ind.items():
        setattr(msg_indicators, k, float(v))
