"""Liveliness tokens and readiness helpers.

Every service declares ``ecopilot/<rig>/alive/<service>`` while it runs
(:func:`declare_alive`). A killed process's token disappears in ~10 ms; a frozen one after the
transport lease. :func:`wait_for_services` and :func:`wait_matching` replace fixed sleeps.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

from services.errors import EcopilotError

from . import keys


class BusTimeout(EcopilotError, TimeoutError):
    """A readiness wait ran out of time (the message says what was missing)."""


def declare_alive(session, rig: str, service: str):
    """Declare the liveliness token of ``service``; keep the returned token alive."""
    return session.liveliness().declare_token(keys.alive(rig, service))


class AliveMonitor:
    """Follows the set of alive services of a rig from liveliness tokens.

    ``on_change(service, alive)`` (optional) runs on zenoh's thread at each change.
    """

    def __init__(self, session, rig: str, on_change: Callable[[str, bool], None] | None = None) -> None:
        import zenoh

        self._kind_put = zenoh.SampleKind.PUT
        self._cond = threading.Condition()
        self.alive: set[str] = set()
        self.last_change: dict[str, float] = {}
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(keys.alive_all(rig), self._on_sample, history=True)

    def _on_sample(self, sample) -> None:
        try:
            name = keys.service_name(str(sample.key_expr))
        except Exception:
            return
        up = sample.kind == self._kind_put
        with self._cond:
            if up:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            self.last_change[name] = time.monotonic()
            self._cond.notify_all()
        if self._on_change is not None:
            self._on_change(name, up)

    def wait(self, names: Iterable[str], timeout: float, *, alive: bool = True) -> None:
        """Wait until every name in ``names`` is alive (or, with ``alive=False``, gone).

        Raises
        ------
        BusTimeout
            Naming the services still missing (or still alive).
        """
        wanted = set(names)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = (wanted - self.alive) if alive else (wanted & self.alive)
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    state = "not alive" if alive else "still alive"
                    raise BusTimeout(f"services {sorted(missing)} {state} after {timeout:g} s")
                self._cond.wait(left)

    def snapshot(self) -> set[str]:
        with self._cond:
            return set(self.alive)

    def close(self) -> None:
        self._sub.undeclare()


def wait_for_services(session, rig: str, names: Iterable[str], timeout: float) -> None:
    """Block until the liveliness tokens ``ecopilot/<rig>/alive/<name>`` of all ``names`` exist.

    Raises
    ------
    BusTimeout
        After ``timeout`` seconds, naming the missing services.
    """
    mon = AliveMonitor(session, rig)
    try:
        mon.wait(names, timeout)
    finally:
        mon.close()


def wait_matching(publisher, timeout: float) -> None:
    """Block until ``publisher`` (zenoh or :class:`TypedPublisher`) has a matching subscriber.

    Uses ``matching_status.matching`` (the status object itself is always truthy).

    Raises
    ------
    BusTimeout
    """
    pub = getattr(publisher, "publisher", publisher)
    ready = threading.Event()

    def on_status(status) -> None:
        if status.matching:
            ready.set()

    listener = pub.declare_matching_listener(on_status)
    try:
        if pub.matching_status.matching:
            return
        if not ready.wait(timeout):
            if pub.matching_status.matching:
                return
            raise BusTimeout(f"no subscriber matched {pub.key_expr} after {timeout:g} s")
    finally:
        listener.undeclare()
