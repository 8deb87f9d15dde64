"""The one profile parser (pure, no zenoh): the launcher tables and the ``[run]`` table of a
TOML profile such as ``deploy/sim.toml``. Every error names the file, the table and the field.

Launcher tables ``[profile]``, ``[router]``, ``[[service]]`` (:func:`load_launch_profile`,
:func:`parse_profile`; read by ``ecopilot up``): the process graph, format and placeholders
(``{python}``, ``{rig}``, ``{router}``, ``{name}``, ``{log_dir}``, ``{profile}``) in
``deploy/README.md``.

The run every service node reads (:func:`load_profile`, :func:`from_mapping`)::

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
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from ..bus.config import check_endpoint
from ..bus.keys import check_chunk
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
        check_chunk("profile run.rig", self.rig)
        for w in self.wait_for:
            check_chunk("profile run.wait_for", w)

    # ---- derived objects (the vehicle, driver, law and scenario of a run are built in their rooms:
    # services.vehicle.params.vehicle_of, services.driver.params.driver_of,
    # services.assistance.laws.law_of and scenario_of; this room sits below them)
    def track_obj(self):
        from ..road.tracks import get_track

        return get_track(self.track)

    def steps(self, track=None) -> int:
        """Number of loop steps (same rule as :attr:`services.simulation.Scenario.steps`)."""
        track = track if track is not None else self.track_obj()
        duration = self.duration if self.duration is not None else track.length / self.speed
        return max(int(round(duration / self.dt)), 1)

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


# ---- launcher tables: [profile], [router], [[service]] -----------------------------------
RESTART_POLICIES = ("no", "on-failure", "always")
PLACEHOLDERS = ("python", "rig", "router", "name", "log_dir", "profile")
_PLACEHOLDER = re.compile(r"\{([^{}]*)\}")


@dataclass(frozen=True)
class ServiceSpec:
    """One supervised process."""

    name: str
    command: tuple[str, ...]
    restart: str = "on-failure"
    max_restarts: int = 3
    restart_delay: float = 0.5
    alive: bool = True
    env: dict[str, str] = field(default_factory=dict)
    nice: int = 0
    health_timeout: float = 0.0


@dataclass(frozen=True)
class RouterSpec:
    """The router services connect to."""

    embedded: bool = True
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    lease_ms: int | None = None
    endpoint: str | None = None
    config: str | None = None


@dataclass(frozen=True)
class Profile:
    name: str
    rig: str
    log_dir: Path
    ready_timeout: float
    stop_timeout: float
    router: RouterSpec
    services: tuple[ServiceSpec, ...]
    source: str = "<dict>"


def _get(table: dict[str, Any], key: str, kind, default, where: str):
    if key not in table:
        return default
    value = table[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise InputError(f"{where}: {key} = {value!r} is not a {kind.__name__}")
    return value


def _positive(where: str, key: str, value: float) -> float:
    if not value > 0:
        raise InputError(f"{where}: {key} = {value!r} must be > 0")
    return value


def expand(command: tuple[str, ...] | list[str], values: dict[str, str], where: str = "command") -> list[str]:
    """Substitute ``{placeholder}`` in each argument; unknown placeholders raise InputError."""
    out = []
    for arg in command:
        for m in _PLACEHOLDER.finditer(arg):
            if m.group(1) not in values:
                raise InputError(f"{where}: unknown placeholder {{{m.group(1)}}} in {arg!r} "
                                 f"(known: {', '.join(PLACEHOLDERS)})")
        out.append(_PLACEHOLDER.sub(lambda m: str(values[m.group(1)]), arg))
    return out


def parse_profile(data: dict[str, Any], source: str = "<dict>") -> Profile:
    """Validate the launcher tables of a profile given as a dict (as read from TOML); [run] is
    read by :func:`load_profile`, other top-level tables by the rooms that use them."""
    prof = data.get("profile", {})
    if not isinstance(prof, dict):
        raise InputError(f"{source}: [profile] must be a table")
    where = f"{source} [profile]"
    name = _get(prof, "name", str, Path(source).stem, where)
    rig = check_chunk(f"{where} rig", _get(prof, "rig", str, "sim", where))
    log_dir = Path(_get(prof, "log_dir", str, "out/logs", where))
    ready_timeout = _positive(where, "ready_timeout", _get(prof, "ready_timeout", float, 30.0, where))
    stop_timeout = _positive(where, "stop_timeout", _get(prof, "stop_timeout", float, 5.0, where))

    rt = data.get("router", {})
    where = f"{source} [router]"
    embedded = _get(rt, "embedded", bool, True, where)
    listen = tuple(check_endpoint(f"{where} listen", e) for e in _get(rt, "listen", list, ["tcp/127.0.0.1:7447"], where))
    connect = tuple(check_endpoint(f"{where} connect", e) for e in _get(rt, "connect", list, [], where))
    lease = _get(rt, "lease_ms", int, None, where)
    endpoint = _get(rt, "endpoint", str, None, where)
    if endpoint is not None:
        check_endpoint(f"{where} endpoint", endpoint)
    if not embedded and endpoint is None:
        raise InputError(f"{where}: embedded = false needs endpoint = \"tcp/<host>:<port>\" of the router")
    if embedded and not listen:
        raise InputError(f"{where}: listen = [] but an embedded router needs a listen endpoint")
    router = RouterSpec(embedded, listen, connect, lease, endpoint, _get(rt, "config", str, None, where))

    services = []
    raw = data.get("service", [])
    if not isinstance(raw, list):
        raise InputError(f"{source}: service must be an array of tables [[service]]")
    seen: set[str] = set()
    for i, svc in enumerate(raw):
        where = f"{source} [[service]] #{i + 1}"
        sname = check_chunk(f"{where} name", svc.get("name"))
        where = f"{source} [[service]] {sname}"
        if sname in seen or sname == "router":
            raise InputError(f"{where}: name = {sname!r} is used twice (or is the reserved 'router')")
        seen.add(sname)
        unknown = set(svc) - {"name", "command", "restart", "max_restarts", "restart_delay", "alive", "env", "nice",
                             "health_timeout"}
        if unknown:
            raise InputError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        cmd = svc.get("command")
        if isinstance(cmd, str):
            import shlex

            cmd = shlex.split(cmd)
        if not isinstance(cmd, list) or not cmd or not all(isinstance(a, str) for a in cmd):
            raise InputError(f"{where}: command = {cmd!r} must be a non-empty list of strings")
        expand(cmd, {k: "" for k in PLACEHOLDERS}, where + " command")
        restart = _get(svc, "restart", str, "on-failure", where)
        if restart not in RESTART_POLICIES:
            raise InputError(f"{where}: restart = {restart!r} is not one of {', '.join(RESTART_POLICIES)}")
        max_restarts = _get(svc, "max_restarts", int, 3, where)
        if max_restarts < 0:
            raise InputError(f"{where}: max_restarts = {max_restarts} must be >= 0")
        delay = _get(svc, "restart_delay", float, 0.5, where)
        if delay < 0:
            raise InputError(f"{where}: restart_delay = {delay} must be >= 0")
        env = _get(svc, "env", dict, {}, where)
        if not all(isinstance(v, str) for v in env.values()):
            raise InputError(f"{where}: env = {env!r} values must be strings")
        nice = _get(svc, "nice", int, 0, where)
        if not 0 <= nice <= 19:
            raise InputError(f"{where}: nice = {nice} must be in [0, 19]")
        health_timeout = _get(svc, "health_timeout", float, 0.0, where)
        if health_timeout < 0:
            raise InputError(f"{where}: health_timeout = {health_timeout} must be >= 0")
        services.append(ServiceSpec(sname, tuple(cmd), restart, max_restarts, delay,
                                    _get(svc, "alive", bool, True, where), dict(env), nice, health_timeout))
    return Profile(name, rig, log_dir, ready_timeout, stop_timeout, router, tuple(services), source)


_CERT_FILE = re.compile(r'"([^"\s]+\.(?:pem|key))"')


def with_tls(profile: Profile, where: str = "--tls") -> Profile:
    """The profile on its router config's TLS twin (``ecopilot up --tls``, ``deploy/lab/``).

    ``[router] config = "X.json5"`` becomes ``X-tls.json5`` (mutual TLS and access control,
    ``deploy/lab/zenoh-<host>-tls.json5``), and each ``tcp/`` listen endpoint other than loopback
    becomes ``tls/`` on the same address and port (this host's services stay on
    ``tcp/127.0.0.1``). Paths are relative to the working directory, as the launcher reads them.

    Raises
    ------
    InputError
        The profile has no json5 router config, its TLS twin does not exist, or a certificate or key
        it names does not exist (naming the file and ``deploy/lab/make-certs.sh``).
    """
    cfg = profile.router.config
    if not cfg or not cfg.endswith(".json5"):
        raise InputError(f"{where}: the profile's [router] config is {cfg!r}, not a zenoh json5 file with a -tls twin "
                         "(the host profiles of deploy/lab/ have one)")
    tls = cfg[: -len(".json5")] + "-tls.json5"
    if not Path(tls).is_file():
        raise InputError(f"{where}: {tls!r}, the TLS twin of [router] config {cfg!r}, does not exist (in {Path.cwd()}:"
                         " run ecopilot up from the checkout, as the profile's paths are relative)")
    for f in dict.fromkeys(_CERT_FILE.findall(Path(tls).read_text())):
        if not Path(f).is_file():
            raise InputError(f"{where}: {f!r} (named by {tls}) does not exist: make the lab's certificates with "
                             "deploy/lab/make-certs.sh and copy this host's to deploy/lab/certs/ (see deploy/lab/README.md)")
    local = ("tcp/127.0.0.1:", "tcp/localhost:", "tcp/[::1]:")
    listen = tuple("tls/" + e[len("tcp/"):] if e.startswith("tcp/") and not e.startswith(local) else e
                   for e in profile.router.listen)
    return replace(profile, router=replace(profile.router, config=tls, listen=listen))


def load_launch_profile(path: str | Path) -> Profile:
    """Read and validate the launcher tables of a TOML profile."""
    p = Path(path)
    return parse_profile(read_toml(p, "profile"), str(p))


def placeholder_values(profile: Profile, router_endpoint: str, name: str) -> dict[str, str]:
    src = Path(profile.source)
    return {"python": sys.executable, "rig": profile.rig, "router": router_endpoint, "name": name,
            "log_dir": str(profile.log_dir), "profile": str(src.resolve()) if src.is_file() else profile.source}
