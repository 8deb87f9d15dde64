"""A fake force-feedback device at the evdev boundary, for tests and dry runs without a wheel.

:class:`FakeFFDevice` behaves like the kernel's FF core (``ff-core``/``ff-memless``) as seen
through ``evdev.InputDevice``: an effect table of ``max_effects`` slots, ``upload_effect`` with
id -1 allocates a slot and returns its id, with an existing id updates that effect in place (a
started effect restarts with the new parameters, its replay length counted again from the
upload); ``write(EV_FF, id, 1)`` starts playback, which stops by itself after the effect's replay
length (so an effect that is not refreshed expires; length 0 plays forever);
``write(EV_FF, FF_AUTOCENTER, v)`` sets the autocentre; ``erase_effect`` frees the slot; closing
the event file erases the effects it uploaded (the kernel's flush on release, also when the
process dies). ``force(now)`` is the constant-force level acting on the wheel at ``now``;
``zero_since(now)`` the instant since which it is zero and ``max_abs`` the largest level it ever
had, both exact (expiry instants included), so a test can measure torque at the device boundary.
Every call can be appended to a log file (one line each, flushed) so that a test can check what
a killed process did last.

:class:`FakeFFServer` puts one such device in the process that observes it (the test, the
bench) behind a Unix socket; :class:`RemoteFFDevice` is the adapter side: the ``EvdevLike``
calls as synchronous requests on that socket, which plays the part of the event file (an fd
closed by ``close()`` or by the death of the adapter process erases its effects). The adapter
node uses it with ``--source fake-wheel --fake-wheel-socket PATH``. The server can also stall
its replies (a device call that blocks) or hold the reply to the next non-zero upload (to land
a signal inside an upload, deterministically).
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from .wheel import EV_FF, FF_AUTOCENTER, FF_CONSTANT, FF_GAIN


@dataclass
class AbsInfo:
    """Same fields as ``evdev.AbsInfo`` that the adapter reads."""

    value: int
    min: int
    max: int
    fuzz: int = 0
    flat: int = 0
    resolution: int = 0


class FakeFFDevice:
    """Fake evdev force-feedback wheel (see module docstring).

    Parameters
    ----------
    axis_min, axis_max : int
        Range of the angle axis.
    max_effects : int
        Effect slots (uploads beyond raise OSError like the kernel's ENOSPC).
    clock : callable
        Clock [s] used for effect expiry.
    log_path : str, optional
        File each call is appended to.
    """

    HISTORY = 200_000

    def __init__(self, axis_min: int = 0, axis_max: int = 65535, max_effects: int = 16,
                 clock: Callable[[], float] = time.monotonic, log_path: str | None = None) -> None:
        self.axis = AbsInfo((axis_min + axis_max) // 2, axis_min, axis_max)
        self.max_effects = max_effects
        self.clock = clock
        self.effects: dict[int, dict[str, Any]] = {}
        self.autocenter: int | None = None
        self.gain: int | None = None
        # bounded histories (a dry run may last hours): the last HISTORY calls
        self.calls: deque[tuple] = deque(maxlen=self.HISTORY)
        #: ``(t, call)`` for every call, ``t`` on :attr:`clock`.
        self.timed: deque[tuple[float, tuple]] = deque(maxlen=self.HISTORY)
        #: ``(t, force)`` after every change of a playing effect (upload, play, stop).
        self.forces: deque[tuple[float, int]] = deque(maxlen=self.HISTORY)
        #: Largest |force| the device ever produced (level).
        self.max_abs = 0
        self.closed = False
        self._last_nonzero = -math.inf
        self._log = open(log_path, "a", buffering=1) if log_path else None

    def _record(self, *call: Any, t: float | None = None) -> None:
        self.calls.append(call)
        self.timed.append((self.clock() if t is None else t, call))
        if self._log:
            self._log.write(" ".join(str(c) for c in call) + "\n")
            self._log.flush()

    # -- exact force timeline -------------------------------------------------------------
    @staticmethod
    def _stop_at(e: dict[str, Any]) -> float:
        since = e["playing_since"]
        return math.inf if e["length"] == 0 else since + e["length"] / 1000.0

    def _end_nonzero(self, e: dict[str, Any], now: float) -> float | None:
        """End of the current non-zero interval of ``e`` (``now`` if it is still playing)."""
        if e["playing_since"] is None or e["level"] == 0:
            return None
        return min(now, self._stop_at(e))

    def _before_change(self, now: float) -> None:
        for e in self.effects.values():
            end = self._end_nonzero(e, now)
            if end is not None:
                self._last_nonzero = max(self._last_nonzero, end)

    def _after_change(self, now: float) -> None:
        f = self.force(now)
        self.forces.append((now, f))
        self.max_abs = max(self.max_abs, abs(f))

    def zero_since(self, now: float | None = None) -> float | None:
        """Instant [clock s] since which the force is zero (``-inf`` if never non-zero), None if not zero."""
        now = self.clock() if now is None else now
        if self.force(now) != 0:
            return None
        z = self._last_nonzero
        for e in self.effects.values():
            end = self._end_nonzero(e, now)
            if end is not None:
                z = max(z, end)
        return z

    # -- the evdev boundary ----------------------------------------------------------------
    def absinfo(self, axis_num: int) -> AbsInfo:
        return self.axis

    def _check_owner(self, code: int, owner: Any) -> None:
        if owner is not None and self.effects[code].get("owner") != owner:
            raise OSError(13, f"Permission denied: effect {code} belongs to another file")

    def write(self, etype: int, code: int, value: int, owner: Any = None) -> None:
        if self.closed:
            raise OSError(19, "No such device")
        if etype != EV_FF:
            raise OSError(22, "Invalid argument")
        now = self.clock()
        if code == FF_AUTOCENTER:
            self.autocenter = value
            self._record("autocenter", value)
        elif code == FF_GAIN:
            self.gain = value
            self._record("gain", value)
        elif code in self.effects:
            self._check_owner(code, owner)
            self._before_change(now)
            e = self.effects[code]
            e["playing_since"] = now if value else None
            self._after_change(now)
            self._record("play" if value else "stop", code, t=now)
        else:
            raise OSError(22, f"Invalid argument: effect {code}")

    def upload_effect(self, effect: Any, owner: Any = None) -> int:
        if self.closed:
            raise OSError(19, "No such device")
        if effect.type != FF_CONSTANT:
            raise OSError(22, "Invalid argument: not FF_CONSTANT")
        level = int(effect.u.ff_constant_effect.level)
        length = int(effect.ff_replay.length)
        eid = int(effect.id)
        now = self.clock()
        if eid == -1:
            free = [i for i in range(self.max_effects) if i not in self.effects]
            if not free:
                raise OSError(28, "No space left on device")
            eid = free[0]
            self.effects[eid] = {"level": level, "length": length, "playing_since": None, "owner": owner}
        elif eid not in self.effects:
            raise OSError(22, f"Invalid argument: effect {eid}")
        else:
            self._check_owner(eid, owner)
            self._before_change(now)
            e = self.effects[eid]
            started = e["playing_since"] is not None and now < self._stop_at(e)
            e.update(level=level, length=length, playing_since=now if started else None)
            self._after_change(now)
        self._record("upload", eid, level, length, t=now)
        return eid

    def erase_effect(self, ff_id: int, owner: Any = None) -> None:
        if ff_id not in self.effects:
            raise OSError(22, f"Invalid argument: effect {ff_id}")
        self._check_owner(ff_id, owner)
        now = self.clock()
        self._before_change(now)
        del self.effects[ff_id]
        self._record("erase", ff_id, t=now)

    def flush(self, owner: Any = None) -> None:
        """Erase the effects of ``owner`` (all with None): what the kernel does when a file closes."""
        now = self.clock()
        self._before_change(now)
        for eid in [k for k, e in self.effects.items() if owner is None or e.get("owner") == owner]:
            del self.effects[eid]
        self._record("close", t=now)

    def close(self) -> None:
        # the kernel erases the effects of a closed file
        self.flush(None)
        self.closed = True
        if self._log:
            self._log.close()
            self._log = None

    def force(self, now: float | None = None) -> int:
        """Sum of the levels of the effects playing at ``now`` (0 when expired or stopped)."""
        now = self.clock() if now is None else now
        total = 0
        for e in self.effects.values():
            since = e["playing_since"]
            if since is not None and since <= now < self._stop_at(e):
                total += e["level"]
        return total

    def turn_to(self, fraction: float) -> None:
        """Set the axis to ``fraction`` of its range (-1 .. 1 around the centre)."""
        lo, hi = self.axis.min, self.axis.max
        self.axis.value = int(round(0.5 * (lo + hi) + 0.5 * fraction * (hi - lo)))
        if not math.isfinite(fraction):
            raise ValueError("fraction not finite")


# ----------------------------------------------------------------------------------- socket pair
class FakeFFServer:
    """The device side of a fake wheel on a Unix socket (runs in the observing process).

    Parameters
    ----------
    path : str
        Unix socket path to listen on.
    device : FakeFFDevice, optional
        The device (a fresh one on ``time.monotonic`` by default). Access it under :attr:`lock`.

    Each connection is one open event file: its requests are served in order, and when it closes
    (``RemoteFFDevice.close()`` or the death of the client process) the effects it uploaded are
    erased, recorded as ``close``.
    """

    def __init__(self, path: str, device: FakeFFDevice | None = None) -> None:
        self.path = str(path)
        self.dev = device if device is not None else FakeFFDevice()
        self.lock = threading.RLock()
        self._gate = threading.Event()
        self._gate.set()
        self._hold_next = False
        self.held = threading.Event()
        #: Set when the client sent another request while the reply to the held upload is withheld
        #: (for instance from a signal handler that interrupted the upload).
        self.request_while_held = threading.Event()
        self.connections = 0
        self.closed_connections = 0
        self.changed = threading.Condition(self.lock)
        self._sock: socket.socket | None = None
        self._stopping = False

    def start(self) -> "FakeFFServer":
        if os.path.exists(self.path):
            os.unlink(self.path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(self.path)
        self._sock.listen(4)
        threading.Thread(target=self._accept, name="fakeff-accept", daemon=True).start()
        return self

    def stop(self) -> None:
        self._stopping = True
        self._gate.set()
        if self._sock is not None:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()
        try:
            os.unlink(self.path)
        except OSError:
            pass

    def __enter__(self) -> "FakeFFServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # -- fault injection ------------------------------------------------------------------
    def stall(self) -> None:
        """From now on every device call blocks (before acting) until :meth:`resume`."""
        self._gate.clear()

    def resume(self) -> None:
        """Release a :meth:`stall` or a held upload."""
        self._gate.set()

    def hold_next_upload(self) -> None:
        """Apply the next non-zero upload but withhold its reply (sets :attr:`held`) until :meth:`resume`."""
        self.held.clear()
        self.request_while_held.clear()
        self._hold_next = True

    # -- observation (the device boundary) --------------------------------------------------
    def force(self) -> int:
        with self.lock:
            return self.dev.force()

    def zero_since(self) -> float | None:
        with self.lock:
            return self.dev.zero_since()

    def snapshot(self) -> dict[str, Any]:
        """``t``, ``force``, ``zero_since``, ``max_abs``, ``effects`` (count), ``calls`` (copy)."""
        with self.lock:
            now = self.dev.clock()
            return {"t": now, "force": self.dev.force(now), "zero_since": self.dev.zero_since(now),
                    "max_abs": self.dev.max_abs, "effects": len(self.dev.effects),
                    "connections": self.connections, "closed_connections": self.closed_connections,
                    "calls": list(self.dev.calls)}

    def wait(self, pred: Callable[[FakeFFDevice], bool], timeout: float) -> bool:
        """Wait until ``pred(device)`` holds (checked at each device call and every 5 ms)."""
        deadline = time.monotonic() + timeout
        with self.changed:
            while not pred(self.dev):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.changed.wait(min(left, 0.005))
            return True

    # -- serving ----------------------------------------------------------------------------
    def _accept(self) -> None:
        while not self._stopping:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            with self.lock:
                self.connections += 1
                owner = self.connections
            threading.Thread(target=self._serve, args=(conn, owner), name=f"fakeff-{owner}",
                             daemon=True).start()

    def _serve(self, conn: socket.socket, owner: int) -> None:
        buf = bytearray()
        try:
            while True:
                data = conn.recv(65536)
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    line, _, rest = bytes(buf).partition(b"\n")
                    buf[:] = rest
                    reply = self._handle(json.loads(line), owner, conn, buf)
                    if reply is None:  # the client died during a blocked call
                        return
                    conn.sendall(json.dumps(reply).encode() + b"\n")
        except (OSError, ValueError):
            pass
        finally:
            with self.changed:
                self.dev.flush(owner)  # the kernel erases a closed file's effects
                self.closed_connections += 1
                self.changed.notify_all()
            conn.close()

    @staticmethod
    def _peer_closed(conn: socket.socket) -> bool:
        # POLLHUP/POLLRDHUP: the other end is closed, even with requests still unread before it
        poller = select.poll()
        poller.register(conn, select.POLLIN | getattr(select, "POLLRDHUP", 0x2000))
        return any(ev & (select.POLLHUP | select.POLLERR | getattr(select, "POLLRDHUP", 0x2000))
                   for _, ev in poller.poll(0))

    def _handle(self, req: dict, owner: int, conn: socket.socket, buf: bytearray) -> dict | None:
        rid, op = req.get("id"), req.get("op")
        while not self._gate.wait(0.01):  # a stalled device: the call blocks
            if self._stopping:
                break
            if self._peer_closed(conn):  # the process died inside the call: its file is released
                return None
        try:
            with self.changed:
                if op == "absinfo":
                    a = self.dev.absinfo(int(req["axis"]))
                    result: Any = [a.value, a.min, a.max, a.fuzz, a.flat, a.resolution]
                elif op == "write":
                    self.dev.write(int(req["type"]), int(req["code"]), int(req["value"]), owner=owner)
                    result = None
                elif op == "upload":
                    result = self.dev.upload_effect(_WireEffect(req), owner=owner)
                elif op == "erase":
                    self.dev.erase_effect(int(req["ff_id"]), owner=owner)
                    result = None
                else:
                    raise OSError(22, f"unknown request {op!r}")
                self.changed.notify_all()
        except OSError as exc:
            return {"id": rid, "errno": exc.errno, "error": exc.strerror or str(exc)}
        if op == "upload" and self._hold_next and int(req["level"]) != 0:
            self._hold_next = False
            self._gate.clear()
            self.held.set()
            while not self._gate.wait(0.001):
                if self._peer_closed(conn):
                    return None
                if buf or select.select([conn], [], [], 0)[0]:
                    self.request_while_held.set()
        return {"id": rid, "result": result}


@dataclass
class _WireReplay:
    length: int


@dataclass
class _WireConstant:
    level: int


@dataclass
class _WireU:
    ff_constant_effect: _WireConstant


class _WireEffect:
    """An uploaded effect as received by the server (same attribute paths as ``evdev.ff.Effect``)."""

    def __init__(self, req: dict) -> None:
        self.type = int(req["type"])
        self.id = int(req["effect_id"])
        self.direction = int(req["direction"])
        self.ff_replay = _WireReplay(int(req["length"]))
        self.u = _WireU(_WireConstant(int(req["level"])))


class RemoteFFDevice:
    """The adapter side of :class:`FakeFFServer`: ``EvdevLike`` over a Unix socket.

    Each call is a synchronous request, like the ioctl it stands for. Calls are re-entrant from a
    signal handler that interrupted one (replies carry the request id and are matched to it).
    """

    def __init__(self, path: str, timeout: float = 10.0) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.sock.connect(self.path)
                break
            except OSError as exc:
                if time.monotonic() > deadline:
                    from ..errors import InputError
                    raise InputError(f"fake wheel socket {self.path!r}: {exc}") from None
                time.sleep(0.01)
        self.sock.settimeout(0.05)  # recv re-checks the stash of replies read by a nested call
        self._next = 0
        self._buf = bytearray()
        self._replies: dict[int, dict] = {}

    def _call(self, op: str, **kw: Any) -> Any:
        self._next += 1
        rid = self._next
        self.sock.sendall(json.dumps({"id": rid, "op": op, **kw}).encode() + b"\n")
        while rid not in self._replies:
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            if not data:
                raise OSError(19, "No such device (fake wheel server closed)")
            self._buf += data
            while b"\n" in self._buf:
                line, _, rest = bytes(self._buf).partition(b"\n")
                self._buf[:] = rest
                rep = json.loads(line)
                self._replies[int(rep["id"])] = rep
        rep = self._replies.pop(rid)
        if "errno" in rep:
            raise OSError(rep["errno"], rep["error"])
        return rep["result"]

    def absinfo(self, axis_num: int) -> AbsInfo:
        return AbsInfo(*self._call("absinfo", axis=int(axis_num)))

    def write(self, etype: int, code: int, value: int) -> None:
        self._call("write", type=int(etype), code=int(code), value=int(value))

    def upload_effect(self, effect: Any) -> int:
        return int(self._call("upload", type=int(effect.type), effect_id=int(effect.id),
                              direction=int(effect.direction), length=int(effect.ff_replay.length),
                              level=int(effect.u.ff_constant_effect.level)))

    def erase_effect(self, ff_id: int) -> None:
        self._call("erase", ff_id=int(ff_id))

    def close(self) -> None:
        """Close the socket (the 'event file'): the server erases this client's effects."""
        self.sock.close()
