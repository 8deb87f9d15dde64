"""labsim's pure core: a vehicle on a track driven by a virtual participant, as a simulator would.

No sockets, no clock: :class:`LabSimCore` advances one sample per :meth:`LabSimCore.step`, with
the assistance torque of that sample held (zero-order) over it, exactly the arithmetic of the
in-process co-simulation (:mod:`services.simulation.core`, scheme ``"cosim"``):

* vehicle-road model (:class:`~services.vehicle.stepper.VehicleStepper`): column torque
  ``Gamma_d[k] + a[k]`` zero-order held, curvature first-order held (wind 0);
* driver (:class:`~services.driver.stepper.DriverStepper`, exact visual delay by default)
  stepped with ``[D_far rho_far[k], theta_near[k], delta_d[k], Gamma_s[k] - a[k]]`` held;
* remnant :class:`~services.driver.stepper.RemnantGenerator` (seeded per participant),
  added to the driver torque.

``a`` is the *additive* assistance torque on the steering column, as SCANeR studio applies an
external steering torque. Path abscissa ``s[k] = v (k dt)`` from the lap start; at the end of an
open track the lap restarts (:meth:`LabSimCore.reset`), a closed track wraps.

Also here: :class:`Participant` (TOML, unknown keys rejected by name), :class:`TorqueWatchdog`
(no torque datagram for ``timeout`` s -> 0), the datagram layer :class:`SimCodec` (the
simulator side of :mod:`services.adapters.udp`: encode direction 0 from the channel map, decode
direction 1), and :func:`run_offline` (lockstep run with a given assistance).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ..adapters.udp import ADAPTER_TO_SIM, HEADER, HEADER_SIZE, MAGIC, VERSION, ChannelMap, encode
from ..driver.params import NOMINAL, DriverParams
from ..driver.stepper import DriverStepper, FastDriver, RemnantGenerator
from ..errors import InputError
from ..road.tracks import Track
from ..tomlio import read_toml
from ..vehicle.params import LS2N, VehicleParams
from ..vehicle.stepper import FastVehicle, VehicleStepper

#: Keys of a participant TOML file (``[driver]`` holds :class:`DriverParams` fields).
PARTICIPANT_KEYS = ("participant", "description", "driver", "remnant")
REMNANT_KEYS = ("rms", "cutoff_hz", "seed")


@dataclass(frozen=True)
class Participant:
    """A virtual participant: driver-model parameters and remnant.

    Attributes
    ----------
    name : str
        Participant code (e.g. ``"P01"``).
    driver : DriverParams
        Cybernetic driver parameters.
    remnant_rms : float
        Remnant torque rms [N m] (0: none).
    remnant_cutoff_hz : float
        Remnant low-pass cut-off [Hz] (> 0).
    seed : int
        Remnant seed.
    """

    name: str = "nominal"
    driver: DriverParams = NOMINAL
    remnant_rms: float = 0.0
    remnant_cutoff_hz: float = 1.0
    seed: int = 0

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "participant") -> "Participant":
        """Build from a parsed TOML document; unknown keys are rejected by name."""
        unknown = sorted(set(data) - set(PARTICIPANT_KEYS))
        if unknown:
            raise InputError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; "
                             f"known: {', '.join(PARTICIPANT_KEYS)}")
        drv = data.get("driver", {})
        if not isinstance(drv, Mapping):
            raise InputError(f"{where}: [driver] must be a table, got {drv!r}")
        try:
            dp = DriverParams.from_mapping(drv)
        except InputError as exc:
            raise InputError(f"{where}: [driver] {exc}") from None
        rem = data.get("remnant", {})
        if not isinstance(rem, Mapping):
            raise InputError(f"{where}: [remnant] must be a table, got {rem!r}")
        bad = sorted(set(rem) - set(REMNANT_KEYS))
        if bad:
            raise InputError(f"{where}: [remnant] unknown key(s) {', '.join(map(repr, bad))}; "
                             f"known: {', '.join(REMNANT_KEYS)}")
        rms = _number(rem.get("rms", 0.0), f"{where}: remnant.rms", lo=0.0)
        cut = _number(rem.get("cutoff_hz", 1.0), f"{where}: remnant.cutoff_hz", lo=0.0, open_lo=True)
        seed = rem.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"{where}: remnant.seed = {seed!r} is not an integer >= 0")
        name = data.get("participant", "nominal")
        if not isinstance(name, str) or not name:
            raise InputError(f"{where}: participant = {name!r} is not a non-empty string")
        return cls(name=name, driver=dp, remnant_rms=rms, remnant_cutoff_hz=cut, seed=int(seed))

    @classmethod
    def from_toml(cls, path: str | Path) -> "Participant":
        """Load ``deploy/participants/Pxx.toml`` (format: deploy/participants/README.md)."""
        return cls.from_mapping(read_toml(path, "participant file"), where=str(path))


def _number(v: Any, name: str, lo: float = -math.inf, open_lo: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or v < lo or (open_lo and v == lo):
        rel = ">" if open_lo else ">="
        raise InputError(f"{name} = {v!r} is not a finite number {rel} {lo}")
    return float(v)


class TorqueWatchdog:
    """The simulator plug-in's own watchdog on the received assistance torque.

    Parameters
    ----------
    timeout : float
        No valid torque datagram for longer than this [s] -> the applied torque is 0.
    max_torque : float
        The simulator's own bound on the applied assistance torque [N m] (clipped, counted).
    """

    def __init__(self, timeout: float = 0.05, max_torque: float = 5.0) -> None:
        if not (timeout > 0 and math.isfinite(timeout)):
            raise InputError(f"torque watchdog timeout must be > 0 s, got {timeout!r}")
        if not (max_torque > 0 and math.isfinite(max_torque)):
            raise InputError(f"max_torque must be > 0 N m, got {max_torque!r}")
        self.timeout, self.max_torque = float(timeout), float(max_torque)
        self.torque = 0.0
        self.t_last: float | None = None
        self.clipped = 0
        self.trips = 0          # transitions to "expired"
        self._expired = True

    def received(self, torque: float, now: float) -> None:
        """A valid torque [N m] arrived at ``now`` [s] (non-finite values are not passed here)."""
        if abs(torque) > self.max_torque:
            self.clipped += 1
            torque = math.copysign(self.max_torque, torque)
        self.torque, self.t_last = torque, now

    def applied(self, now: float) -> float:
        """The torque to apply at ``now`` [s]: the last one received, or 0 when it is too old."""
        expired = self.t_last is None or now - self.t_last > self.timeout
        if expired and not self._expired and self.t_last is not None:
            self.trips += 1
        self._expired = expired
        return 0.0 if expired else self.torque

    def reset(self) -> None:
        self.torque, self.t_last, self._expired = 0.0, None, True


class LabSimCore:
    """Vehicle + virtual participant on a track; one :meth:`step` per sample.

    Parameters
    ----------
    track : Track
    speed : float
        Constant longitudinal speed [m/s] (> 0).
    dt : float
        Sample time [s] (1e-3 to 1e-2 for 1 kHz to 100 Hz).
    participant : Participant
    vehicle : VehicleParams
    delay : str
        Driver visual delay, ``"exact"`` (default) or ``"pade"``.
    preview_distances : sequence of float
        Distances ahead [m] at which :meth:`outputs` gives the curvature.

    Attributes
    ----------
    k : int
        Sample index in the current lap; ``t`` the simulator time [s] since start (all laps).
    laps : int
        Laps restarted (end of an open track or :meth:`reset`).
    """

    def __init__(self, track: Track, speed: float = 18.0, dt: float = 0.001,
                 participant: Participant | None = None, vehicle: VehicleParams = LS2N,
                 delay: str = "exact", preview_distances: tuple[float, ...] = ()) -> None:
        _number(speed, "speed", lo=0.0, open_lo=True)
        if not (isinstance(dt, (int, float)) and 1e-4 <= dt <= 0.05):
            raise InputError(f"dt must be in [1e-4, 0.05] s, got {dt!r}")
        self.track, self.v, self.dt = track, float(speed), float(dt)
        self.participant = participant or Participant()
        dp = self.participant.driver
        self.vp = vehicle
        self.veh = VehicleStepper(vehicle, self.v, self.dt)
        self.drv = DriverStepper(dp, self.v, self.dt, delay=delay)
        self.fv, self.fd = FastVehicle(self.veh), FastDriver(self.drv)
        m = self.veh.m
        self._C_gs, self._C_ycg, self._C_ay = (tuple(float(c) for c in row) for row in (m.C_gs, m.C_ycg, m.C_ay))
        self.l_s = float(vehicle.l_s)
        self.D_far = float(dp.D_far)
        self.far = self.v * float(dp.preview_time)
        self.preview_distances = tuple(float(d) for d in preview_distances)
        # distances looked up at each sample: 0 (vehicle), far point, preview channels
        self._ahead = np.array([0.0, self.far, *self.preview_distances])
        self.open_track = not track.closed
        self.n_lap = int(math.floor(track.length / (self.v * self.dt))) if self.open_track else 0
        self.laps = 0
        self.k_total = 0
        self.reset(count=False)

    # ------------------------------------------------------------------ state
    def reset(self, count: bool = True) -> None:
        """Restart the lap: vehicle on the centre line at s = 0, driver at rest, remnant re-seeded."""
        self.k = 0
        self.xv = (0.0,) * 6
        self.xd = tuple(0.0 for _ in range(self.drv.n))
        p = self.participant
        self.gen = RemnantGenerator(self.dt, p.remnant_rms, p.remnant_cutoff_hz, p.seed) \
            if p.remnant_rms > 0 else None
        self.rem = self.gen.next() if self.gen else 0.0
        self._look = self.track.curvature_at(self._s(0) + self._ahead).tolist()
        if count:
            self.laps += 1

    def _s(self, k: int) -> float:
        return self.v * (k * self.dt)     # as services.simulation.core: s = v * (k dt)

    @property
    def t(self) -> float:
        """Simulator time since start [s]."""
        return self.k_total * self.dt

    @property
    def s(self) -> float:
        """Path abscissa in the current lap [m]."""
        s = self._s(self.k)
        return s % self.track.length if not self.open_track else s

    @property
    def driver_torque(self) -> float:
        """Driver torque at the current sample, remnant included [N m]."""
        return self.fd.torque(self.xd) + self.rem

    @property
    def lateral_offset_cg(self) -> float:
        """y_CG at the current sample [m]."""
        return _dot(self._C_ycg, self.xv)

    def outputs(self) -> dict[str, float]:
        """Every channel a simulator sends, by contract field (SI, left positive), at sample ``k``.

        Keys: ``t``, ``driver_torque``, ``angle``, ``rate``, ``curvature``, ``s``,
        ``curvature_ahead@<d>`` for each preview distance, ``vehicle.<field>`` for every
        :data:`~services.adapters.contract.VEHICLE_FIELDS` entry.
        """
        x = self.xv
        rho = self._look[0]
        gs = _dot(self._C_gs, x)
        out = {
            "t": self.t, "driver_torque": self.driver_torque, "angle": x[4], "rate": x[5],
            "curvature": rho, "s": self.s,
            "vehicle.slip_angle": x[0], "vehicle.yaw_rate": x[1], "vehicle.heading_error": x[2],
            "vehicle.lateral_offset": x[3], "vehicle.steering_angle": x[4], "vehicle.steering_rate": x[5],
            "vehicle.lateral_offset_cg": _dot(self._C_ycg, x), "vehicle.lateral_acceleration": _dot(self._C_ay, x),
            "vehicle.aligning_torque": gs, "vehicle.speed": self.v, "vehicle.s": self.s,
        }
        for d, c in zip(self.preview_distances, self._look[2:]):
            out[f"curvature_ahead@{d}"] = c
        return out

    def step(self, assist: float) -> None:
        """Advance one sample with the assistance torque ``assist`` [N m] held over it.

        ``assist`` must be finite (the caller's watchdog and bound produce it).
        """
        if not math.isfinite(assist):
            raise InputError(f"labsim: assistance torque {assist!r} is not finite")
        x, xd = self.xv, self.xd
        rho, rho_far = self._look[0], self._look[1]
        gd = self.fd.torque(xd) + self.rem
        gs = _dot(self._C_gs, x)
        theta_near = x[2] + x[3] / self.l_s
        k1 = self.k + 1
        look = self.track.curvature_at(self._s(k1) + self._ahead).tolist()
        self.xv = self.fv.step(x, gd + assist, 0.0, rho, 0.0, look[0])
        self.xd = self.fd.step(xd, self.D_far * rho_far, theta_near, x[4], gs - assist)
        self.rem = self.gen.next() if self.gen else 0.0
        self._look = look
        self.k = k1
        self.k_total += 1
        if self.open_track and self.k >= self.n_lap:
            self.reset()


def _dot(c: tuple[float, ...], x: tuple[float, ...]) -> float:
    return c[0] * x[0] + c[1] * x[1] + c[2] * x[2] + c[3] * x[3] + c[4] * x[4] + c[5] * x[5]


class SimCodec:
    """The simulator side of datagram format v1 (see :mod:`services.adapters.udp`).

    Encodes the channels of ``[sim_to_adapter]`` from :meth:`LabSimCore.outputs` (raw =
    ``(si - offset) / scale``) and decodes ``[adapter_to_sim]`` datagrams.

    Attributes
    ----------
    seq : int
        Sequence number of the last datagram sent (restarts at 1 after :meth:`restart`).
    rejected : int
        Adapter datagrams that were malformed or non-finite.
    """

    def __init__(self, cmap: ChannelMap) -> None:
        self.map = cmap
        self.keys = []
        for c in cmap.inputs:
            key = "ignore" if c.field == "ignore" else \
                f"curvature_ahead@{c.distance}" if c.field == "curvature_ahead" else c.field
            self.keys.append(key)
        self.preview_distances = tuple(c.distance for c in cmap.inputs if c.field == "curvature_ahead")
        self._conv = [(1.0 / c.scale, c.offset) for c in cmap.inputs]
        outs = cmap.outputs
        self._n_out = len(outs)
        self._out = struct.Struct(f"<{self._n_out}d")
        self._len_out = HEADER_SIZE + 8 * self._n_out
        self._i_torque = next(i for i, c in enumerate(outs) if c.field == "torque")
        self._tq = (outs[self._i_torque].scale, outs[self._i_torque].offset)
        self.seq = 0
        self.rejected = 0

    def restart(self) -> None:
        """A simulator restart: the next datagram has sequence 1."""
        self.seq = 0

    def encode(self, values: Mapping[str, float]) -> bytes:
        """Datagram (direction 0) of the channel map's inputs from SI values by key."""
        self.seq += 1
        raw = [(values[k] - off) * inv if k != "ignore" else 0.0 for k, (inv, off) in zip(self.keys, self._conv)]
        return encode(self.seq, raw)

    def decode_torque(self, data: bytes) -> tuple[int, float] | None:
        """``(seq, torque [N m])`` of a valid adapter datagram, else None (counted in ``rejected``)."""
        if len(data) != self._len_out:
            self.rejected += 1
            return None
        magic, version, direction, seq, count, _ = HEADER.unpack_from(data)
        if magic != MAGIC or version != VERSION or direction != ADAPTER_TO_SIM or count != self._n_out:
            self.rejected += 1
            return None
        raw = self._out.unpack_from(data, HEADER_SIZE)[self._i_torque]
        tq = self._tq[0] * raw + self._tq[1]
        if not math.isfinite(tq):
            self.rejected += 1
            return None
        return int(seq), tq


def check_map(cmap: ChannelMap) -> None:
    """Raise InputError when a ``sim_to_adapter`` channel asks for something labsim cannot give."""
    known = {"t", "driver_torque", "angle", "rate", "curvature", "s", "ignore", "curvature_ahead"}
    for c in cmap.inputs:
        if c.field not in known and not c.field.startswith("vehicle."):
            raise InputError(f"channel map: channel {c.name!r} field {c.field!r} is not produced by labsim")


def run_offline(core: LabSimCore, n: int, assist: Callable[[dict[str, float]], float] | float = 0.0) -> dict[str, np.ndarray]:
    """Lockstep run of ``n`` samples (no clock): at each sample the assistance is ``assist``
    (a constant [N m] or a function of :meth:`LabSimCore.outputs`), applied over the sample.

    Returns arrays (n,) ``t, s, curvature, driver_torque, assist_torque, steering_angle,
    lateral_offset_cg, heading_error, lateral_offset, yaw_rate, slip_angle``.
    """
    names = ("t", "s", "curvature", "driver_torque", "assist_torque", "steering_angle", "lateral_offset_cg",
             "heading_error", "lateral_offset", "yaw_rate", "slip_angle")
    out = {k: np.empty(n) for k in names}
    for i in range(n):
        o = core.outputs()
        a = float(assist(o)) if callable(assist) else float(assist)
        for k, src in (("t", "t"), ("s", "s"), ("curvature", "curvature"), ("driver_torque", "driver_torque"),
                       ("steering_angle", "angle"), ("lateral_offset_cg", "vehicle.lateral_offset_cg"),
                       ("heading_error", "vehicle.heading_error"), ("lateral_offset", "vehicle.lateral_offset"),
                       ("yaw_rate", "vehicle.yaw_rate"), ("slip_angle", "vehicle.slip_angle")):
            out[k][i] = o[src]
        out["assist_torque"][i] = a
        core.step(a)
    return out

