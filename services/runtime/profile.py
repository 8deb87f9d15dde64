"""The run profile every service node reads: scenario, timing mode and limits (pure core).

A profile is a TOML file; the nodes read its ``[run]`` table (``--profile FILE``)::

    [run]
    track = "circuit"        # built-in name or CSV path
    speed = 18.0             # m/s
    dt = 0.01                # s, the loop step (real time: 1/rate)
    duration = 20.0          # s of simulated time (omit: drive the track once)
    mode = "lockstep"        # or "realtime"
    law = "none"             # registered assistance law (services.laws)
    torque_cap = 10.0        # N m
    torque_slew = 100.0      # N m/s
    remnant_rms = 0.0        # N m
    assist_source = "track"  # or "live": where the assistance reads the road (below)
    ...

``assist_source`` says where the assistance service gets the road curvature its law's trajectory
generator runs on: ``"track"`` (default, simulated rigs) precomputes the law over the whole run
from ``track`` (exact for simulation, the lockstep run then reproduces the in-process one);
``"live"`` (lab rigs, the road comes from a simulator adapter) runs the generator online on the
curvature received on ``road/preview`` (previewed curvature interpolated in its
``curvatures_ahead``), sample by sample. See :mod:`services.assistance.node`.

Unknown keys are rejected by name. :meth:`RunProfile.scenario` gives the in-process
:class:`services.simulation.Scenario` (scheme ``cosim``) the distributed run reproduces.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ..errors import InputError
from ..tomlio import read_toml

MODES = ("lockstep", "realtime")
#: values of ``run.assist_source``
ASSIST_SOURCES = ("track", "live")


@dataclass(frozen=True)
class RunProfile:
    """One distributed run.

    Attributes
    ----------
    rig : rig name (key chunk).
    track : built-in track name or CSV path; ``speed`` [m/s]; ``dt`` [s];
    duration : simulated time [s], None = the track once.
    mode : "lockstep" or "realtime"; in real time the loop runs at ``1/dt`` Hz.
    delay : driver delay form, "exact" (default) or "pade".
    vehicle : vehicle parameter set name ("ls2n", "scaner"); ``vehicle_overrides`` keys of it.
    driver_overrides : DriverParams fields changed from NOMINAL.
    law : registered assistance law name; ``law_options`` its options, checked against the law's
        typed record (:data:`services.laws.LAW_OPTIONS`) when the profile is read.
    torque_cap [N m], torque_slew [N m/s] : assistance limits (applied by assistance and vehicle).
    wind : constant side wind [N].
    remnant_rms [N m], remnant_cutoff_hz [Hz], seed : driver remnant.
    preview_distances : extra curvature preview distances published [m].
    metrics_window : live indicator window [s of simulated time].
    resend_s : lockstep: re-publish a step whose inputs are missing after this long [s].
    swap_time : bumpless model swap blend time [s].
    assist_source : "track" (default: the assistance law precomputed from ``track``) or "live"
        (its generator run online on the curvature received on ``road/preview``; lab rigs).
    wait_for : services the vehicle waits for (liveliness) before step 0.
    participant, condition, trial : session metadata.
    """

    rig: str = "sim"
    track: str = "circuit"
    speed: float = 18.0
    dt: float = 0.01
    duration: float | None = None
    mode: str = "lockstep"
    delay: str = "exact"
    vehicle: str = "ls2n"
    vehicle_overrides: dict = field(default_factory=dict)
    driver_overrides: dict = field(default_factory=dict)
    law: str = "none"
    law_options: dict = field(default_factory=dict)
    torque_cap: float = 10.0
    torque_slew: float = 100.0
    wind: float = 0.0
    remnant_rms: float = 0.0
    remnant_cutoff_hz: float = 1.0
    seed: int = 0
    preview_distances: tuple = (10.0, 20.0)
    metrics_window: float = 5.0
    resend_s: float = 0.5
    swap_time: float = 1.0
    assist_source: str = "track"
    wait_for: tuple = ("driver", "assistance")
    participant: str = "demo"
    condition: str = "sim"
    trial: int = 1

    def __post_init__(self) -> None:
        def num(name: str, lo: float, *, lo_open: bool = True, hi: float = math.inf) -> None:
            v = getattr(self, name)
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise InputError(f"profile run.{name} must be a number, got {v!r}") from None
            if isinstance(v, bool) or not math.isfinite(f) or not ((f > lo) if lo_open else (f >= lo)) or f > hi:
                rel = ">" if lo_open else ">="
                raise InputError(f"profile run.{name} must be finite and {rel} {lo}"
                                 + (f" and <= {hi}" if math.isfinite(hi) else "") + f", got {v!r}")
            object.__setattr__(self, name, f)

        for name in ("speed", "torque_cap", "torque_slew", "remnant_cutoff_hz", "metrics_window",
                     "resend_s", "swap_time"):
            num(name, 0.0)
        num("dt", 0.0, hi=0.05)
        num("remnant_rms", 0.0, lo_open=False)
        num("wind", -math.inf)
        if self.duration is not None:
            num("duration", 0.0)
        if self.mode not in MODES:
            raise InputError(f"profile run.mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.assist_source not in ASSIST_SOURCES:
            raise InputError(f"profile run.assist_source must be one of {', '.join(map(repr, ASSIST_SOURCES))}, "
                             f"got {self.assist_source!r}")
        if self.delay not in ("exact", "pade"):
            raise InputError(f"profile run.delay must be 'exact' or 'pade', got {self.delay!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise InputError(f"profile run.seed must be an integer, got {self.seed!r}")
        if not isinstance(self.trial, int) or isinstance(self.trial, bool) or self.trial < 0:
            raise InputError(f"profile run.trial must be an integer >= 0, got {self.trial!r}")
        for name in ("vehicle_overrides", "driver_overrides", "law_options"):
            if not isinstance(getattr(self, name), Mapping):
                raise InputError(f"profile run.{name} must be a table, got {getattr(self, name)!r}")
        from ..laws import check_run_law

        check_run_law({"law": self.law, "law_options": self.law_options})
        try:
            dists = tuple(float(d) for d in self.preview_distances)
        except (TypeError, ValueError):
            raise InputError(f"profile run.preview_distances must be a list of numbers [m], "
                             f"got {self.preview_distances!r}") from None
        if any(not math.isfinite(d) or d <= 0 for d in dists):
            raise InputError(f"profile run.preview_distances must be > 0 m, got {self.preview_distances!r}")
        object.__setattr__(self, "preview_distances", dists)
        if isinstance(self.wait_for, str) or not all(isinstance(w, str) for w in self.wait_for):
            raise InputError(f"profile run.wait_for must be a list of service names, got {self.wait_for!r}")
        object.__setattr__(self, "wait_for", tuple(self.wait_for))
        from ..bus.keys import check_chunk

        check_chunk("profile run.rig", self.rig)
        for w in self.wait_for:
            check_chunk("profile run.wait_for", w)

    # ---- derived objects -------------------------------------------------------------
    def track_obj(self):
        from ..road.tracks import get_track

        return get_track(self.track)

    def vehicle_params(self):
        from ..vehicle.params import vehicle_set

        base = vehicle_set(self.vehicle)
        return base.replace(**dict(self.vehicle_overrides)) if self.vehicle_overrides else base

    def driver_params(self):
        from ..driver.params import NOMINAL

        return NOMINAL.replace(**dict(self.driver_overrides)) if self.driver_overrides else NOMINAL

    def steps(self, track=None) -> int:
        """Number of loop steps (same rule as :attr:`services.simulation.Scenario.steps`)."""
        track = track if track is not None else self.track_obj()
        duration = self.duration if self.duration is not None else track.length / self.speed
        return max(int(round(duration / self.dt)), 1)

    def make_law(self):
        from ..assistance.laws import make_law

        opts = {"speed": self.speed, "dt": self.dt, "vehicle": self.vehicle_params(), "driver": self.driver_params(),
                "torque_cap": self.torque_cap, "torque_slew": self.torque_slew}
        opts.update(dict(self.law_options))
        return make_law(self.law, "profile run.law_options", **opts)

    def scenario(self, track=None, scheme: str = "cosim"):
        """The in-process scenario this run reproduces (driver delay as in the profile)."""
        from ..simulation import Scenario

        track = track if track is not None else self.track_obj()
        return Scenario(track=track, speed=self.speed, dt=self.dt, duration=self.duration,
                        vehicle=self.vehicle_params(), driver=self.driver_params(), assist=self.make_law(),
                        delay=self.delay, scheme=scheme, torque_cap=self.torque_cap,
                        torque_slew=self.torque_slew, wind=self.wind, remnant_rms=self.remnant_rms,
                        remnant_cutoff_hz=self.remnant_cutoff_hz, seed=self.seed)

    def replace(self, **changes: Any) -> "RunProfile":
        return from_mapping({**self.to_mapping(), **changes})

    def to_mapping(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["preview_distances"] = list(self.preview_distances)
        d["wait_for"] = list(self.wait_for)
        if d["duration"] is None:
            del d["duration"]
        return d

    def to_toml(self) -> str:
        """The profile as a ``[run]`` TOML table (readable back by :func:`load_profile`)."""
        lines = ["[run]"]
        tables = []
        for k, v in self.to_mapping().items():
            if isinstance(v, dict):
                tables.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, v in tables:
            lines.append(f"\n[run.{k}]")
            lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items())
        return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise InputError(f"profile: cannot write value {v!r} to TOML")


def from_mapping(data: Mapping[str, Any]) -> RunProfile:
    """Build a profile from a mapping; unknown keys are rejected by name."""
    names = {f.name for f in dataclasses.fields(RunProfile)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"profile run: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(names))}")
    return RunProfile(**dict(data))


def load_profile(path: str | Path | None, table: str = "run") -> RunProfile:
    """Read the ``[run]`` table of a TOML profile (None: the defaults)."""
    if path is None:
        return RunProfile()
    p = Path(path)
    data = read_toml(p, "profile")
    run = data.get(table, {})
    if not isinstance(run, dict):
        raise InputError(f"profile {str(p)!r}: [{table}] is not a table")
    try:
        return from_mapping(run)
    except InputError as exc:
        raise InputError(f"{p}: {exc}") from None
