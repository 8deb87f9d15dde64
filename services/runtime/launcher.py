"""Launcher/supervisor: starts the router and the services of a profile as separate OS processes.

* one log file per process: ``<log_dir>/<name>.log`` (appended; a line marks each (re)start);
* restart policy per service (``no``, ``on-failure``, ``always``) with ``max_restarts``; each
  restart is published as a ``SafetyEvent`` (``SERVICE_RESTART``) on ``ecopilot/<rig>/safety/event``
  so the recording says when;
* health from liveliness tokens (``ecopilot/<rig>/alive/<service>``);
* clean shutdown: services get SIGTERM in reverse profile order (list the recorder first so it
  stops last and its file holds everything), up to ``stop_timeout`` each, then SIGKILL; the
  router stops last.

It starts commands from the profile; it never imports a service module.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import IO

from schemas import safety_pb2
from services.errors import EcopilotError

from ..bus import keys
from .profile import Profile, ServiceSpec, expand, placeholder_values
from .router import parse_ready_line

log = logging.getLogger("ecopilot.launcher")


class LaunchError(EcopilotError):
    """A process of the profile could not be started or did not become ready."""


@dataclass
class Child:
    """Run-time state of one supervised process."""

    spec: ServiceSpec
    argv: list[str]
    proc: subprocess.Popen | None = None
    logfile: IO | None = None
    restarts: int = 0
    exits: list[int] = field(default_factory=list)
    failed: bool = False
    restart_at: float | None = None
    started_at: float = 0.0
    seen_alive: bool = False        # this process showed its token at least once
    gone_since: float | None = None  # token lost while the process runs
    health_kills: int = 0

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def _kill_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            pass


def _stop_process(proc: subprocess.Popen, timeout: float) -> int:
    """SIGTERM, wait up to ``timeout`` s, then SIGKILL. Returns the exit code."""
    if proc.poll() is None:
        _kill_group(proc, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            _kill_group(proc, signal.SIGKILL)
            proc.wait()
    # reap anything left in the group (grandchildren)
    _kill_group(proc, signal.SIGKILL)
    return proc.returncode


class Launcher:
    """Supervise the processes of ``profile``.

    Typical use::

        la = Launcher(load_launch_profile("deploy/sim.toml"))
        la.start()            # router ready, services spawned
        la.wait_ready()       # every alive=true service has its liveliness token
        ...                   # la.supervise_once() periodically, or la.run(stop_event)
        la.stop()
    """

    def __init__(self, profile: Profile, *, out=None) -> None:
        self.profile = profile
        self.out = out if out is not None else sys.stderr
        self.router_endpoint: str | None = None
        self.router_proc: subprocess.Popen | None = None
        self._router_log: IO | None = None
        self.children: list[Child] = []
        self.session = None
        self.monitor = None
        self._events = None
        self._lock = threading.Lock()
        self._say_lock = threading.Lock()
        self.started = False

    # ----- output -------------------------------------------------------------------------
    def say(self, text: str) -> None:
        """One whole line on ``out`` (zenoh's threads and the main thread both report)."""
        with self._say_lock:
            self.out.write(f"[launcher] {text}\n")
            self.out.flush()

    def _open_log(self, name: str) -> IO:
        self.profile.log_dir.mkdir(parents=True, exist_ok=True)
        f = open(self.profile.log_dir / f"{name}.log", "ab", buffering=0)
        f.write(f"\n===== {time.strftime('%Y-%m-%d %H:%M:%S')} start {name} =====\n".encode())
        return f

    # ----- router ---------------------------------------------------------------------------
    def _start_router(self, listen: list[str]) -> str:
        rt = self.profile.router
        cmd = [sys.executable, "-m", "services.runtime.router", "--rig", self.profile.rig]
        for ep in listen:
            cmd += ["--listen", ep]
        for ep in rt.connect:
            cmd += ["--connect", ep]
        if rt.lease_ms is not None:
            cmd += ["--lease-ms", str(rt.lease_ms)]
        if rt.config:
            cmd += ["--config", rt.config]
        self._router_log = self._router_log or self._open_log("router")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._router_log, start_new_session=True)
        self.router_proc = proc
        ready = threading.Event()
        found: list[str] = []

        def pump() -> None:
            assert proc.stdout is not None
            for raw in proc.stdout:
                self._router_log.write(raw)
                parsed = parse_ready_line(raw.decode(errors="replace"))
                if parsed and not ready.is_set():
                    found.extend(parsed[1])
                    ready.set()
            ready.set()

        threading.Thread(target=pump, name="router-log", daemon=True).start()
        if not ready.wait(self.profile.ready_timeout) or not found:
            _stop_process(proc, 1.0)
            raise LaunchError(f"router did not print its ready line within {self.profile.ready_timeout:g} s "
                              f"(see {self.profile.log_dir / 'router.log'})")
        # prefer a loopback locator for local services
        loop = [x for x in found if "127.0.0.1" in x or "localhost" in x]
        self._router_locators = found
        return (loop or found)[0]

    # ----- services -------------------------------------------------------------------------
    def _spawn(self, child: Child) -> None:
        spec = child.spec
        if child.logfile is None:
            child.logfile = self._open_log(spec.name)
        else:
            child.logfile.write(f"\n===== {time.strftime('%H:%M:%S')} restart {child.restarts} =====\n".encode())
        env = dict(os.environ)
        env.update(spec.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        nice = spec.nice

        def pre() -> None:
            if nice:
                os.nice(nice)

        child.proc = subprocess.Popen(child.argv, stdout=child.logfile, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=env, start_new_session=True,
                                      preexec_fn=pre if nice else None)
        child.started_at = time.monotonic()
        child.restart_at = None
        child.seen_alive = False
        child.gone_since = None

    def start(self) -> None:
        """Start the router (embedded) and every service; returns once they are spawned."""
        from ..bus.config import open_session
        from ..bus.liveliness import AliveMonitor
        from ..bus.typed import TypedPublisher

        rt = self.profile.router
        if rt.embedded:
            self.router_endpoint = self._start_router(list(rt.listen))
            self.say(f"router ready on {self.router_endpoint} (log {self.profile.log_dir / 'router.log'})")
        else:
            self.router_endpoint = rt.endpoint
        assert self.router_endpoint is not None
        self.session = open_session(self.router_endpoint, mode="client", lease_ms=rt.lease_ms)
        self.monitor = AliveMonitor(self.session, self.profile.rig, self._on_alive)
        self._events = TypedPublisher(self.session, keys.safety_event(self.profile.rig),
                                      safety_pb2.SafetyEvent, sender="launcher")
        for spec in self.profile.services:
            argv = expand(spec.command, placeholder_values(self.profile, self.router_endpoint, spec.name),
                          f"{self.profile.source} [[service]] {spec.name} command")
            child = Child(spec, argv)
            try:
                self._spawn(child)
            except OSError as exc:
                self.stop()
                raise LaunchError(f"service {spec.name}: cannot start {argv[0]!r}: {exc}") from None
            self.children.append(child)
            self.say(f"started {spec.name} pid {child.proc.pid}: {' '.join(argv)}")
        self.started = True

    def _on_alive(self, name: str, up: bool) -> None:
        own = False
        for c in self.children:
            if c.spec.name == name:
                own = True
                if up:
                    c.seen_alive, c.gone_since = True, None
                elif c.seen_alive:
                    c.gone_since = time.monotonic()
        if self.started:   # a lab of several hosts: the other launchers' services are on this rig too
            self.say(f"{name} {'alive' if up else 'gone'}" + ("" if own else " (not started by this launcher: another "
                                                                             "launcher, on this host or another, or "
                                                                             "`ecopilot session`'s trial recorder)"))

    def wait_ready(self, timeout: float | None = None) -> None:
        """Wait until every ``alive = true`` service (and the router) has its liveliness token.

        Raises
        ------
        LaunchError
            Naming the services that are not alive and where their logs are.
        """
        names = [c.spec.name for c in self.children if c.spec.alive]
        if self.profile.router.embedded:
            names.append("router")
        timeout = self.profile.ready_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            self.supervise_once()
            missing = set(names) - self.monitor.snapshot()
            if not missing:
                return
            dead = [c for c in self.children if c.spec.name in missing and c.proc is None and c.restart_at is None
                    and c.exits]
            if dead:   # exited, not restarted: waiting on would only wait out ready_timeout
                c = dead[0]
                logf = self.profile.log_dir / f"{c.spec.name}.log"
                try:
                    tail = [ln for ln in logf.read_text(errors="replace").splitlines() if ln.strip()][-3:]
                except OSError:
                    tail = []
                raise LaunchError(f"{c.spec.name} exited with {c.exits[-1]} before it was alive (log: {logf}"
                                  + (": ... " + " | ".join(tail) if tail else "") + ")")
            if time.monotonic() > deadline:
                logs = ", ".join(str(self.profile.log_dir / f"{n}.log") for n in sorted(missing))
                raise LaunchError(f"services {sorted(missing)} not alive after {timeout:g} s (logs: {logs}; a loaded "
                                  f"machine may need a longer [profile] ready_timeout in {self.profile.source})")
            try:
                self.monitor.wait(missing, min(0.05, max(0.0, deadline - time.monotonic())))
            except TimeoutError:
                pass

    # ----- supervision ----------------------------------------------------------------------
    def _publish_restart(self, child: Child, code: int) -> None:
        ev = safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.SERVICE_RESTART, source=child.spec.name,
                                    value=float(code), limit=float(child.spec.max_restarts),
                                    reason=f"{child.spec.name} exited with {code}; restart {child.restarts}")
        try:
            self._events.put(ev)
        except Exception as exc:  # the bus may be gone during shutdown
            log.debug("restart event not published: %s", exc)

    def supervise_once(self) -> None:
        """Reap exited children and restart them according to their policy."""
        with self._lock:
            now = time.monotonic()
            if self.router_proc is not None and self.router_proc.poll() is not None and self.started:
                code = self.router_proc.returncode
                self.say(f"router exited with {code}; restarting on {self.router_endpoint}")
                self._start_router([self.router_endpoint])
            for c in self.children:
                if c.failed or c.proc is None:
                    continue
                if c.restart_at is not None:
                    if now >= c.restart_at:
                        self._spawn(c)
                        self.say(f"restarted {c.spec.name} pid {c.proc.pid} (restart {c.restarts})")
                    continue
                code = c.proc.poll()
                if code is None:
                    ht = c.spec.health_timeout
                    if ht > 0 and c.gone_since is not None and now - c.gone_since > ht:
                        c.health_kills += 1
                        c.gone_since = None
                        self.say(f"{c.spec.name} pid {c.proc.pid} runs but is not alive for {ht:g} s "
                                 "(frozen?): SIGKILL")
                        _kill_group(c.proc, signal.SIGKILL)
                    continue
                c.exits.append(code)
                want = c.spec.restart == "always" or (c.spec.restart == "on-failure" and code != 0)
                if want and c.restarts < c.spec.max_restarts:
                    c.restarts += 1
                    c.restart_at = now + c.spec.restart_delay
                    self.say(f"{c.spec.name} exited with {code}; restart {c.restarts}/{c.spec.max_restarts} "
                             f"in {c.spec.restart_delay:g} s")
                    self._publish_restart(c, code)
                else:
                    c.failed = code != 0 or want
                    c.proc = None
                    self.say(f"{c.spec.name} exited with {code}; "
                             + ("giving up after max_restarts" if want else f"not restarted (restart = {c.spec.restart!r})"))

    def status(self) -> dict[str, dict]:
        """Per service: pid, running, alive (liveliness), restarts, exit codes."""
        alive = self.monitor.snapshot() if self.monitor else set()
        return {c.spec.name: {"pid": c.proc.pid if c.proc else None, "running": c.running,
                              "alive": c.spec.name in alive, "restarts": c.restarts,
                              "exits": list(c.exits), "failed": c.failed,
                              "health_kills": c.health_kills} for c in self.children}

    def run(self, stop: threading.Event, duration: float | None = None, period: float = 0.05) -> None:
        """Supervise until ``stop`` is set (or ``duration`` seconds pass)."""
        end = None if duration is None else time.monotonic() + duration
        while not stop.is_set():
            self.supervise_once()
            if end is not None and time.monotonic() >= end:
                break
            stop.wait(period)

    # ----- shutdown -------------------------------------------------------------------------
    def stop(self) -> dict[str, int | None]:
        """Stop services in reverse order (SIGTERM, wait, SIGKILL), then the router.

        Returns the exit code of each service's last process.
        """
        codes: dict[str, int | None] = {}
        with self._lock:
            for c in reversed(self.children):
                c.restart_at = None
                if c.proc is not None:
                    was_running = c.proc.poll() is None
                    codes[c.spec.name] = _stop_process(c.proc, self.profile.stop_timeout)
                    if was_running:
                        self.say(f"stopped {c.spec.name} (exit {codes[c.spec.name]})")
                else:
                    codes[c.spec.name] = c.exits[-1] if c.exits else None
                c.failed = True  # no more restarts
                if c.logfile:
                    c.logfile.close()
                    c.logfile = None
            for obj in (self.monitor,):
                if obj is not None:
                    try:
                        obj.close()
                    except Exception:
                        pass
            if self.session is not None:
                try:
                    self.session.close()
                except Exception:
                    pass
                self.session = None
            self.started = False
            if self.router_proc is not None:
                codes["router"] = _stop_process(self.router_proc, self.profile.stop_timeout)
                self.router_proc = None
            if self._router_log:
                self._router_log.close()
                self._router_log = None
        return codes


def up(profile: Profile, *, duration: float | None = None, out=None) -> int:
    """``ecopilot up``: start, wait ready, supervise until SIGINT/SIGTERM (or ``duration``), stop.

    Returns 0 on a clean run, 1 if a service failed for good or never became ready.
    """
    from .service import StopFlag

    stop = StopFlag()   # set by a signal handler: no lock taken there (services.runtime.service.StopFlag)

    def handler(signum, frame) -> None:  # noqa: ARG001
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    la = Launcher(profile, out=out)
    code = 0
    try:
        la.start()
        try:
            la.wait_ready()
            la.say(f"all {len(la.children)} services up on rig {profile.rig!r}; Ctrl-C to stop")
        except LaunchError as exc:
            la.say(f"error: {exc}")
            code = 1
        if code == 0:
            la.run(stop, duration)
            if any(c.failed for c in la.children):
                code = 1
    finally:
        codes = la.stop()
        la.say("stopped: " + ", ".join(f"{k}={v}" for k, v in codes.items()))
        for s, h in old.items():
            signal.signal(s, h)
    return code
