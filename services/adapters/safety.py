"""Safety supervisor: the last stage before the wheel (pure core, no zenoh).

Every torque an adapter sends to a wheel or a simulator passes through
:class:`SafetySupervisor`. It takes timestamped input samples (assistance
command, driver input, vehicle lateral acceleration, emergency-stop commands)
and, at each control step, returns the bounded torque to apply and the list of
interventions (:class:`SafetyEvent`) that happened since the previous step.

Guarantees (whatever the inputs: NaN, inf, huge, stale, reordered, duplicated):

* ``|torque| <= effective_cap`` where the effective cap is
  ``min(torque_cap, device_hard_cap, max_lateral_accel / accel_per_torque)``;
* ``|torque[k] - torque[k-1]| <= slew_rate * (now[k] - now[k-1])``; a clock that
  does not advance (or is not finite) freezes the torque;
* a magnitude *increase* is bounded by ``rise_rate * min(dt, RISE_DT_PERIODS * period)``:
  a stalled loop never turns the stall into a torque step (a decrease toward zero may use
  the whole elapsed time, so fades keep their deadline);
* an engagement from zero ramps in at ``ramp_rate`` (the ISO 11270 rise rate): the first
  one, and after any cut that brought the torque to zero (watchdog, override, ISO monitor);
  after a restart of the assistance or of the simulator (sequence number dropping back,
  liveliness token back) and after an e-stop release the torque first goes to zero and then
  ramps in, each with a ``SafetyEvent`` saying so; a short cut that did not reach zero
  resumes at the rise rate up to where the ramp was;
* the assistance silent for more than ``assist_timeout`` (default 20 ms) fades
  the torque linearly to zero in at most ``fade_time`` (default 60 ms, so zero
  at the latest 80 ms after the last command);
* the driver/simulator input silent for more than ``input_timeout`` (or never
  received) brings the torque to zero at the full slew rate;
* the driver pushing against the assistance by more than ``override_torque``
  for ``override_time`` fades the assistance out until the driver lets go;
* an emergency stop is latched until :meth:`SafetySupervisor.clear_emergency_stop`;
* ISO 11270: the torque the assistance may apply is bounded so that the
  lateral acceleration it induces (``accel_per_torque * torque``, a steady-state
  gain from torque to a_y) stays within ``max_lateral_accel`` (3 m/s^2) and the
  rate at which it raises it within ``max_lateral_jerk`` (5 m/s^3). A monitor checks
  the model against the vehicle: the gain from column torque (driver's plus
  assistance's) to the measured a_y is estimated online (:meth:`SafetySupervisor.measured_gain`,
  least squares over ``GAIN_WINDOW_S``), and the acceleration (gain x torque) and jerk
  (gain x torque rate) the assistance induces through it are held to the limits; the
  assistance fades out while one is exceeded. The driver's own cornering is not the assistance's: a bend at 4 m/s^2
  with 0.5 N m of help is within the standard.

Time is the supervisor's own clock in seconds (the adapter's
``time.monotonic()``); sample stamps are on the same clock (the adapter stamps
on receipt). A stamp is "in the future" when it leads the clock *read at
receipt* (the ``clock`` argument) by more than ``max_future``; without a
clock, the time of the last step stands in for it (simulated-time callers that
stamp at step boundaries). Torques in N m, left positive.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from ..errors import InputError

#: Event kinds: names of ``ecopilot.v1.SafetyEvent.Kind`` (the ISO 11270 monitors are
#: ``LATERAL_ACCELERATION`` and ``LATERAL_JERK``).
EVENT_KINDS = (
    "TORQUE_LIMIT", "RATE_LIMIT", "DRIVER_OVERRIDE", "STALE_INPUT", "NON_FINITE_INPUT",
    "BAD_MESSAGE", "SERVICE_RESTART", "EMERGENCY_STOP", "RESUMED",
    "LATERAL_ACCELERATION", "LATERAL_JERK",
)

#: A sequence number this far below the last one (or back at 1) is a restarted sender, not a
#: reordered sample: the stream is re-synchronised and the event recorded.
REORDER_WINDOW = 16

#: A magnitude increase uses at most this many nominal periods of elapsed time (stall guard).
RISE_DT_PERIODS = 2.0

#: Steady-state a_y per N m [m/s^2 / N m] used for the ramp-in rate when ``accel_per_torque``
#: is 0 (the LS2N vehicle hands off, :func:`accel_per_torque_from_vehicle`; conservative).
RAMP_GAIN_FALLBACK = 0.79

#: Supervisor modes, in decreasing priority.
MODES = ("estop", "input_stale", "assist_stale", "override", "lateral", "active")


@dataclass(frozen=True)
class SafetyEvent:
    """One intervention of the supervisor.

    Attributes
    ----------
    t : float
        Supervisor time of the event [s].
    kind : str
        One of :data:`EVENT_KINDS`.
    reason : str
        One line for the operator and the recording.
    value, limit : float
        The value that triggered the event and the limit it was compared with
        (unit by kind: N m, N m/s, s, m/s^2, m/s^3); NaN when not applicable.
    source : str
        The input stream concerned (``"assist"``, ``"driver"``, ``"vehicle"``,
        ``"command"``) or ``""``.
    """

    t: float
    kind: str
    reason: str
    value: float = math.nan
    limit: float = math.nan
    source: str = ""


@dataclass(frozen=True)
class SafetyOutput:
    """Result of one :meth:`SafetySupervisor.step`.

    Attributes
    ----------
    torque : float
        Torque to apply [N m], bounded.
    requested : float
        Assistance torque requested (last fresh command, 0 when none) [N m].
    magnitude_limited, rate_limited : bool
        Whether the cap / the rate limit clipped the torque this step.
    cut : bool
        True when the supervisor is fading or holding the assistance at zero.
    mode : str
        One of :data:`MODES`.
    events : list of SafetyEvent
        Interventions since the previous step (including input rejections).
    """

    torque: float
    requested: float
    magnitude_limited: bool
    rate_limited: bool
    cut: bool
    mode: str
    events: list[SafetyEvent] = field(default_factory=list)


def _num(name: str, value: Any, *, positive: bool = True, allow_zero: bool = False) -> float:
    if isinstance(value, bool):
        raise InputError(f"safety.{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"safety.{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"safety.{name} must be finite, got {value!r}")
    if positive and (v < 0.0 or (v == 0.0 and not allow_zero)):
        raise InputError(f"safety.{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety supervisor (SI units).

    Attributes
    ----------
    torque_cap : float
        Largest assistance torque magnitude [N m] (default 3).
    device_hard_cap : float
        The device's own hard cap [N m]; ``torque_cap`` may not exceed it.
    slew_rate : float
        Largest torque rate [N m/s]; must allow the fade (``slew_rate * fade_time >= torque_cap``).
    assist_timeout : float
        Assistance silent for longer than this starts the fade [s] (default 0.020).
    fade_time : float
        Time to fade from ``torque_cap`` to zero [s] (default 0.060).
    input_timeout : float
        Driver/simulator input silent for longer than this: zero torque [s] (default 0.050).
    override_torque : float
        Driver torque against the assistance that counts as an override [N m].
    override_time : float
        How long the driver must push against it before the fade-out [s].
    release_torque : float
        Driver torque below which an override ends [N m].
    release_time : float
        How long the driver must stay below ``release_torque`` before re-engaging [s].
    max_lateral_accel : float
        ISO 11270 induced lateral acceleration limit [m/s^2] (default 3).
    max_lateral_jerk : float
        ISO 11270 lateral jerk limit [m/s^3] (default 5).
    accel_per_torque : float
        Steady-state lateral acceleration per N m of column torque [m/s^2 / N m]
        used to bound the induced acceleration and jerk; 0 disables the model bound
        (see :func:`accel_per_torque_from_vehicle`).
    jerk_filter_time : float
        Time constant of the low-pass filter on the induced lateral acceleration estimate
        before it is differentiated into the induced jerk [s].
    lateral_hold_time : float
        After a measured ISO limit exceedance, how long the measurements must stay
        within the limits before the assistance re-engages [s].
    max_future : float
        Largest tolerated lead of a sample stamp over the supervisor clock [s].
    rearm_rate : float
        Ramp-in rate after an engagement [N m/s]; 0 (default) is the ISO 11270 rise rate
        ``max_lateral_jerk / accel_per_torque`` (with :data:`RAMP_GAIN_FALLBACK` when
        ``accel_per_torque`` is 0), see :attr:`ramp_rate`.
    """

    torque_cap: float = 3.0
    device_hard_cap: float = 10.0
    slew_rate: float = 60.0
    assist_timeout: float = 0.020
    fade_time: float = 0.060
    input_timeout: float = 0.050
    override_torque: float = 3.0
    override_time: float = 0.20
    release_torque: float = 1.0
    release_time: float = 0.50
    max_lateral_accel: float = 3.0
    max_lateral_jerk: float = 5.0
    accel_per_torque: float = 0.0
    jerk_filter_time: float = 0.05
    lateral_hold_time: float = 0.50
    max_future: float = 0.005
    rearm_rate: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            zero_ok = f.name in ("accel_per_torque", "max_future", "release_torque", "rearm_rate")
            object.__setattr__(self, f.name, _num(f.name, getattr(self, f.name), allow_zero=zero_ok))
        if self.torque_cap > self.device_hard_cap:
            raise InputError(
                f"safety.torque_cap = {self.torque_cap} N m exceeds safety.device_hard_cap = "
                f"{self.device_hard_cap} N m"
            )
        if self.slew_rate * self.fade_time < self.torque_cap * (1.0 - 1e-12):
            raise InputError(
                f"safety.slew_rate = {self.slew_rate} N m/s cannot fade safety.torque_cap = "
                f"{self.torque_cap} N m within safety.fade_time = {self.fade_time} s "
                f"(needs >= {self.torque_cap / self.fade_time:g} N m/s)"
            )
        if self.release_torque > self.override_torque:
            raise InputError(
                f"safety.release_torque = {self.release_torque} N m exceeds "
                f"safety.override_torque = {self.override_torque} N m"
            )

    @property
    def effective_cap(self) -> float:
        """Largest torque magnitude the supervisor ever outputs [N m]."""
        cap = min(self.torque_cap, self.device_hard_cap)
        if self.accel_per_torque > 0.0:
            cap = min(cap, self.max_lateral_accel / self.accel_per_torque)
        return cap

    @property
    def rise_rate(self) -> float:
        """Largest rate of a torque magnitude increase [N m/s] (slew and ISO jerk bound)."""
        rate = self.slew_rate
        if self.accel_per_torque > 0.0:
            rate = min(rate, self.max_lateral_jerk / self.accel_per_torque)
        return rate

    @property
    def ramp_rate(self) -> float:
        """Rate of the ramp-in after an engagement [N m/s] (<= :attr:`rise_rate`).

        ``rearm_rate`` when set, else the ISO 11270 rise rate: the torque rate that raises the
        induced lateral acceleration at ``max_lateral_jerk`` (5 m/s^3 / 0.79 = 6.3 N m/s for
        the LS2N vehicle: 3 N m in 0.47 s).
        """
        if self.rearm_rate > 0.0:
            rate = self.rearm_rate
        else:
            gain = self.accel_per_torque if self.accel_per_torque > 0.0 else RAMP_GAIN_FALLBACK
            rate = self.max_lateral_jerk / gain
        return min(rate, self.rise_rate)

    @property
    def fade_rate(self) -> float:
        """Rate of a fade-out [N m/s]: ``torque_cap / fade_time`` (<= slew_rate)."""
        return min(self.slew_rate, self.torque_cap / self.fade_time)

    def replace(self, **changes: Any) -> "SafetyConfig":
        """A copy with some fields changed (names checked)."""
        return SafetyConfig.from_mapping({**dataclasses.asdict(self), **changes})

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "safety") -> "SafetyConfig":
        """Build from a mapping (e.g. the ``[safety]`` table of a profile); unknown keys rejected."""
        if not isinstance(data, Mapping):
            raise InputError(f"{where} must be a table, got {data!r}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InputError(
                f"unknown {where} key(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(names))}"
            )
        return cls(**dict(data))


def accel_per_torque_from_vehicle(vp: Any = None, speed: float = 18.0) -> float:
    """Steady-state lateral acceleration per N m of column torque, hands off the wheel.

    Computed from the vehicle-road model (``services.vehicle.model``) without the
    road-relative states: ``a_y / T`` at equilibrium of (beta, r, delta, delta').
    It is the largest quasi-static gain (a driver holding the wheel lowers it),
    hence a conservative bound for the ISO 11270 induced-acceleration check.

    Parameters
    ----------
    vp : VehicleParams, optional
        Vehicle parameter set (default LS2N).
    speed : float
        Longitudinal speed [m/s].

    Returns
    -------
    float
        Gain [m/s^2 per N m] (absolute value).
    """
    import numpy as np

    from ..vehicle.model import vehicle_road_matrices
    from ..vehicle.params import LS2N

    m = vehicle_road_matrices(vp if vp is not None else LS2N, speed)
    idx = [0, 1, 4, 5]
    a = m.A[np.ix_(idx, idx)]
    x = -np.linalg.solve(a, m.B_t[idx])
    return float(abs(m.C_ay[idx] @ x))


#: Time constant of the online torque-to-a_y gain estimate of the ISO 11270 monitor [s].
GAIN_WINDOW_S = 1.0
#: Time constant of the low-pass filter applied alike to a_y and to the column torque before
#: the gain is estimated [s]: it spans the vehicle's lag from torque to a_y (0.1-0.3 s), so a
#: transient (a torque crossing zero while the car still turns) does not look like a large gain.
GAIN_FILTER_S = 0.3
#: RMS of the filtered column torque over the gain window below which the estimate is not
#: trusted [N m] (the model's gain stands in for it).
GAIN_MIN_TORQUE = 0.5
#: The measured gain is bounded at this multiple of the model's [-]: beyond it the monitor has
#: long acted (the induced acceleration at the cap is 3 x the model's) and a larger quotient is
#: the estimate's ill-conditioning, not the vehicle.
GAIN_MAX_RATIO = 4.0
#: The induced jerk estimate may exceed ``max_lateral_jerk`` by this share before the monitor
#: acts: the ramp and the rise rate are sized at the limit with the model's gain, so a gain
#: estimate within this share of the model's (its noise in real driving) would trip it; a gain
#: error beyond this share does.
JERK_MONITOR_TOLERANCE = 0.5


@dataclass
class _Stream:
    """Last accepted sample of one input stream."""

    t: float = -math.inf
    seq: int | None = None
    value: float = 0.0
    received: int = 0
    rejected: int = 0
    stale: bool = True
    reported: bool = False


class SafetySupervisor:
    """Bounds the assistance torque; see the module docstring for the guarantees.

    Typical use in an adapter loop::

        sup = SafetySupervisor(SafetyConfig())
        ...  # on receipt: sup.on_assist(cmd.torque, time.monotonic(), cmd.header.seq)
        out = sup.step(time.monotonic())
        device.set_torque(out.torque); publish(out.events)

    Parameters
    ----------
    config : SafetyConfig
        Limits.
    period : float
        Nominal step period [s] (the adapter's ``1 / rate``); a magnitude increase uses at
        most ``RISE_DT_PERIODS * period`` of elapsed time.
    clock : callable, optional
        The clock the stamps are taken on (``time.monotonic``), read at receipt for the
        future-stamp check; None: the last step time stands in for it.
    """

    def __init__(self, config: SafetyConfig | None = None, *, period: float = 0.001,
                 clock: Any = None) -> None:
        self.config = config if config is not None else SafetyConfig()
        self.period = _num("period", period)
        self._clock = clock
        self._now: float | None = None
        self._torque = 0.0
        self._assist = _Stream()
        self._driver = _Stream()
        self._vehicle = _Stream()
        self._vehicle_seen = False   # a_y received from the current vehicle incarnation
        self._estop = False
        self._estop_reason = ""
        self._override_since: float | None = None
        self._override = False
        self._release_since: float | None = None
        self._lateral = False
        self._lateral_ok_since: float | None = None
        # online gain estimate (exponentially weighted sums of a_y * T and T^2) and the
        # induced-acceleration filter of the jerk estimate
        self._gain_t: float | None = None
        self._sxy = 0.0
        self._sxx = 0.0
        self._af: float | None = None     # low-passed a_y and column torque (same filter)
        self._tf = 0.0
        self._t_ind: float | None = None  # low-passed assistance torque (its rate: the induced jerk)
        self._j_ind = 0.0
        self._mode = "input_stale"
        self._mag_limited = False
        self._rate_limited = False
        self._pending: list[SafetyEvent] = []
        self.counters: dict[str, int] = {k: 0 for k in EVENT_KINDS}
        # ramp-in envelope |torque| <= _ramp (None: no ramp); _ramp_hold: wait for zero first
        self._ramp: float | None = 0.0   # the first engagement ramps in from zero
        self._ramp_hold = False
        self._assist_down = False
        # liveliness lost: the last sequence number before, the loss time, the first sequence
        # number accepted after (a lapse continues the sequence, a restarted process starts again)
        self._lost_seq: int | None = None
        self._lost_at = math.nan
        self._first_seq_after: int | None = None
        self._back_reason: str | None = None   # token back, waiting for a command to tell which
        #: restarts detected per stream (sequence drop, or liveliness back with its sequence restarted)
        self.restarts: dict[str, int] = {"assist": 0, "driver": 0, "vehicle": 0}
        #: liveliness lapses of the assistance: token gone and back, the same process (sequence continued)
        self.lapses = 0

    # ------------------------------------------------------------------ state
    @property
    def torque(self) -> float:
        """Last torque output [N m]."""
        return self._torque

    @property
    def mode(self) -> str:
        """Current mode (one of :data:`MODES`)."""
        return self._mode

    @property
    def ramping(self) -> bool:
        """True while an engagement ramp bounds the torque."""
        return self._ramp is not None

    @property
    def estopped(self) -> bool:
        """True while an emergency stop is latched."""
        return self._estop

    # ------------------------------------------------------------------ inputs
    def _event(self, t: float, kind: str, reason: str, value: float = math.nan,
               limit: float = math.nan, source: str = "") -> None:
        self.counters[kind] = self.counters.get(kind, 0) + 1
        self._pending.append(SafetyEvent(t, kind, reason, float(value), float(limit), source))

    def _accept(self, stream: _Stream, name: str, value: Any, t: Any, seq: Any) -> bool:
        ref = self._now if self._now is not None else math.nan
        try:
            tv = float(t)
            v = float(value)
        except (TypeError, ValueError, OverflowError):
            stream.rejected += 1
            self._event(ref, "BAD_MESSAGE", f"{name} sample not a number: value={value!r} t={t!r}",
                        source=name)
            return False
        if not math.isfinite(tv) or not math.isfinite(v):
            stream.rejected += 1
            self._event(ref, "NON_FINITE_INPUT", f"{name} sample not finite: value={v!r} t={tv!r}",
                        value=v if math.isfinite(v) else math.nan, source=name)
            return False
        # the future is judged against the clock read now (receipt), not the last step: a loop
        # running late must not turn fresh samples into "future" ones
        clock = self._read_clock()
        if clock is not None and tv > clock + self.config.max_future:
            stream.rejected += 1
            self._event(ref, "BAD_MESSAGE", f"{name} sample stamped {tv - clock:.6g} s in the future",
                        value=tv - clock, limit=self.config.max_future, source=name)
            return False
        sq: int | None = None
        if seq is not None:
            try:
                sq = int(seq)
            except (TypeError, ValueError, OverflowError):
                sq = None
        restart = False
        if sq is not None and stream.seq is not None and sq <= stream.seq:
            restart = sq < stream.seq and (sq <= 1 or stream.seq - sq > REORDER_WINDOW)
            if not restart:
                stream.rejected += 1  # duplicate or reordered: counted
                return False
        if tv < stream.t or (tv == stream.t and sq is None):
            stream.rejected += 1  # older stamp than what we hold (or a duplicate without seq)
            return False
        if restart:
            self._restarted(name, f"{name} sequence restarted at {sq} after {stream.seq}: sender restarted",
                            float(sq), float(stream.seq))
        if sq is not None:
            stream.seq = sq
        stream.t = tv
        stream.value = v
        stream.received += 1
        return True

    def _read_clock(self) -> float | None:
        if self._clock is None:
            return self._now
        try:
            c = float(self._clock())
        except Exception:
            return self._now
        return c if math.isfinite(c) else self._now

    def _restarted(self, name: str, reason: str, value: float = math.nan, limit: float = math.nan) -> None:
        """A sender restarted: record it; the assistance re-engages through a ramp from zero."""
        self.restarts[name] = self.restarts.get(name, 0) + 1
        if name == "vehicle":
            # nothing learnt from the previous incarnation carries over
            self._vehicle_seen, self._sxy, self._sxx, self._af, self._t_ind = False, 0.0, 0.0, None, None
        self._arm_ramp()
        self._event(self._now if self._now is not None else math.nan, "SERVICE_RESTART",
                    f"{reason}; torque ramps in from zero{self._ramp_note()}", value=value, limit=limit,
                    source=name)

    def _arm_ramp(self) -> None:
        """Next engagement ramps in from zero (the torque first goes to zero)."""
        self._ramp = 0.0
        self._ramp_hold = True

    def _ramp_note(self) -> str:
        return f" at {self.config.ramp_rate:.3g} N m/s (ISO 11270 rise rate)"

    def on_assist(self, torque: Any, t: Any, seq: Any = None) -> bool:
        """Assistance torque command [N m] stamped ``t`` [s]. Returns True when accepted."""
        ok = self._accept(self._assist, "assist", torque, t, seq)
        if ok and (self._assist_down or self._back_reason is not None) and self._first_seq_after is None:
            self._first_seq_after = self._assist.seq if self._assist.seq is not None else -1
        if ok and self._back_reason is not None:
            self._classify_return(self._back_reason, commands_first=False)
        return ok

    def on_driver(self, torque: Any, t: Any, seq: Any = None) -> bool:
        """Driver/simulator input: driver torque [N m] stamped ``t`` [s] (also the liveness of the input)."""
        return self._accept(self._driver, "driver", torque, t, seq)

    def on_vehicle(self, lateral_acceleration: Any, t: Any, seq: Any = None) -> bool:
        """Measured lateral acceleration a_y [m/s^2] stamped ``t`` [s] (the ISO 11270 monitor's input)."""
        if not self._accept(self._vehicle, "vehicle", lateral_acceleration, t, seq):
            return False
        self._vehicle_seen = True
        return True

    def assist_lost(self, t: Any, reason: str = "assistance liveliness lost") -> None:
        """The assistance's liveliness token is gone: start the fade now, not at the timeout.

        Recorded as ``STALE_INPUT`` (source ``assist``, closed by the ``RESUMED`` of its fresh
        commands). Whether the process died or its liveliness only lapsed (a lease missed
        under load, a link down) is told when it is back (:meth:`assist_alive`): a restarted
        process numbers its commands from 1 again (``SERVICE_RESTART``), a lapsed one goes on
        (counted in :attr:`lapses`, no restart reported). Its sequence numbers are forgotten
        (a new incarnation's 1 is accepted) and the next engagement ramps in from zero either way.
        """
        if self._assist_down:
            return
        self._lost_seq = self._assist.seq
        self._lost_at = self._now if self._now is not None else math.nan
        self._first_seq_after = None
        self._back_reason = None
        self._assist.t = -math.inf
        self._assist.seq = None
        self._assist_down = True
        self._arm_ramp()
        s = self._assist
        s.stale = s.reported = True      # this is the stale transition: no second event at the step
        self._event(self._now if self._now is not None else math.nan, "STALE_INPUT",
                    f"{reason}: the assistance torque fades at once", source="assist")

    def assist_alive(self, t: Any = None, reason: str = "assistance liveliness token back") -> None:
        """The assistance's liveliness is back after :meth:`assist_lost`.

        A restarted process (its first command after the loss numbered 1, or not after the last
        one before it) is recorded as ``SERVICE_RESTART``; the same process after a lapse (its
        numbering goes on) only counts in :attr:`lapses`. Decided now when its commands came
        first, else at its first command. The torque ramps in from zero either way. No effect
        (and no event) when it was not lost.
        """
        if not self._assist_down:
            return
        self._assist_down = False
        if self._first_seq_after is not None:
            self._classify_return(reason, commands_first=True)
        else:
            self._back_reason = reason

    def _classify_return(self, reason: str, commands_first: bool) -> None:
        first, last = self._first_seq_after, self._lost_seq
        self._back_reason = None
        gone = (self._now - self._lost_at) if self._now is not None and math.isfinite(self._lost_at) else math.nan
        if first is not None and first > 1 and last is not None and first > last:
            self.lapses += 1
            return
        self.restarts["assist"] += 1
        # the ramp was armed at the loss: its first commands engage through it
        note = ("restarted, its commands already ramp in from zero" if commands_first
                else "restarted, torque ramps in from zero")
        what = (f"its commands start again at {first} after {last}" if first is not None and first >= 0
                and last is not None else "no sequence numbers to tell a lapse from a restart")
        self._event(self._now if self._now is not None else math.nan, "SERVICE_RESTART",
                    f"{reason} ({what}, {gone:.2f} s after the loss): {note}{self._ramp_note()}",
                    value=float(first) if first is not None else math.nan,
                    limit=float(last) if last is not None else math.nan, source="assist")

    def emergency_stop(self, t: Any = None, reason: str = "emergency stop") -> None:
        """Latch an emergency stop: torque to zero at the full slew rate, held until cleared."""
        if not self._estop:
            self._estop = True
            self._estop_reason = str(reason)
            self._event(self._now if self._now is not None else math.nan, "EMERGENCY_STOP",
                        str(reason), source="command")

    def clear_emergency_stop(self, t: Any = None, reason: str = "emergency stop cleared") -> None:
        """Release a latched emergency stop (operator action)."""
        if self._estop:
            self._estop = False
            self._arm_ramp()
            self._event(self._now if self._now is not None else math.nan, "RESUMED",
                        f"{reason}; torque ramps in from zero{self._ramp_note()}", source="command")

    # ------------------------------------------------------------------ step
    def _fresh(self, s: _Stream, now: float, timeout: float) -> bool:
        return math.isfinite(s.t) and (now - s.t) <= timeout and s.t <= now + self.config.max_future

    def step(self, now: Any) -> SafetyOutput:
        """Advance to time ``now`` [s] and return the torque to apply.

        A ``now`` that is not finite or earlier than the previous one does not
        advance the clock: the torque is held (it cannot move without time).
        """
        c = self.config
        try:
            nv = float(now)
        except (TypeError, ValueError, OverflowError):
            nv = math.nan
        if not math.isfinite(nv) or (self._now is not None and nv < self._now):
            self._event(self._now if self._now is not None else math.nan, "BAD_MESSAGE",
                        f"supervisor clock not advancing: now={now!r}", source="clock")
            return self._output(self._assist_request(), False, False)
        dt = 0.0 if self._now is None else nv - self._now
        self._now = nv

        assist_fresh = self._fresh(self._assist, nv, c.assist_timeout)
        driver_fresh = self._fresh(self._driver, nv, c.input_timeout)
        request = self._assist.value if assist_fresh else 0.0

        # staleness transitions (events once per transition)
        for s, fresh, name, to in ((self._assist, assist_fresh, "assist", c.assist_timeout),
                                   (self._driver, driver_fresh, "driver", c.input_timeout)):
            if fresh and s.stale:
                s.stale = False
                if s.reported:
                    s.reported = False
                    ramp = f"; torque ramps in from zero{self._ramp_note()}" if self._ramp == 0.0 else ""
                    self._event(nv, "RESUMED", f"{name} input fresh again{ramp}", source=name)
            elif not fresh and not s.stale:
                s.stale = True
                s.reported = True
                age = nv - s.t if math.isfinite(s.t) else math.inf
                self._event(nv, "STALE_INPUT", f"{name} input silent for more than {to * 1e3:g} ms",
                            value=age if math.isfinite(age) else math.nan, limit=to, source=name)

        self._update_override(nv, request, driver_fresh)
        self._update_lateral(nv)

        if self._estop:
            mode, target, rate = "estop", 0.0, c.slew_rate
        elif not driver_fresh:
            mode, target, rate = "input_stale", 0.0, c.slew_rate
        elif not assist_fresh:
            mode, target, rate = "assist_stale", 0.0, c.fade_rate
        elif self._override:
            mode, target, rate = "override", 0.0, c.fade_rate
        elif self._lateral:
            mode, target, rate = "lateral", 0.0, c.fade_rate
        else:
            mode, target, rate = "active", request, c.slew_rate
        self._mode = mode
        prev = self._torque
        # a stall must not become a torque step: an increase uses at most a few periods
        dt_rise = min(dt, RISE_DT_PERIODS * self.period)

        cap = c.effective_cap
        mag_limited = abs(target) > cap
        target = max(-cap, min(cap, target))
        ramp_rate = math.inf
        if mode == "active":
            # an engagement from zero (start, restart, e-stop release, or after any cut that
            # reached zero) ramps in at ramp_rate; the envelope is frozen while cut, and a short
            # cut that did not reach zero resumes at the rise rate up to the envelope
            if self._ramp is not None:
                if self._ramp_hold:
                    if prev == 0.0:
                        self._ramp_hold = False
                    else:
                        rate = c.fade_rate  # fade to zero before the ramp starts
                else:
                    self._ramp = min(cap, self._ramp + c.ramp_rate * dt_rise)
                    ramp_rate = c.ramp_rate
                target = max(-self._ramp, min(self._ramp, target))
        shrinking = abs(target) <= abs(prev) and target * prev >= 0.0
        if shrinking:
            step_max = rate * dt
        else:
            step_max = min(rate, c.rise_rate, ramp_rate) * dt_rise
        delta = target - prev
        rate_limited = abs(delta) > step_max + 1e-12
        if rate_limited:
            delta = step_max if delta > 0 else -step_max
        new = prev + delta
        if not math.isfinite(new):  # cannot happen with finite inputs; belt and braces
            new = prev
        self._torque = max(-cap, min(cap, new))
        if mode == "active" and self._ramp is not None and not self._ramp_hold and self._ramp >= cap:
            self._ramp = None  # ramp done: the cap and the slew limit bound the torque again
        elif mode != "active" and self._torque == 0.0 and self._ramp != 0.0:
            self._ramp, self._ramp_hold = 0.0, False  # cut down to zero: the re-engagement ramps

        if mode == "active":
            if mag_limited and not self._mag_limited:
                self._event(nv, "TORQUE_LIMIT", "assistance torque clipped to the cap",
                            value=request, limit=cap, source="assist")
            if rate_limited and not self._rate_limited and self._ramp is None:
                self._event(nv, "RATE_LIMIT", "assistance torque rate clipped",
                            value=(target - prev) / dt if dt > 0 else math.inf,
                            limit=c.rise_rate if not shrinking else c.slew_rate, source="assist")
        self._mag_limited = mag_limited and mode == "active"
        self._rate_limited = rate_limited and mode == "active"
        return self._output(request, mag_limited, rate_limited)

    def _assist_request(self) -> float:
        if self._now is not None and self._fresh(self._assist, self._now, self.config.assist_timeout):
            return self._assist.value
        return 0.0

    def _output(self, request: float, mag: bool, rate: bool) -> SafetyOutput:
        events, self._pending = self._pending, []
        return SafetyOutput(
            torque=self._torque, requested=request, magnitude_limited=mag, rate_limited=rate,
            cut=self._mode != "active", mode=self._mode, events=events,
        )

    def _update_override(self, now: float, request: float, driver_fresh: bool) -> None:
        c = self.config
        drv = self._driver.value if driver_fresh else 0.0
        if not self._override:
            opposing = request * drv < 0.0 and abs(drv) >= c.override_torque
            if opposing:
                if self._override_since is None:
                    self._override_since = now
                if now - self._override_since >= c.override_time:
                    self._override = True
                    self._release_since = None
                    self._event(now, "DRIVER_OVERRIDE",
                                f"driver torque against the assistance for {c.override_time:g} s",
                                value=drv, limit=c.override_torque, source="driver")
            else:
                self._override_since = None
        else:
            if abs(drv) < c.release_torque or request * drv >= 0.0:
                if self._release_since is None:
                    self._release_since = now
                if now - self._release_since >= c.release_time:
                    self._override = False
                    self._override_since = None
                    self._event(now, "RESUMED", "driver released: assistance re-engages",
                                value=drv, limit=c.release_torque, source="driver")
            else:
                self._release_since = None

    def measured_gain(self) -> float | None:
        """Online estimate of the steady gain from column torque to lateral acceleration.

        Least squares of the measured a_y on the total column torque (assistance output plus
        driver torque; the vehicle-steering system is linear in it), both low-passed alike
        (:data:`GAIN_FILTER_S`), exponentially weighted over :data:`GAIN_WINDOW_S`.

        Returns
        -------
        float or None
            Gain [m/s^2 per N m], at least 0; None while the torque's RMS over the window is
            below :data:`GAIN_MIN_TORQUE` (not enough excitation to tell).
        """
        if self._sxx < GAIN_MIN_TORQUE ** 2:
            return None
        return max(0.0, self._sxy / self._sxx)

    def _update_gain(self, now: float, fresh: bool) -> float:
        c = self.config
        model = c.accel_per_torque if c.accel_per_torque > 0.0 else RAMP_GAIN_FALLBACK
        if fresh:
            dt = now - self._gain_t if self._gain_t is not None else 0.0
            if dt > 0.0:
                h = min(dt, 0.1)
                tot = self._torque + self._driver.value
                if self._af is None:
                    self._af, self._tf = self._vehicle.value, tot
                f = 1.0 - math.exp(-h / GAIN_FILTER_S)
                self._af += f * (self._vehicle.value - self._af)
                self._tf += f * (tot - self._tf)
                w = 1.0 - math.exp(-h / GAIN_WINDOW_S)
                self._sxy += w * (self._af * self._tf - self._sxy)
                self._sxx += w * (self._tf * self._tf - self._sxx)
        self._gain_t = now
        g = self.measured_gain()
        if g is None:  # no excitation: the model's gain (hands off, the largest) stands in
            return model
        return min(g, GAIN_MAX_RATIO * model)

    def _update_lateral(self, now: float) -> None:
        c = self.config
        push = self._torque
        fresh = self._fresh(self._vehicle, now, max(c.input_timeout, 0.1)) and self._vehicle_seen
        prev_t = self._gain_t
        g = self._update_gain(now, fresh)
        # what the assistance induces through the measured gain: g T_a, and g times the
        # low-passed rate of T_a (the estimate's own variations are not the assistance's jerk)
        a_ind = g * push
        if self._t_ind is None or prev_t is None or now <= prev_t:
            self._t_ind, self._j_ind = push, 0.0
        else:
            dt = now - prev_t
            new = self._t_ind + dt / (c.jerk_filter_time + dt) * (push - self._t_ind)
            self._j_ind = g * (new - self._t_ind) / dt
            self._t_ind = new
        if not fresh:
            ay, jerk = 0.0, 0.0
        else:
            ay, jerk = a_ind, self._j_ind
        over_a = abs(ay) > c.max_lateral_accel and ay * push > 0.0
        over_j = abs(jerk) > c.max_lateral_jerk * (1.0 + JERK_MONITOR_TOLERANCE) and jerk * push > 0.0
        if over_a or over_j:
            self._lateral_ok_since = None
            if not self._lateral:
                self._lateral = True
                if over_a:
                    self._event(now, "LATERAL_ACCELERATION",
                                f"ISO 11270: induced lateral acceleration over the limit (measured gain "
                                f"{g:.2f} m/s^2 per N m)", value=ay, limit=c.max_lateral_accel, source="vehicle")
                else:
                    self._event(now, "LATERAL_JERK",
                                f"ISO 11270: induced lateral jerk over the limit (measured gain "
                                f"{g:.2f} m/s^2 per N m)", value=jerk, limit=c.max_lateral_jerk, source="vehicle")
        elif self._lateral:
            within = abs(ay) <= c.max_lateral_accel and abs(jerk) <= c.max_lateral_jerk
            if within:
                if self._lateral_ok_since is None:
                    self._lateral_ok_since = now
                if now - self._lateral_ok_since >= c.lateral_hold_time:
                    self._lateral = False
                    self._event(now, "RESUMED", "induced lateral acceleration and jerk within ISO 11270 limits",
                                value=ay, limit=c.max_lateral_accel, source="vehicle")
            else:
                self._lateral_ok_since = None
