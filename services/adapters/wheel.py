"""Force-feedback wheel adapter (Linux evdev): wheel angle in, constant-force torque out.

The adapter talks to the device through the small subset of
``evdev.InputDevice`` it needs (the *evdev boundary*, :class:`EvdevLike`):
``absinfo(code)``, ``write(type, code, value)``, ``upload_effect(effect)``,
``erase_effect(id)``, ``close()``. A real wheel is opened with
:func:`open_evdev` (python-evdev, optional extra ``ecopilot[wheel]``); tests
pass an equivalent fake.

What it does with the device:

* turns autocentre off (``EV_FF/FF_AUTOCENTER = 0``) and sets the FF gain to full scale,
  so that the only torque on the wheel is the one ecopilot commands;
* uploads one ``FF_CONSTANT`` effect and, for every new torque, re-uploads it *under the
  same id* (no effect leak, no gap); at most ``max_update_hz`` uploads per second
  (wheels take ~500 Hz), a zero torque is always sent at once;
* a short replay length as a dead man's switch: the effect is uploaded with a replay length of
  ``replay_length`` (default 100 ms, at most 200 ms) and the control loop re-uploads and
  re-plays it at least every ``keepalive`` seconds (default 20 ms) through :meth:`WheelSource.write`.
  When the loop stalls (SIGSTOP, a blocking call, a deadlock) nothing refreshes the effect and
  the device stops it by itself at most ``replay_length`` after the last refresh it received.
  After such an expiry the torque restarts from zero at ``resume_slew`` (no step at the wheel);
* calibration: N m -> device level ``level = round(32767 * sign * T / full_scale_torque)``,
  clipped to ``device_hard_cap`` [N m] and to the int16 range; raw axis -> rad with the
  lock-to-lock range and the sign of the angle;
* zero torque on exit, signal or crash: :meth:`WheelSource.close` uploads a zero level,
  stops and erases the effect; :func:`install_exit_guards` calls it from ``atexit`` and calls
  :meth:`WheelSource.emergency_close` from SIGTERM/SIGINT/SIGHUP/SIGQUIT handlers. The signal
  path takes no lock (the interrupted code may hold it: a signal landing inside ``write()``
  would otherwise deadlock the main thread in its own handler). SIGKILL cannot be caught: the
  kernel erases the effects of a closed event file (process death closes it), which stops them.
"""

from __future__ import annotations

import atexit
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

from ..errors import InputError
from .contract import InputFrame, OutputFrame

log = logging.getLogger(__name__)

# Linux input event codes (linux/input-event-codes.h), so the module works without evdev.
EV_FF = 0x15
FF_CONSTANT = 0x52
FF_GAIN = 0x60
FF_AUTOCENTER = 0x61
ABS_X = 0x00
#: Longest replay length the kernel accepts [ms] (~65 s); the adapter uses a short one.
MAX_LENGTH_MS = 0xFFFF
#: Upper bound of ``WheelCalibration.replay_length`` [s]: how long a stalled adapter's last torque
#: may keep playing.
MAX_REPLAY_LENGTH = 0.2
#: Effect direction for a wheel: 0x4000 (the "left" direction of the Linux FF API).
WHEEL_DIRECTION = 0x4000
LEVEL_MAX = 32767


class EvdevLike(Protocol):
    """The part of ``evdev.InputDevice`` the wheel adapter uses."""

    def absinfo(self, axis_num: int) -> Any: ...  # .value, .min, .max

    def write(self, etype: int, code: int, value: int) -> None: ...

    def upload_effect(self, effect: Any) -> int: ...

    def erase_effect(self, ff_id: int) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class WheelCalibration:
    """Device calibration (SI, left positive).

    Attributes
    ----------
    full_scale_torque : float
        Torque at level 32767 [N m] (e.g. ~2.3 N m for a Logitech G29; measure it on the rig).
    torque_sign : int
        +1 if a positive level turns the wheel to the left, else -1.
    device_hard_cap : float
        Torque never exceeded at the device, whatever the supervisor asks [N m].
    lock_to_lock : float
        Wheel angle range over the whole axis [rad] (900 deg = 15.708 rad).
    angle_sign : int
        +1 if the axis value grows when turning left, else -1.
    axis : int
        Absolute axis code of the wheel angle (ABS_X = 0).
    max_update_hz : float
        Largest effect upload rate [Hz].
    keepalive : float
        Longest time between two uploads/plays of the effect by the control loop [s]
        (< ``replay_length``).
    rate_filter_time : float
        Time constant of the low-pass filter on the differentiated angle [s].
    replay_length : float
        Replay length of the effect [s], in (0, 0.2]: a torque not refreshed by the loop stops
        at the device at most this long after the last refresh.
    resume_slew : float
        After the effect expired (loop stalled), the torque magnitude restarts from zero and
        grows at most this fast [N m/s].
    """

    full_scale_torque: float = 2.5
    torque_sign: int = 1
    device_hard_cap: float = 2.5
    lock_to_lock: float = 900.0 * math.pi / 180.0
    angle_sign: int = 1
    axis: int = ABS_X
    max_update_hz: float = 500.0
    keepalive: float = 0.02
    rate_filter_time: float = 0.01
    replay_length: float = 0.1
    resume_slew: float = 60.0

    def __post_init__(self) -> None:
        for name in ("full_scale_torque", "device_hard_cap", "lock_to_lock", "max_update_hz", "keepalive",
                     "rate_filter_time", "replay_length", "resume_slew"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise InputError(f"wheel.{name} must be a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("torque_sign", "angle_sign"):
            if getattr(self, name) not in (1, -1):
                raise InputError(f"wheel.{name} must be 1 or -1, got {getattr(self, name)!r}")
        if self.replay_length > MAX_REPLAY_LENGTH:
            raise InputError(f"wheel.replay_length must be <= {MAX_REPLAY_LENGTH:g} s, got {self.replay_length!r}")
        if self.keepalive >= self.replay_length:
            raise InputError(f"wheel.keepalive must be < wheel.replay_length ({self.replay_length:g} s), "
                             f"got {self.keepalive!r}")
        if 1.0 / self.max_update_hz >= self.keepalive:
            raise InputError(f"wheel.max_update_hz must allow one upload per keepalive ({self.keepalive:g} s), "
                             f"got {self.max_update_hz!r}")

    @property
    def replay_length_ms(self) -> int:
        """Replay length of the uploaded effect [ms] (at least 1)."""
        return max(1, int(round(self.replay_length * 1000.0)))

    @classmethod
    def from_mapping(cls, data: dict, where: str = "wheel") -> "WheelCalibration":
        """Build from a profile table; unknown keys rejected by name."""
        import dataclasses
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(data) - names - {"device"})
        if bad:
            raise InputError(f"unknown {where} key(s) {', '.join(map(repr, bad))}; known: {', '.join(sorted(names))}")
        return cls(**{k: v for k, v in data.items() if k != "device"})

    def level(self, torque: float) -> int:
        """Device level (int16) for a torque [N m]; NaN -> 0, always within the hard cap."""
        if not math.isfinite(torque):
            return 0
        t = max(-self.device_hard_cap, min(self.device_hard_cap, torque))
        lvl = round(LEVEL_MAX * self.torque_sign * t / self.full_scale_torque)
        return int(max(-LEVEL_MAX, min(LEVEL_MAX, lvl)))

    def torque(self, level: int) -> float:
        """Torque [N m] of a device level (inverse of :meth:`level`)."""
        return self.torque_sign * level * self.full_scale_torque / LEVEL_MAX

    def angle(self, raw: int, lo: int, hi: int) -> float:
        """Wheel angle [rad], left positive, of an axis value in [lo, hi]."""
        if hi <= lo:
            raise InputError(f"wheel axis range [{lo}, {hi}] is empty")
        centre = 0.5 * (lo + hi)
        return self.angle_sign * (raw - centre) / (hi - lo) * self.lock_to_lock


@dataclass
class _Replay:
    length: int
    delay: int = 0


@dataclass
class _Constant:
    level: int
    ff_envelope: Any = None


@dataclass
class _U:
    ff_constant_effect: _Constant


@dataclass
class _Effect:
    """Same attribute paths as ``evdev.ff.Effect`` for a constant effect (used without evdev)."""

    type: int
    id: int
    direction: int
    ff_trigger: Any
    ff_replay: _Replay
    u: _U


_FF: list[Any] = []


def _evdev_ff() -> Any:
    """``evdev.ff`` or None, looked up once (a failed import costs a path search at every call)."""
    if not _FF:
        try:
            from evdev import ff
        except ImportError:
            ff = None
        _FF.append(ff)
    return _FF[0]


def make_constant_effect(effect_id: int, level: int, length_ms: int = 100,
                         direction: int = WHEEL_DIRECTION) -> Any:
    """An ``FF_CONSTANT`` effect (``evdev.ff.Effect`` when python-evdev is installed).

    ``length_ms`` is the replay length [ms] (1 .. 0xFFFF); ``level`` the int16 force level.
    """
    length_ms = int(max(1, min(MAX_LENGTH_MS, length_ms)))
    ff = _evdev_ff()
    if ff is None:
        return _Effect(FF_CONSTANT, effect_id, direction, None, _Replay(length_ms), _U(_Constant(level)))
    return ff.Effect(
        FF_CONSTANT, effect_id, direction, ff.Trigger(0, 0), ff.Replay(length_ms, 0),
        ff.EffectType(ff_constant_effect=ff.Constant(level, ff.Envelope(0, 0, 0, 0))),
    )


def open_evdev(path: str) -> EvdevLike:
    """Open a real wheel (``/dev/input/eventN``) with python-evdev; InputError when unavailable."""
    try:
        import evdev
    except ImportError:
        raise InputError("wheel.device needs python-evdev: pip install 'ecopilot[wheel]'") from None
    try:
        dev = evdev.InputDevice(path)
    except OSError as exc:
        raise InputError(f"wheel.device {path!r} cannot be opened: {exc}") from None
    caps = dev.capabilities()
    if EV_FF not in caps or FF_CONSTANT not in caps.get(EV_FF, []):
        dev.close()
        raise InputError(f"wheel.device {path!r} has no constant force feedback (FF_CONSTANT)")
    return dev


class WheelSource:
    """A force-feedback wheel; implements :class:`~services.adapters.contract.Source`.

    Parameters
    ----------
    device : EvdevLike
        The opened device (real evdev device or an equivalent fake).
    calibration : WheelCalibration
        Torque and angle calibration.
    clock : callable
        Monotonic clock [s] (``time.monotonic``).
    """

    name = "wheel"
    has_vehicle = False
    has_road = False

    def __init__(self, device: EvdevLike, calibration: WheelCalibration | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.dev = device
        self.cal = calibration if calibration is not None else WheelCalibration()
        self.clock = clock
        self.effect_id = -1
        self._level: int | None = None
        self._last_upload = -math.inf
        self._last_angle: float | None = None
        self._last_t: float | None = None
        self._rate = 0.0
        self._seq = 0
        self._lock = threading.Lock()
        self._open = False
        self._resume_t: float | None = None
        self.uploads = 0
        self.expiries = 0

    def open(self) -> None:
        """Autocentre off, full gain, upload the (zero) constant effect and play it."""
        info = self.dev.absinfo(self.cal.axis)
        self._range = (int(info.min), int(info.max))
        if self._range[1] <= self._range[0]:
            raise InputError(f"wheel axis {self.cal.axis} range [{info.min}, {info.max}] is empty")
        self.dev.write(EV_FF, FF_AUTOCENTER, 0)
        self.dev.write(EV_FF, FF_GAIN, 0xFFFF)
        self._open = True
        self._upload(0, self.clock())

    def _expired(self, now: float) -> bool:
        """Whether a non-zero effect may have run out at the device by ``now`` (then arm the ramp)."""
        since = now - self._last_upload
        if not self._level or since < self.cal.replay_length:
            return False
        self.expiries += 1
        self._level = 0  # what the device plays now
        self._resume_t = now
        log.warning("wheel: no refresh for %.0f ms, the effect expired at the device; "
                    "torque restarts from zero at %g N m/s", since * 1e3, self.cal.resume_slew)
        return True

    def _upload(self, level: int, now: float) -> None:
        ms = self.cal.replay_length_ms
        eff = make_constant_effect(self.effect_id, level, ms)
        # the clock read right before the ioctl: a stall since the decision (``now``) may have let
        # the effect run out; the level then waits for the ramp instead of stepping back
        t = self.clock()
        if level and self._expired(t):
            level = 0
            eff = make_constant_effect(self.effect_id, 0, ms)
        new_id = self.dev.upload_effect(eff)
        if self.effect_id < 0:
            self.effect_id = int(new_id)
        if level and self.clock() - t >= 0.5 * self.cal.replay_length:
            # stalled inside the upload: do not restart a level that may have run out meanwhile
            self.dev.upload_effect(make_constant_effect(self.effect_id, 0, ms))
            level = 0
            self.expiries += 1
            self._resume_t = self.clock()
        self.dev.write(EV_FF, self.effect_id, 1)  # (re)play: restarts the replay length
        self._level = level
        self._last_upload = t  # the device applied it at t or later: expiry no earlier than t + length
        self.uploads += 1

    def read(self, timeout: float = 0.0) -> InputFrame | None:
        """Current wheel angle [rad] and rate [rad/s]; the driver torque is not measured (0)."""
        now = self.clock()
        raw = self.dev.absinfo(self.cal.axis).value
        ang = self.cal.angle(int(raw), *self._range)
        if self._last_angle is not None and self._last_t is not None and now > self._last_t:
            dt = now - self._last_t
            a = dt / (self.cal.rate_filter_time + dt)
            self._rate += a * ((ang - self._last_angle) / dt - self._rate)
        self._last_angle, self._last_t = ang, now
        self._seq += 1
        return InputFrame(t=now, angle=ang, rate=self._rate, seq=self._seq)

    def write(self, out: OutputFrame) -> None:
        """Apply a bounded torque [N m]: re-upload under the same id when it changed or is due.

        Called by the control loop every step; this is what refreshes the effect (at least every
        ``keepalive`` s). If the previous refresh is older than ``replay_length`` the device has
        stopped the effect (the loop stalled): the torque then restarts from zero, its magnitude
        limited to ``resume_slew * (t - t_resume)`` until it reaches the hard cap.
        """
        with self._lock:
            if not self._open:
                return
            now = self.clock()
            self._expired(now)
            since = now - self._last_upload
            torque = out.torque
            if self._resume_t is not None:
                lim = self.cal.resume_slew * (now - self._resume_t)
                if lim >= self.cal.device_hard_cap:
                    self._resume_t = None
                elif math.isfinite(torque):
                    torque = max(-lim, min(lim, torque))
            level = self.cal.level(torque)
            due = since >= self.cal.keepalive
            fast_enough = since >= 1.0 / self.cal.max_update_hz
            if due or (level != self._level and (fast_enough or level == 0)):
                self._upload(level, now)

    def tick(self) -> None:
        """Refresh the effect when no torque is written (the loop calls :meth:`write` instead)."""
        with self._lock:
            if self._open and self.clock() - self._last_upload >= self.cal.keepalive:
                self._upload(self._level or 0, self.clock())

    def zero(self) -> None:
        """Zero torque now (a single upload under the existing id, no new id allocated)."""
        if self._open:
            self._zero()

    def _zero(self) -> None:
        if self.effect_id >= 0:
            try:
                self.dev.upload_effect(make_constant_effect(self.effect_id, 0, self.cal.replay_length_ms))
                self._level = 0
            except Exception as exc:  # the device may be gone; nothing else to do
                log.error("wheel: zeroing the torque failed: %s", exc)

    def _shutdown(self) -> None:
        # no lock here: called with it (close) or from a signal handler (emergency_close)
        if not self._open:
            return
        self._open = False  # first: a write() racing on another thread uploads nothing more
        self._zero()
        try:
            if self.effect_id >= 0:
                self.dev.write(EV_FF, self.effect_id, 0)
                self.dev.erase_effect(self.effect_id)
        except Exception as exc:
            log.error("wheel: stopping the effect failed: %s", exc)
        finally:
            try:
                self.dev.close()
            except Exception:
                pass

    def close(self) -> None:
        """Zero the torque, stop and erase the effect, close the device (idempotent).

        Waits at most 1 s for a ``write()`` in progress on another thread, then proceeds anyway.
        """
        got = self._lock.acquire(timeout=1.0)
        try:
            self._shutdown()
        finally:
            if got:
                self._lock.release()

    def emergency_close(self) -> None:
        """:meth:`close` without taking the lock: for signal handlers.

        A handler runs in the main thread between two bytecodes of whatever it interrupted,
        possibly :meth:`write` holding the lock; waiting for the lock there would never return.
        The interrupted upload has completed or not at the ioctl level; the zero upload, stop and
        erase that follow win either way (and the process exits right after, closing the device).
        """
        self._shutdown()


_GUARDED: list[Any] = []
#: Longest a signal handler spends zeroing the wheel before it exits anyway [s].
EXIT_GUARD_TIMEOUT_S = 0.5


def install_exit_guards(source: Any, signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT,
                                                                 signal.SIGHUP, signal.SIGQUIT)) -> None:
    """Zero the torque of ``source`` at interpreter exit and on the given signals.

    The signal handler calls ``emergency_close()`` (zero torque, effect stopped and erased,
    device closed; no lock taken, so it cannot wait on the code it interrupted) and then exits
    with status ``128 + signum``; when a device call blocks, SIGALRM ends the process after
    :data:`EXIT_GUARD_TIMEOUT_S`. An uncaught exception reaches ``atexit``. Must be called from the main thread.
    """
    _GUARDED.append(source)
    atexit.register(source.close)

    def handler(signum, frame):  # noqa: ARG001
        import os

        # a device call that blocks (hung USB device) must not keep the process: the kernel ends
        # it (SIGALRM, default action; no lock, no GIL needed) after EXIT_GUARD_TIMEOUT_S. The
        # closed event file erases the effect; the short replay length has stopped it already.
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.setitimer(signal.ITIMER_REAL, EXIT_GUARD_TIMEOUT_S)
        for s in list(_GUARDED):
            try:
                getattr(s, "emergency_close", s.close)()
            except Exception:
                pass
        os._exit(128 + signum)

    for sig in signals:
        signal.signal(sig, handler)
