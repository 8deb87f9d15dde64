"""A fake force-feedback device at the evdev boundary, for tests and dry runs without a wheel.

:class:`FakeFFDevice` behaves like the kernel's FF core as seen through
``evdev.InputDevice``: an effect table of ``max_effects`` slots, ``upload_effect``
with id -1 allocates a slot and returns its id, with an existing id updates that
effect in place; ``write(EV_FF, id, 1)`` starts playback, which stops by itself
after the effect's replay length (so an effect that is not refreshed expires);
``write(EV_FF, FF_AUTOCENTER, v)`` sets the autocentre; ``erase_effect`` frees the
slot. ``force(now)`` is the constant-force level acting on the wheel at ``now``.
Every call can be appended to a log file (one line each, flushed) so that a
test can check what a killed process did last.
"""

from __future__ import annotations

import math
import time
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

    def __init__(self, axis_min: int = 0, axis_max: int = 65535, max_effects: int = 16,
                 clock: Callable[[], float] = time.monotonic, log_path: str | None = None) -> None:
        self.axis = AbsInfo((axis_min + axis_max) // 2, axis_min, axis_max)
        self.max_effects = max_effects
        self.clock = clock
        self.effects: dict[int, dict[str, Any]] = {}
        self.autocenter: int | None = None
        self.gain: int | None = None
        self.calls: list[tuple] = []
        self.closed = False
        self._log = open(log_path, "a", buffering=1) if log_path else None

    def _record(self, *call: Any) -> None:
        self.calls.append(call)
        if self._log:
            self._log.write(" ".join(str(c) for c in call) + "\n")
            self._log.flush()

    def absinfo(self, axis_num: int) -> AbsInfo:
        return self.axis

    def write(self, etype: int, code: int, value: int) -> None:
        if self.closed:
            raise OSError(19, "No such device")
        if etype != EV_FF:
            raise OSError(22, "Invalid argument")
        if code == FF_AUTOCENTER:
            self.autocenter = value
            self._record("autocenter", value)
        elif code == FF_GAIN:
            self.gain = value
            self._record("gain", value)
        elif code in self.effects:
            e = self.effects[code]
            e["playing_since"] = self.clock() if value else None
            self._record("play" if value else "stop", code)
        else:
            raise OSError(22, f"Invalid argument: effect {code}")

    def upload_effect(self, effect: Any) -> int:
        if self.closed:
            raise OSError(19, "No such device")
        if effect.type != FF_CONSTANT:
            raise OSError(22, "Invalid argument: not FF_CONSTANT")
        level = int(effect.u.ff_constant_effect.level)
        length = int(effect.ff_replay.length)
        eid = int(effect.id)
        if eid == -1:
            free = [i for i in range(self.max_effects) if i not in self.effects]
            if not free:
                raise OSError(28, "No space left on device")
            eid = free[0]
            self.effects[eid] = {"level": level, "length": length, "playing_since": None}
        elif eid not in self.effects:
            raise OSError(22, f"Invalid argument: effect {eid}")
        else:
            self.effects[eid].update(level=level, length=length)
        self._record("upload", eid, level, length)
        return eid

    def erase_effect(self, ff_id: int) -> None:
        if ff_id not in self.effects:
            raise OSError(22, f"Invalid argument: effect {ff_id}")
        del self.effects[ff_id]
        self._record("erase", ff_id)

    def close(self) -> None:
        # the kernel erases the effects of a closed file
        self.effects.clear()
        self.closed = True
        self._record("close")
        if self._log:
            self._log.close()
            self._log = None

    def force(self, now: float | None = None) -> int:
        """Sum of the levels of the effects playing at ``now`` (0 when expired or stopped)."""
        now = self.clock() if now is None else now
        total = 0
        for e in self.effects.values():
            since = e["playing_since"]
            if since is not None and (e["length"] == 0 or now - since < e["length"] / 1000.0):
                total += e["level"]
        return total

    def turn_to(self, fraction: float) -> None:
        """Set the axis to ``fraction`` of its range (-1 .. 1 around the centre)."""
        lo, hi = self.axis.min, self.axis.max
        self.axis.value = int(round(0.5 * (lo + hi) + 0.5 * fraction * (hi - lo)))
        if not math.isfinite(fraction):
            raise ValueError("fraction not finite")
