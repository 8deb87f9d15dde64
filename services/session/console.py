"""The operator console of ``ecopilot session`` (pure core, no bus): what to tell the operator.

:class:`OperatorConsole` is fed from the bus callbacks (driver input arrivals, safety events,
liveliness changes, live indicators) and asked every loop turn (about 10 Hz) with :meth:`tick`
for the lines to print now. It

* warns once when driver input stops (none for ``input_stall`` s, default 0.5 s: the warning
  comes within ``input_stall`` + one loop turn, well under 1 s), or never came, and when it resumes;
* warns at once on a restart: a safety event whose kind is ``SERVICE_RESTART`` or whose
  reason/source says restart/reset/rewound (:func:`is_restart`, generic on purpose: the
  simulator adapter reports a simulator restart this way);
* warns when a watched service's liveliness token goes (the assistance absent) and when it is back;
* prints the first safety event of each kind at once, and otherwise folds events into counts:
  :meth:`status` (one line a second) carries ``safety N (KIND n, ...); latest ...``: never a flood
  (at most :data:`MAX_IMMEDIATE` event lines per second);
* keeps :attr:`invalid` (why the trial's data are not what the plan asked: driver input stopped,
  a restart, the assistance absent in an assisted condition).
"""

from __future__ import annotations

import math
import re
from collections import Counter

#: immediate event lines per second at most (the rest go into the counts)
MAX_IMMEDIATE = 3
_RESTART = re.compile(r"restart|reset|rewound|went back|re-?started|reconnect", re.I)



def _clip(text: str, width: int) -> str:
    """``text`` cut to at most ``width`` characters at a word boundary, marked with "..."."""
    if len(text) <= width:
        return text
    cut = text[:width - 3]
    head = cut.rsplit(" ", 1)[0] if " " in cut else cut
    return head.rstrip(" ,;:") + "..."

def kind_name(kind: int) -> str:
    from schemas import safety_pb2

    try:
        return safety_pb2.SafetyEvent.Kind.Name(kind)
    except ValueError:
        return f"kind {kind}"


def is_restart(ev) -> bool:
    """True for a safety event reporting a restart (simulator or service), by kind or reason."""
    from schemas import safety_pb2

    return ev.kind == safety_pb2.SafetyEvent.SERVICE_RESTART or bool(_RESTART.search(f"{ev.reason} {ev.source}"))


def _f(x: float, fmt: str = ".2f") -> str:
    return format(x, fmt) if math.isfinite(x) else "n/a"


def fmt_indicators(m) -> str:
    i = m.indicators
    return (f"T_co {_f(i.t_co)} T_res {_f(i.t_res)} T_cont {_f(i.t_cont)} P_m {_f(i.p_m)} P_c {_f(i.p_c)} "
            f"|y_CG| max {_f(i.lateral_error_max)} m")


def trial_window(windows, start_sim: float | None):
    """The latest ``metrics/live`` window that lies mostly inside the trial, or None.

    The metrics service publishes windows between trials too (the rest); one published just
    before START_TRIAL reaches the console after it subscribed, and was shown as the trial's
    first indicators (newcomer trial). ``start_sim`` is the simulated time [s] at START_TRIAL
    (the latest driver input's); None: not known yet, every window counts.
    """
    for m in reversed(list(windows)):
        if start_sim is None or m.window_end - start_sim >= 0.5 * (m.window_end - m.window_start):
            return m
    return None


def trial_summary(summaries, participant: str, condition: str, trial: int):
    """The last ``metrics/trial`` summary of this trial, or None.

    Another one may arrive during a trial: a metrics service restarted before it summarises
    what it saw before (the newcomer trial's console printed such a summary, all zeros, as the
    trial's).
    """
    for m in reversed(list(summaries)):
        if (m.participant, m.condition, int(m.trial)) == (participant, condition, int(trial)):
            return m
    return None


class OperatorConsole:
    """See module doc. Times are ``time.monotonic()`` seconds.

    Parameters
    ----------
    t0 : float
        Trial start [s].
    input_stall : float
        [s] driver input silent this long = stopped.
    watched : iterable of str
        Services whose liveliness is watched (e.g. ``("assistance", "udp-adapter")``).
    needs_assistance : bool
        The condition has assistance on (its absence then invalidates the trial).
    alive : set of str
        Services alive at the start.
    """

    def __init__(self, t0: float, input_stall: float = 0.5, watched=("assistance",), needs_assistance: bool = True,
                 alive=()) -> None:
        self.t0 = float(t0)
        self.t_end: float | None = None
        self.input_stall = float(input_stall)
        self.watched = tuple(watched)
        self.needs_assistance = needs_assistance
        self._printed: set[str] = set()    # event kinds printed at once already (the rest: counts)
        self.last_driver: float | None = None
        self.driver_samples = 0
        self.driver_state = "waiting"        # waiting | ok | stopped | never
        self.stopped_at: float | None = None
        self.counts: Counter = Counter()
        self.latest = None                   # (t, kind name, sender, reason)
        self.restarts = 0
        self.pending: list[str] = []         # lines to print at the next tick
        self.invalid: list[str] = []
        self._immediate: list[float] = []    # times of immediate event lines (rate limit)
        self.alive = set(alive)
        self._gone: dict[str, float] = {}
        for name in self.watched:
            if name not in self.alive:
                self._gone[name] = self.t0
                self.pending.append(f"WARNING: {name} is not alive at the trial start (no liveliness token)")
                self._invalidate(name, f"{name} absent at the start")

    # ---- inputs (bus threads) -----------------------------------------------------------
    def on_driver(self, t: float) -> None:
        self.last_driver = t
        self.driver_samples += 1

    def on_event(self, ev, t: float) -> None:
        if ev.header.sender == "session":
            return
        name = kind_name(ev.kind)
        self.counts[name] += 1
        sender = ev.header.sender or ev.source or "?"
        self.latest = (t, name, sender, ev.reason)
        if is_restart(ev):
            self.restarts += 1
            self.pending.append(f"WARNING: restart reported by {sender} at {t - self.t0:.1f} s ({name}): {ev.reason}")
            if self.restarts == 1:
                self.invalid.append(f"restart reported by {sender} at {t - self.t0:.1f} s: {ev.reason}"[:200])
            return
        if not self.needs_assistance and ev.source == "assist" and name in ("STALE_INPUT", "RESUMED"):
            return   # a manual condition: the assistance's 0 N m late changes nothing (counted only)
        if name not in self._printed and self._may_print(t):
            self._printed.add(name)
            self.pending.append(f"  safety {name} from {sender}: {ev.reason}")

    def on_alive(self, name: str, up: bool, t: float) -> None:
        if up:
            self.alive.add(name)
        else:
            self.alive.discard(name)
        if name not in self.watched:
            return
        if not up and name not in self._gone:
            self._gone[name] = t
            self.pending.append(f"WARNING: {name} is gone at {t - self.t0:.1f} s (liveliness lost)")
            self._invalidate(name, f"{name} lost at {t - self.t0:.1f} s")
        elif up and name in self._gone:
            gone = self._gone.pop(name)
            self.pending.append(f"{name} is back at {t - self.t0:.1f} s (absent {t - gone:.1f} s)")

    def _invalidate(self, name: str, why: str) -> None:
        if name == "assistance" and not self.needs_assistance:
            return
        self.invalid.append(why)

    def _may_print(self, t: float) -> bool:
        self._immediate = [x for x in self._immediate if t - x < 1.0]
        if len(self._immediate) >= MAX_IMMEDIATE:
            return False
        self._immediate.append(t)
        return True

    # ---- outputs (main loop) ------------------------------------------------------------
    def tick(self, t: float) -> list[str]:
        """Lines to print now (warnings first come from here)."""
        last = self.last_driver
        if last is None:
            if self.driver_state == "waiting" and t - self.t0 > self.input_stall:
                self.driver_state = "never"
                self.stopped_at = self.t0
                self.pending.append(f"WARNING: no driver input for {t - self.t0:.1f} s since the trial started "
                                    f"(simulator not sending?)")
                self.invalid.append("no driver input from the trial start")
        elif t - last > self.input_stall:
            if self.driver_state in ("ok", "waiting"):
                self.driver_state = "stopped"
                self.stopped_at = last
                self.pending.append(f"WARNING: driver input stopped at {last - self.t0:.1f} s "
                                    f"(none for {t - last:.1f} s; simulator stopped sending?)")
                self.invalid.append(f"driver input stopped at {last - self.t0:.1f} s")
        else:
            if self.driver_state in ("stopped", "never"):
                self.pending.append(f"driver input resumed at {last - self.t0:.1f} s "
                                    f"(gap {last - (self.stopped_at or self.t0):.1f} s)")
            self.driver_state = "ok"
        out, self.pending = self.pending, []
        return out

    def events_summary(self) -> str:
        if not self.counts:
            return ""
        total = sum(self.counts.values())
        parts = ", ".join(f"{k} {n}" for k, n in self.counts.most_common())
        t, name, sender, reason = self.latest
        return (f"safety {total} ({parts}); latest {name} from {sender} at {self.when(t)} (received, session "
                f"clock): {_clip(reason, 80)}")

    def end(self, t: float) -> None:
        """The trial ended at ``t`` [s, monotonic]: later events are timed from its end."""
        self.t_end = float(t)

    def when(self, t: float) -> str:
        """``t`` [s, monotonic] in trial time: ``12.3 s into the trial`` or ``0.4 s after its end``."""
        if self.t_end is not None and t > self.t_end:
            return f"{t - self.t_end:.1f} s after the trial's end"
        return f"{t - self.t0:.1f} s into the trial"

    def status(self, t: float, duration: float, live=None, latency=None, t_start: float | None = None) -> str:
        """The once-a-second progress line; the live window's span is in trial time when
        ``t_start`` (simulated time [s] at the trial's start) is known, else in simulated time."""
        el = t - self.t0
        bar = "#" * int(20 * min(el / duration, 1.0))
        off = t_start if t_start is not None else 0.0
        ind = fmt_indicators(live) + f" [{max(live.window_start - off, 0.0):.0f}-{live.window_end - off:.0f} s]" \
            if live is not None else "no live indicators yet"
        line = f"[{bar:<20s}] {el:6.1f}/{duration:g} s  {ind}"
        if latency is not None and latency.samples:
            line += f"  rtt p50 {latency.p50_ms:.2f} p99 {latency.p99_ms:.2f} ms"
        elif latency is not None:   # the adapter's probe: no command answered lately
            line += f"  rtt: no command answered lately (unanswered {latency.lost})"
        if self.driver_state in ("stopped", "never"):
            line += "  DRIVER INPUT STOPPED"
        gone = sorted(self._gone)
        if gone:
            line += "  ABSENT: " + ",".join(gone)
        ev = self.events_summary()
        if ev:
            line += "\n    " + ev
        return line


__all__ = ["OperatorConsole", "fmt_indicators", "is_restart", "kind_name", "MAX_IMMEDIATE"]
