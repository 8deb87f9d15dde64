"""Cybernetic driver model parameters (REFERENCE section 2; Saleh 2011, Mars & Chevrel 2017)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from ..vehicle.params import ParameterError, from_mapping, load_toml_table


@dataclass(frozen=True)
class DriverParams:
    """Two-level visual anticipation/compensation and neuromuscular driver.

    Attributes
    ----------
    K_a : float
        Anticipatory gain on the far-point angle [-].
    K_c : float
        Compensatory gain on the near-point angle [m/s] (divided by speed in the model).
    T_L, T_I : float
        Lead and lag time constants of the compensatory path [s].
    tau_p : float
        Visual processing delay [s].
    K_r : float
        Internal-model gain of the steering column [N m s/(m rad)] (times speed).
    K_t : float
        Stretch-reflex gain [N m/rad].
    T_N : float
        Neuromuscular time constant [s].
    D_far : float
        Far-point distance used in design models, ``theta_far = D_far * rho`` [m].
    K_i : float
        Integral gain on the near-point error [1/s]; 0 is the nominal driver,
        > 0 the adaptive "integral" variant (REFERENCE section 4).
    preview_time : float
        Time ahead at which a simulation reads the curvature for ``theta_far``
        [s]; 0 uses the curvature at the vehicle (design-model convention).
    """

    K_a: float = 3.4
    K_c: float = 15.0
    T_L: float = 3.0
    T_I: float = 1.0
    tau_p: float = 0.04
    K_r: float = 1.0
    K_t: float = 12.0
    T_N: float = 0.1
    D_far: float = 15.0
    K_i: float = 0.0
    preview_time: float = 0.0

    _NONNEG = ("K_a", "K_c", "K_r", "K_t", "K_i", "preview_time", "D_far")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise ParameterError(f"driver parameter {f.name} must be a number, got {value!r}") from None
            if not math.isfinite(v):
                raise ParameterError(f"driver parameter {f.name} must be finite, got {value!r}")
            if f.name in self._NONNEG:
                if v < 0:
                    raise ParameterError(f"driver parameter {f.name} must be >= 0, got {value!r}")
            elif v <= 0:
                raise ParameterError(f"driver parameter {f.name} must be > 0, got {value!r}")
            object.__setattr__(self, f.name, v)

    @property
    def integral(self) -> bool:
        """True for the adaptive variant with integral action on the near-point error."""
        return self.K_i > 0.0

    def replace(self, **changes: Any) -> "DriverParams":
        """Return a copy with some fields changed (names checked)."""
        return from_mapping(type(self), {**dataclasses.asdict(self), **changes}, "driver")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "DriverParams":
        """Build from a mapping; unknown keys are rejected by name."""
        return from_mapping(cls, data, "driver")

    @classmethod
    def from_toml(cls, path: str | Path, table: str | None = None) -> "DriverParams":
        """Load from a TOML file (optionally one table of it)."""
        return cls.from_mapping(load_toml_table(path, table))


NOMINAL = DriverParams()
#: The adaptive driver of REFERENCE section 4 (K_i = 0.5 1/s).
INTEGRAL = DriverParams(K_i=0.5)


def driver_of(run) -> DriverParams:
    """The driver of a run profile (:class:`services.runtime.profile.RunProfile`): :data:`NOMINAL`
    with ``run.driver_overrides`` applied."""
    return NOMINAL.replace(**dict(run.driver_overrides)) if run.driver_overrides else NOMINAL
