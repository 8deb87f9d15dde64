"""The adapter contract: what every adapter reads, publishes, subscribes and applies (pure core).

An adapter connects one physical or simulated steering source (a simulator over
UDP, a force-feedback wheel, a recording) to the bus. Whatever the source, an
adapter exchanges the same SI, left-positive quantities, defined here once:

* :class:`InputFrame` - what the adapter reads from its source at each step
  (driver torque, steering angle and rate, road curvature and preview, the
  simulator's vehicle state when it has its own vehicle);
* :class:`OutputFrame` - what the adapter writes back to its source (the
  assistance torque *after* the safety supervisor, the supervisor's mode);
* :class:`Source` - the small interface every concrete source implements
  (``open``, ``read``, ``write``, ``close``); :mod:`services.adapters.node`
  drives any :class:`Source` through the safety supervisor and the bus.

Bus topics (see ``schemas/README.md`` for the key table):

=========================  =============  ==========  ==================================================
key (``ecopilot/<rig>/``)  message        direction   fields used
=========================  =============  ==========  ==================================================
``driver/input``           DriverInput    publish     torque [N m], angle [rad], rate [rad/s]
``road/preview``           RoadPreview    publish     curvature [1/m], preview_distances [m],
                                                      curvatures_ahead [1/m], s [m]   (if the source has it)
``vehicle/state``          VehicleState   publish     the VehicleState fields the source provides
                                                      (only when ``has_vehicle``)
``assist/applied``         AssistApplied  publish     torque after the supervisor, requested, limits, cut
``safety/event``           SafetyEvent    publish     every supervisor intervention, including what it
                                                      did on a command (EMERGENCY_STOP when the stop
                                                      latches, RESUMED with source ``"command"``)
``metrics/latency``        LatencyStats   publish     latency probe, ~1 Hz: p50_ms, p99_ms, max_ms,
                                                      mean_ms, samples, lost, window_s [s]
``health/<service>``       ServiceHealth  publish     counters; mode and event counts in ``detail``
``assist/command``         AssistCommand  subscribe   torque [N m] (total), step
``safety/command``         SafetyCommand  subscribe   EMERGENCY_STOP latches the e-stop, RELEASE
                                                      clears it (reason, operator go in the event)
``alive/assistance``       liveliness     subscribe   token gone: fade starts at once
=========================  =============  ==========  ==================================================

Signs and units: torques in N m, angles in rad, rates in rad/s, curvature in
1/m, lateral acceleration in m/s^2, distances in m, times in s; left is
positive (steering and torque to the left, a left-hand bend has positive
curvature, lateral offsets to the left of the lane centre are positive).
A source whose native convention differs converts at its boundary (e.g. the
UDP channel map's ``scale`` of -1 for a right-positive simulator, degrees to
radians by ``scale = pi/180``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from ..errors import InputError

#: VehicleState fields a source may fill (names of ``ecopilot.v1.VehicleState``), with units.
VEHICLE_FIELDS: dict[str, str] = {
    "slip_angle": "rad", "yaw_rate": "rad/s", "heading_error": "rad", "lateral_offset": "m",
    "steering_angle": "rad", "steering_rate": "rad/s", "lateral_offset_cg": "m",
    "lateral_acceleration": "m/s^2", "aligning_torque": "N m", "speed": "m/s", "s": "m",
}


@dataclass
class InputFrame:
    """One sample read from a source.

    Attributes
    ----------
    t : float
        Source time [s] (simulator time, device time or recording time).
    driver_torque : float
        Driver column torque Gamma_d [N m], left positive (0 when the source cannot measure it).
    angle, rate : float
        Steering-wheel angle [rad] and rate [rad/s], left positive.
    curvature : float or None
        Road curvature at the vehicle [1/m], left bend positive; None when the source has no road.
    preview_distances, curvatures_ahead : tuple of float
        Previewed curvature [1/m] at distances ahead [m], same length.
    s : float
        Curvilinear abscissa [m] (0 when unknown).
    vehicle : dict
        VehicleState fields (keys of :data:`VEHICLE_FIELDS`) for a source with its own vehicle.
    seq : int
        Sequence number of the sample at the source (0 when none).
    """

    t: float
    driver_torque: float = 0.0
    angle: float = 0.0
    rate: float = 0.0
    curvature: float | None = None
    preview_distances: tuple[float, ...] = ()
    curvatures_ahead: tuple[float, ...] = ()
    s: float = 0.0
    vehicle: dict[str, float] = field(default_factory=dict)
    seq: int = 0

    def check(self) -> "InputFrame":
        """Raise :class:`InputError` naming the first non-finite or inconsistent field."""
        for name in ("t", "driver_torque", "angle", "rate", "s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"input frame field {name} is not a finite number: {v!r}")
        if self.curvature is not None and not math.isfinite(self.curvature):
            raise InputError(f"input frame field curvature is not finite: {self.curvature!r}")
        if len(self.preview_distances) != len(self.curvatures_ahead):
            raise InputError(
                f"input frame preview_distances ({len(self.preview_distances)}) and curvatures_ahead "
                f"({len(self.curvatures_ahead)}) differ in length"
            )
        for name in ("preview_distances", "curvatures_ahead"):
            for v in getattr(self, name):
                if not math.isfinite(v):
                    raise InputError(f"input frame field {name} has a non-finite value: {v!r}")
        for k, v in self.vehicle.items():
            if k not in VEHICLE_FIELDS:
                raise InputError(f"input frame vehicle field {k!r} unknown; known: {', '.join(VEHICLE_FIELDS)}")
            if not math.isfinite(v):
                raise InputError(f"input frame vehicle field {k} is not finite: {v!r}")
        return self


@dataclass(frozen=True)
class OutputFrame:
    """What an adapter writes to its source each step.

    Attributes
    ----------
    torque : float
        Assistance torque after the safety supervisor [N m], left positive; bounded.
    t : float
        Adapter time of the step [s].
    mode : str
        Supervisor mode (``services.adapters.safety.MODES``).
    seq : int
        Output sequence number.
    """

    torque: float
    t: float = 0.0
    mode: str = "active"
    seq: int = 0


@runtime_checkable
class Source(Protocol):
    """A steering source an adapter node drives.

    ``read`` returns the newest :class:`InputFrame` (or None when nothing new
    arrived within ``timeout`` seconds); ``write`` applies an already bounded
    torque; ``close`` must leave the device at zero torque and be idempotent.
    ``has_vehicle`` tells whether the source simulates its own vehicle (then the
    adapter publishes ``vehicle/state``); ``has_road`` whether it provides curvature.
    """

    name: str
    has_vehicle: bool
    has_road: bool

    def open(self) -> None: ...

    def read(self, timeout: float) -> InputFrame | None: ...

    def write(self, out: OutputFrame) -> None: ...

    def close(self) -> None: ...
