"""The one node scaffold: arguments, session, stop signals, liveliness, health, ready line, leaving.

Every process of the platform (the nodes, the recorder, the adapters, the live view, the router)
stops through :func:`stop_event` (SIGTERM/SIGINT set an event; with a zenoh session open, SIGINT
may not stop a process and ``sys.exit()`` can hang, REFERENCE.md section 7), reports through
:class:`HealthReporter` and leaves through :func:`leave` (bounded close, then ``os._exit``).

A node calls :func:`start` with its name and ``argv``; it gets a :class:`Service` with the
session open on the router, the profile loaded and the stop event installed. It declares
its subscribers and publishers through :meth:`Service.sub` / :meth:`Service.pub` (so the
health report counts them), then calls :meth:`Service.ready` (liveliness token
``ecopilot/<rig>/alive/<service>``, health READY, a ``ecopilot-<service> ready`` line on
stdout), waits on :attr:`Service.stop`, and leaves with :meth:`Service.leave`.
The recorder (its own command line) constructs a :class:`Service` directly; the adapters (a
liveliness token that follows the control loop's heartbeat, health published by the loop, a
1 s lease) and the router (a router session) use its parts: :func:`stop_event`,
:class:`HealthReporter`, :func:`leave`.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from typing import Any, Callable

from ..errors import EcopilotError, InputError
from .profile import RunProfile, load_profile

class StopFlag:
    """A stop event that a signal handler may set: a plain flag, polled by :meth:`wait`.

    ``threading.Event.set()`` in a signal handler deadlocks when the handler runs while the main
    thread holds that event's condition lock (inside ``Event.wait``, entering or leaving it): the
    handler blocks on a lock its own thread holds, for good, and the process ignores SIGTERM (a
    recorder that never finishes its file). Setting this flag takes no lock; :meth:`wait` sleeps
    in slices of :data:`POLL_S` and returns within one slice of a :meth:`set` from any thread or
    handler. Same methods as ``threading.Event``: ``set``, ``is_set``, ``clear``, ``wait``.
    """

    #: longest a waiter sleeps before it looks at the flag again [s]
    POLL_S = 0.02

    def __init__(self) -> None:
        self._flag = False

    def set(self) -> None:
        self._flag = True

    def is_set(self) -> bool:
        return self._flag

    def clear(self) -> None:
        self._flag = False

    def wait(self, timeout: float | None = None) -> bool:
        """Until set or ``timeout`` [s] (None: no limit); True if set."""
        end = None if timeout is None else time.monotonic() + timeout
        while not self._flag:
            left = self.POLL_S if end is None else min(self.POLL_S, end - time.monotonic())
            if left <= 0.0:
                break
            time.sleep(left)
        return self._flag


_STOP = StopFlag()

#: Longest a process spends closing its zenoh objects on the way out [s].
LEAVE_TIMEOUT_S = 3.0


def stop_event() -> StopFlag:
    """Install SIGTERM/SIGINT handlers (main thread only) that set and return the stop flag
    (:class:`StopFlag`: a handler takes no lock)."""

    def handler(signum, frame) -> None:  # noqa: ARG001
        _STOP.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return _STOP


def leave(code: int = 0, *closables) -> None:
    """Close ``closables`` (sessions, tokens; errors ignored), flush stdio, ``os._exit(code)``.

    Closing a zenoh session can hang (REFERENCE section 7); a timer leaves with the same code
    after :data:`LEAVE_TIMEOUT_S`, so a stop never needs the supervisor's SIGKILL. A close that
    blocks while holding the GIL would stop that timer too: SIGALRM, default action (the kernel
    ends the process, no Python code runs), five seconds later, is the last resort.
    """
    timer = threading.Timer(LEAVE_TIMEOUT_S, os._exit, args=(code,))
    timer.daemon = True
    timer.start()
    last = math.ceil(LEAVE_TIMEOUT_S) + 5.0   # well after the timer: a loaded machine delays its thread
    armed = signal.getitimer(signal.ITIMER_REAL)[0]
    if threading.current_thread() is threading.main_thread() and not 0.0 < armed <= last:   # never later
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.setitimer(signal.ITIMER_REAL, last)
    for c in closables:
        try:
            c.close() if hasattr(c, "close") else c.undeclare()
        except Exception:
            pass
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class HealthReporter:
    """Publishes ``ServiceHealth`` on ``ecopilot/<rig>/health/<service>`` from a thread every
    ``period`` seconds; the node updates the counters in :attr:`msg` as it runs."""

    def __init__(self, session, rig: str, service: str, period: float = 1.0) -> None:
        from schemas import health_pb2

        from ..bus import keys
        from ..bus.typed import TypedPublisher

        self.pub = TypedPublisher(session, keys.health(rig, service), health_pb2.ServiceHealth, sender=service)
        self.msg = health_pb2.ServiceHealth(service=service, pid=os.getpid(),
                                            state=health_pb2.ServiceHealth.STARTING)
        self.period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"health-{service}", daemon=True)

    def start(self, state: int | None = None) -> "HealthReporter":
        self.msg.state = self.msg.READY if state is None else state
        self._thread.start()
        return self

    def publish(self) -> None:
        self.pub.put(self.msg)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.publish()
            except Exception:
                pass
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()


READY_SUFFIX = "ready"


def build_parser(name: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m services.{name}.node", description=description)
    p.add_argument("--rig", default=None, help="rig name (default: the profile's run.rig)")
    p.add_argument("--router", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--profile", default=None, help="TOML profile with a [run] table")
    p.add_argument("--name", default=None, help=f"service name (default {name})")
    p.add_argument("--lease-ms", type=int, default=1000, help="zenoh transport lease [ms]")
    p.add_argument("--log-level", default="INFO")
    from .sched import add_arguments

    add_arguments(p)
    return p


class Service:
    """A running node (see module doc).

    ``args`` needs ``name``, ``rig``, ``router`` (one endpoint or a list) and ``lease_ms``; an
    optional ``config`` is a zenoh json5 file (the recorder's ``--config``). Nodes with their own
    command line (the recorder) build ``args`` themselves and construct a Service directly.
    """

    def __init__(self, name: str, args: argparse.Namespace, profile: RunProfile, mode: str = "peer") -> None:
        from ..bus.config import open_session

        self.name = args.name or name
        self.args = args
        self.profile = profile
        self.rig = args.rig or profile.rig
        from ..bus.keys import check_chunk

        check_chunk("rig", self.rig)
        check_chunk("name", self.name)
        self.log = logging.getLogger(f"ecopilot.{self.name}")
        self.stop = stop_event()
        cfg_file = getattr(args, "config", None)
        # a lab's json5 file (config_file) sets its own mode; otherwise ``mode`` (a peer: the fast wiring)
        self.session = open_session(args.router, lease_ms=args.lease_ms, config_file=cfg_file,
                                    **({} if cfg_file else {"mode": mode}))
        self.subs: list[Any] = []
        self.pubs: list[Any] = []
        self.extra: dict[str, int] = {}     # node-specific counters (logged at exit)
        self.lock = threading.Lock()
        self.token = None
        self.health = None
        self.sched = getattr(args, "sched_report", "default")

    # ---- bus helpers ------------------------------------------------------------------
    def pub(self, key: str, msg_type, **kw):
        from ..bus.typed import TypedPublisher

        p = TypedPublisher(self.session, key, msg_type, sender=self.name, **kw)
        self.pubs.append(p)
        return p

    def sub(self, key: str, msg_type, callback: Callable, **kw):
        from ..bus.typed import TypedSubscriber

        s = TypedSubscriber(self.session, key, msg_type, callback, **kw)
        self.subs.append(s)
        return s

    def count(self, name: str, n: int = 1) -> None:
        self.extra[name] = self.extra.get(name, 0) + n

    def totals(self) -> dict[str, int]:
        """Summed subscriber counters plus published messages and node counters."""
        t = {"received": 0, "decode_errors": 0, "non_finite": 0, "sequence_gaps": 0}
        for s in self.subs:
            st = s.stats
            t["received"] += st.received
            t["decode_errors"] += st.decode_errors
            t["non_finite"] += st.non_finite
            t["sequence_gaps"] += st.sequence_gaps
        t["published"] = sum(p.seq for p in self.pubs)
        t.update(self.extra)
        return t

    def ready(self, detail: str = "", *, line: str | None = None, health: bool = True) -> None:
        """Start the health heartbeat, declare the liveliness token, print the ready line
        (``ecopilot-<name> ready rig=.. pid=.. sched=.. <detail>``, or ``line`` if given: a node
        whose ready line tools parse, e.g. the recorder's ``ecopilot-recorder ready path=<file>``).
        ``health=False``: no heartbeat (the recorder, whose file holds only what others publish)."""
        from ..bus.liveliness import declare_alive

        if health:
            rep = HealthReporter(self.session, self.rig, self.name)
            base_publish = rep.publish

            def publish() -> None:
                t = self.totals()
                m = rep.msg
                m.received, m.published = t["received"], t["published"]
                m.decode_errors, m.non_finite, m.sequence_gaps = (t["decode_errors"], t["non_finite"],
                                                                  t["sequence_gaps"])
                m.restarts = int(os.environ.get("ECOPILOT_RESTARTS", "0") or 0)
                m.detail = " ".join(f"{k}={v}" for k, v in sorted(self.extra.items()))[:200]
                base_publish()

            rep.publish = publish  # type: ignore[method-assign]
            self.health = rep.start()
        self.token = declare_alive(self.session, self.rig, self.name)
        if line is None:
            line = f"ecopilot-{self.name} {READY_SUFFIX} rig={self.rig} pid={os.getpid()} sched={self.sched} {detail}"
        print(line.rstrip(), flush=True)

    def leave(self, code: int = 0, *closables) -> None:
        """Log the counters; undeclare ``closables`` and the subscribers (no callback then
        publishes on a closing session), close the token and session; ``os._exit(code)``."""
        self.log.info("exit counters %s", self.totals())
        if self.health is not None:
            self.health.stop()
        leave(code, *closables, *self.subs, *([self.token] if self.token is not None else []), self.session)


def start(name: str, argv: list[str] | None, description: str,
          add_args: Callable[[argparse.ArgumentParser], None] | None = None) -> Service:
    """Parse ``argv``, set up logging, load the profile and open the session.

    Bad arguments or profile: one line on stderr and exit 2 (never a traceback).
    """
    p = build_parser(name, description)
    if add_args is not None:
        add_args(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO), stream=sys.stderr,
                        format=f"%(asctime)s {name}[%(process)d] %(levelname)s %(name)s: %(message)s")
    sys.setswitchinterval(1e-4)
    try:
        from .sched import apply, parse_cpus

        # before the session: zenoh's threads, created when it opens, inherit the scheduling
        args.sched_report = apply(args.rt_priority, parse_cpus(args.cpus), args.nice)
        profile = load_profile(args.profile)
        return Service(name, args, profile)
    except EcopilotError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr, flush=True)
        os._exit(2)
    except Exception as exc:  # zenoh refusing the endpoint, etc.
        print(f"{name}: error: cannot start: {exc}", file=sys.stderr, flush=True)
        os._exit(2)


def guarded_main(svc: Service, body: Callable[[Service], int]) -> None:
    """Run ``body(svc)``; an InputError or unexpected error is logged and leaves non-zero."""
    code = 1
    try:
        code = int(body(svc) or 0)
    except InputError as exc:
        svc.log.error("%s", exc)
        code = 2
    except Exception:
        svc.log.exception("%s failed", svc.name)
        code = 1
    svc.leave(code)
