"""Vehicle-road model parameters (REFERENCE section 1).

One frozen dataclass holds every physical constant of the single-track
vehicle, the steering column and the look-ahead geometry. Two sets come from
the LS2N code: :data:`LS2N` (the consistent default) and :data:`SCANER`
(the SCANeR studio executive car).

All values are SI: kg, m, N/rad, N m s/rad. Cornering stiffnesses are *per
tyre*; each axle force is ``2 * c * alpha``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping


from ..errors import InputError
from ..tomlio import read_toml


class ParameterError(InputError):
    """A parameter set or a model argument is invalid; the message names the field and value."""


def _check_positive(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ParameterError(f"{name} must be a finite number > 0, got {value!r}")
    return v


@dataclass(frozen=True)
class VehicleParams:
    """Single-track vehicle, steering column and look-ahead geometry.

    Attributes
    ----------
    mu : float
        Road adherence coefficient [-].
    M : float
        Vehicle mass [kg].
    I_z : float
        Yaw inertia [kg m^2].
    l_f, l_r : float
        Distances from the centre of gravity to the front / rear axle [m].
    c_f0, c_r0 : float
        Cornering stiffness per front / rear tyre at mu = 1 [N/rad].
    eta_t : float
        Tyre pneumatic trail [m].
    K_m : float
        Manual steering column coefficient [-].
    R_s : float
        Steering ratio, steering-wheel angle over front-wheel angle [-].
    I_s : float
        Steering column inertia [kg m^2].
    B_s : float
        Steering column damping [N m s/rad].
    l_w : float
        Distance from the centre of gravity to the wind force centre [m].
    l_s : float
        Look-ahead distance at which the lateral offset y_L is measured [m].
    """

    mu: float = 0.8
    M: float = 1476.0
    I_z: float = 1810.0
    l_f: float = 1.127
    l_r: float = 1.485
    c_f0: float = 65000.0
    c_r0: float = 57000.0
    eta_t: float = 0.185
    K_m: float = 0.13
    R_s: float = 16.0
    I_s: float = 0.05
    B_s: float = 5.7
    l_w: float = 0.4
    l_s: float = 5.0

    def __post_init__(self) -> None:
        for f in fields(self):
            # every field of this model is a strictly positive physical constant
            object.__setattr__(self, f.name, _check_positive(f.name, getattr(self, f.name)))

    @property
    def c_f(self) -> float:
        """Front cornering stiffness per tyre, ``mu * c_f0`` [N/rad]."""
        return self.mu * self.c_f0

    @property
    def c_r(self) -> float:
        """Rear cornering stiffness per tyre, ``mu * c_r0`` [N/rad]."""
        return self.mu * self.c_r0

    def replace(self, **changes: Any) -> "VehicleParams":
        """Return a copy with some fields changed (names checked)."""
        return from_mapping(type(self), {**dataclasses.asdict(self), **changes}, "VehicleParams")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], base: "VehicleParams | None" = None) -> "VehicleParams":
        """Build from a mapping; keys absent take the value of ``base`` (default :data:`LS2N`)."""
        start = dataclasses.asdict(base if base is not None else LS2N)
        return from_mapping(cls, {**start, **_known(cls, data, "vehicle")}, "vehicle")

    @classmethod
    def from_toml(cls, path: str | Path, table: str | None = None) -> "VehicleParams":
        """Load from a TOML file (optionally one table of it); unknown keys are rejected by name.

        A key ``base = "ls2n" | "scaner"`` selects the set the other keys override.
        """
        data = load_toml_table(path, table)
        base_name = data.pop("base", "ls2n")
        return cls.from_mapping(data, base=vehicle_set(base_name))


def _known(cls: type, data: Mapping[str, Any], what: str) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ParameterError(
            f"unknown {what} parameter(s) {', '.join(repr(u) for u in unknown)}; "
            f"known: {', '.join(sorted(names))}"
        )
    return dict(data)


def from_mapping(cls: type, data: Mapping[str, Any], what: str):
    """Construct dataclass ``cls`` from ``data``, rejecting unknown keys by name."""
    return cls(**_known(cls, data, what))


def load_toml_table(path: str | Path, table: str | None) -> dict[str, Any]:
    """Read a TOML file and return one table of it as a dict (errors name the file)."""
    p = Path(path)
    data = read_toml(p, "parameter file", ParameterError)
    if table is not None:
        if table not in data or not isinstance(data[table], dict):
            raise ParameterError(f"parameter file {str(p)!r} has no table [{table}]")
        data = data[table]
    return dict(data)


#: The LS2N "second set": consistent, the default.
LS2N = VehicleParams()

#: SCANeR studio executive car. B_s = 0.57 (5.7 makes the driver loop nearly unstable).
SCANER = VehicleParams(
    mu=0.8, M=1834.9, I_z=2800.0, l_f=1.249, l_r=1.56, c_f0=51845.0, c_r0=54610.0,
    eta_t=0.245, K_m=0.031, R_s=14.5405, I_s=0.05, B_s=0.57, l_w=0.4, l_s=5.0,
)

VEHICLE_SETS: dict[str, VehicleParams] = {"ls2n": LS2N, "scaner": SCANER}


def vehicle_set(name: str) -> VehicleParams:
    """Return a named parameter set (``"ls2n"`` or ``"scaner"``)."""
    try:
        return VEHICLE_SETS[str(name).lower()]
    except KeyError:
        raise ParameterError(
            f"unknown vehicle parameter set {name!r}; known: {', '.join(VEHICLE_SETS)}"
        ) from None


def vehicle_of(run) -> VehicleParams:
    """The vehicle of a run profile (:class:`services.runtime.profile.RunProfile`): its named set
    (``run.vehicle``) with ``run.vehicle_overrides`` applied."""
    base = vehicle_set(run.vehicle)
    return base.replace(**dict(run.vehicle_overrides)) if run.vehicle_overrides else base


def check_speed(v: Any) -> float:
    """Validate a longitudinal speed [m/s] (finite, > 0)."""
    return _check_positive("speed", v)
