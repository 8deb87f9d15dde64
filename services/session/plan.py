"""Experiment plans (pure core): conditions, practice trials, counterbalanced orders.

A plan file (TOML, e.g. ``deploy/plans/example.toml``)::

    [plan]
    name = "sharing-levels"
    counterbalance = "williams"     # "williams" | "latin" | "none"
    repetitions = 1                 # each condition this many times (blocks, same order)
    trial_duration = 120.0          # s
    # participants = ["P01", "P02"] # optional: row = position in this list; else the number in the ID

    [practice]
    trials = 2
    condition = "manual"            # a condition name
    duration = 60.0                 # s

    [[condition]]
    name = "manual"
    assistance = false

    [[condition]]
    name = "shared50"
    assistance = true
    sharing = 0.5                   # sharing level in [0, 1] (the assistance's authority)
    # optional: law, alpha_ant, alpha_comp, gains, torque_cap, torque_scale
    # (services/session/conditions.py; any other key is an error naming the valid ones)

Designs:

* :func:`latin_square` - cyclic Latin square (row ``i`` is ``i, i+1, ...`` mod n): every
  condition once per row and once per position;
* :func:`williams_design` - Williams (1949) square: for even n, n rows in which every condition
  appears once per position and every ordered pair of distinct conditions is adjacent exactly
  once (first-order carry-over balanced); for odd n, 2n rows (the square and its mirror), in
  which each ordered pair is adjacent exactly twice.

Participant ``P07`` gets row ``(7 - 1) mod rows`` (the number in the ID) unless the plan lists
participants, in which case the row is the position in the list.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..tomlio import read_toml
from .conditions import ConditionSettings, parse_condition

COUNTERBALANCE = ("williams", "latin", "none")
_ID = re.compile(r"^[A-Za-z0-9_-]+$")


def latin_square(n: int) -> list[list[int]]:
    """Cyclic Latin square of order ``n``: ``rows[i][j] = (i + j) % n``."""
    n = _order(n)
    return [[(i + j) % n for j in range(n)] for i in range(n)]


def williams_design(n: int) -> list[list[int]]:
    """Williams design of order ``n`` (n rows for even n, 2n rows for odd n); see module docstring."""
    n = _order(n)
    first = [0]
    lo, hi = 1, n - 1
    take_lo = True
    while len(first) < n:
        if take_lo:
            first.append(lo)
            lo += 1
        else:
            first.append(hi)
            hi -= 1
        take_lo = not take_lo
    rows = [[(c + i) % n for c in first] for i in range(n)]
    if n % 2 == 1:
        rows += [list(reversed(r)) for r in rows]
    return rows


def _order(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"design order must be an integer >= 1, got {n!r}")
    return n


@dataclass(frozen=True)
class Condition:
    """One experimental condition.

    Attributes
    ----------
    name : str
        Label (``[A-Za-z0-9_-]``), recorded in SessionControl.condition.
    settings : ConditionSettings
        What the assistance does in this condition (:mod:`services.session.conditions`).
    """

    name: str
    settings: ConditionSettings = field(default_factory=ConditionSettings)

    @property
    def assistance(self) -> bool:
        """Whether the assistance is on."""
        return self.settings.assistance

    @property
    def sharing(self) -> float:
        """Sharing level in [0, 1] (0 with the assistance off)."""
        return self.settings.sharing


@dataclass(frozen=True)
class Trial:
    """One trial in a participant's order."""

    index: int            # 1-based trial number in the session
    condition: Condition
    practice: bool
    duration: float       # s
    repetition: int = 1


@dataclass(frozen=True)
class Plan:
    """A validated experiment plan."""

    name: str
    conditions: tuple[Condition, ...]
    counterbalance: str = "williams"
    repetitions: int = 1
    trial_duration: float = 120.0
    practice_trials: int = 0
    practice_condition: str | None = None
    practice_duration: float = 60.0
    participants: tuple[str, ...] = ()
    source: str = "<plan>"

    def condition(self, name: str) -> Condition:
        """The condition called ``name`` (InputError listing the known ones)."""
        for c in self.conditions:
            if c.name == name:
                return c
        raise InputError(f"{self.source}: condition {name!r} not in the plan; known: "
                         f"{', '.join(c.name for c in self.conditions)}")

    def design(self) -> list[list[int]]:
        """Rows of condition indices (one row per counterbalancing group)."""
        n = len(self.conditions)
        if self.counterbalance == "williams":
            return williams_design(n)
        if self.counterbalance == "latin":
            return latin_square(n)
        return [list(range(n))]

    def row_of(self, participant: str) -> int:
        """Design row of a participant (see module docstring)."""
        check_participant(participant)
        rows = len(self.design())
        if self.participants:
            if participant not in self.participants:
                raise InputError(f"{self.source}: participant {participant!r} not in [plan] participants")
            return self.participants.index(participant) % rows
        m = re.search(r"(\d+)", participant)
        if not m:
            raise InputError(f"participant {participant!r} has no number (e.g. P07) and the plan lists none")
        num = int(m.group(1))
        if num < 1:
            raise InputError(f"participant {participant!r}: numbers start at 1")
        return (num - 1) % rows

    def order(self, participant: str) -> list[Trial]:
        """The participant's trials: practice first, then the counterbalanced conditions."""
        row = self.design()[self.row_of(participant)]
        trials: list[Trial] = []
        if self.practice_trials:
            pc = self.condition(self.practice_condition) if self.practice_condition else self.conditions[row[0]]
            for k in range(self.practice_trials):
                trials.append(Trial(len(trials) + 1, pc, True, self.practice_duration, k + 1))
        for rep in range(self.repetitions):
            for ci in row:
                trials.append(Trial(len(trials) + 1, self.conditions[ci], False, self.trial_duration, rep + 1))
        return trials


def check_participant(p: Any) -> str:
    """A participant pseudonym: ``[A-Za-z0-9_-]+`` (never a real name)."""
    if not isinstance(p, str) or not _ID.match(p):
        raise InputError(f"participant {p!r} must be a pseudonym of letters, digits, '_' or '-' (e.g. P07)")
    return p


def _num(where: str, key: str, v: Any, lo: float, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise InputError(f"{where}: {key} = {v!r} must be a number in [{lo:g}, {hi:g}]")
    return float(v)


def _int(where: str, key: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise InputError(f"{where}: {key} = {v!r} must be an integer >= {lo}")
    return v


def parse_plan(data: dict[str, Any], source: str = "<plan>") -> Plan:
    """Validate a plan given as a dict (as read from TOML)."""
    unknown = sorted(set(data) - {"plan", "practice", "condition"})
    if unknown:
        raise InputError(f"{source}: unknown table(s) {', '.join(map(repr, unknown))}")
    pl = data.get("plan", {})
    where = f"{source} [plan]"
    bad = sorted(set(pl) - {"name", "counterbalance", "repetitions", "trial_duration", "participants"})
    if bad:
        raise InputError(f"{where}: unknown key(s) {', '.join(map(repr, bad))}")
    cb = pl.get("counterbalance", "williams")
    if cb not in COUNTERBALANCE:
        raise InputError(f"{where}: counterbalance = {cb!r} is not one of {', '.join(COUNTERBALANCE)}")
    reps = _int(where, "repetitions", pl.get("repetitions", 1), 1)
    dur = _num(where, "trial_duration", pl.get("trial_duration", 120.0), 1e-3)
    parts = pl.get("participants", [])
    if not isinstance(parts, list):
        raise InputError(f"{where}: participants = {parts!r} must be a list of pseudonyms")
    parts = [check_participant(p) for p in parts]
    if len(set(parts)) != len(parts):
        raise InputError(f"{where}: participants lists a pseudonym twice")

    raw = data.get("condition", [])
    if not isinstance(raw, list) or not raw:
        raise InputError(f"{source}: needs at least one [[condition]]")
    conds: list[Condition] = []
    for i, c in enumerate(raw):
        w = f"{source} [[condition]] #{i + 1}"
        if not isinstance(c, dict):
            raise InputError(f"{w}: must be a table, got {c!r}")
        name = c.get("name")
        if not isinstance(name, str) or not _ID.match(name):
            raise InputError(f"{w}: name = {name!r} must be letters, digits, '_' or '-'")
        if any(x.name == name for x in conds):
            raise InputError(f"{w}: name = {name!r} used twice")
        conds.append(Condition(name, parse_condition(c, f"{w} {name}")))

    pr = data.get("practice", {})
    where = f"{source} [practice]"
    bad = sorted(set(pr) - {"trials", "condition", "duration"})
    if bad:
        raise InputError(f"{where}: unknown key(s) {', '.join(map(repr, bad))}")
    ptrials = _int(where, "trials", pr.get("trials", 0), 0)
    pcond = pr.get("condition")
    if pcond is not None and pcond not in [c.name for c in conds]:
        raise InputError(f"{where}: condition = {pcond!r} is not a [[condition]] name")
    pdur = _num(where, "duration", pr.get("duration", 60.0), 1e-3)
    return Plan(str(pl.get("name", Path(source).stem)), tuple(conds), cb, reps, dur, ptrials, pcond, pdur,
                tuple(parts), source)


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan file."""
    p = Path(path)
    return parse_plan(read_toml(p, "plan file"), str(p))
