"""Launch profiles (TOML, e.g. ``deploy/sim.toml``): which processes to start and how.

Pure: no zenoh. The format is documented in ``deploy/README.md``::

    [profile]
    name = "sim"
    rig = "sim"
    log_dir = "out/logs"        # relative to the current directory
    ready_timeout = 30.0        # s, all services alive
    stop_timeout = 5.0          # s, per service between SIGTERM and SIGKILL

    [router]
    embedded = true             # start python -m services.bus.router
    listen = ["tcp/127.0.0.1:7447"]   # ":0" = any free port (tests)
    connect = []                # other routers to bridge to
    lease_ms = 1000
    # endpoint = "tcp/10.0.0.1:7447"  # with embedded = false: an existing router (zenohd)

    [[service]]
    name = "recorder"
    command = ["{python}", "-m", "services.recorder.node", "--rig", "{rig}", "--router", "{router}"]
    restart = "on-failure"      # "no" | "on-failure" | "always"
    max_restarts = 3
    restart_delay = 0.5         # s
    alive = true                # health from ecopilot/<rig>/alive/<name>
    env = { }                   # extra environment variables
    nice = 0                    # added niceness (observers may run at 19)
    health_timeout = 0.0        # s; > 0: a running process whose token is gone this long
                                # (frozen: its lease expired) is SIGKILLed, then restarted by policy

Placeholders in commands: ``{python}`` (this interpreter), ``{rig}``, ``{router}`` (the endpoint
services connect to, resolved after the router is up), ``{name}``, ``{log_dir}``, ``{profile}``
(absolute path of this profile file, for nodes that read its other tables such as ``[run]``).
Top-level tables other than ``[profile]``, ``[router]`` and ``[[service]]`` are left to the rooms
that read them.
"""

from __future__ import annotations

from ..tomlio import read_toml

import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.errors import InputError

from .config import check_endpoint
from .keys import check_chunk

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
    """Validate a profile given as a dict (as read from TOML)."""
    # other top-level tables (e.g. [run], read by the service nodes) belong to other rooms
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


def load_profile(path: str | Path) -> Profile:
    """Read and validate a TOML profile."""
    p = Path(path)
    return parse_profile(read_toml(p, "profile"), str(p))


def placeholder_values(profile: Profile, router_endpoint: str, name: str) -> dict[str, str]:
    src = Path(profile.source)
    return {"python": sys.executable, "rig": profile.rig, "router": router_endpoint, "name": name,
            "log_dir": str(profile.log_dir), "profile": str(src.resolve()) if src.is_file() else profile.source}
