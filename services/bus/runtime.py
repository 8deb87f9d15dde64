"""Process helpers for service nodes: stop on SIGTERM/SIGINT, health heartbeat, leaving.

With a zenoh session open, SIGINT may not stop a process and ``sys.exit()`` can hang
(REFERENCE.md section 7): a node waits on :func:`stop_event`, finishes its work (files), then
calls :func:`leave`, which closes what it can and ends with ``os._exit``.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time

from schemas import health_pb2

from . import keys
from .typed import TypedPublisher

_STOP = threading.Event()


def stop_event() -> threading.Event:
    """Install SIGTERM/SIGINT handlers (main thread only) that set and return the stop event."""

    def handler(signum, frame) -> None:  # noqa: ARG001
        _STOP.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return _STOP


#: Longest a process spends closing its zenoh objects on the way out [s].
LEAVE_TIMEOUT_S = 3.0


def leave(code: int = 0, *closables) -> None:
    """Close ``closables`` (sessions, tokens; errors ignored), flush stdio, ``os._exit(code)``.

    Closing a zenoh session can hang (REFERENCE section 7); a timer leaves with the same code
    after :data:`LEAVE_TIMEOUT_S`, so a stop never needs the supervisor's SIGKILL.
    """
    timer = threading.Timer(LEAVE_TIMEOUT_S, os._exit, args=(code,))
    timer.daemon = True
    timer.start()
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
        self.pub = TypedPublisher(session, keys.health(rig, service), health_pb2.ServiceHealth, sender=service)
        self.msg = health_pb2.ServiceHealth(service=service, pid=os.getpid(),
                                            state=health_pb2.ServiceHealth.STARTING)
        self.period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"health-{service}", daemon=True)

    def start(self, state: int = health_pb2.ServiceHealth.READY) -> "HealthReporter":
        self.msg.state = state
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
