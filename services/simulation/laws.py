"""Assistance laws as the in-process simulator sees them.

Every law of the paper is affine in the vehicle-road state at each sample::

    Gamma_a_command[k] = K @ x_vr[k] + g[k]

with ``K`` a (6,) gain on ``x_vr = [beta, r, psi_L, y_L, delta_d, delta_d_dot]`` and ``g`` a
sequence known before the run (the feedforward ``alpha_ant Gamma_ref`` minus ``K x_ref``,
both produced by a trajectory generator run on the curvature). A law implements
:meth:`AssistanceLaw.affine`; the simulator then applies the torque cap and slew limit.

Laws other rooms provide register themselves by name with :func:`register_law`; the
built-in one here is ``none``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class LawContext:
    """What a law may know before the run.

    Attributes
    ----------
    t : (N,) sample times [s]; ``s`` (N,) path distance [m]; ``curvature`` (N,) at the vehicle [1/m].
    track : the :class:`services.road.tracks.Track` (for previewed curvature ``track.curvature_at``).
    speed : [m/s]; ``dt`` : [s].
    vehicle, driver : parameter dataclasses of the simulated vehicle and driver.
    """

    t: np.ndarray
    s: np.ndarray
    curvature: np.ndarray
    track: Any
    speed: float
    dt: float
    vehicle: Any
    driver: Any


@dataclass(frozen=True)
class AffineLaw:
    """``command[k] = K @ x_vr[k] + g[k]``; ``parts`` names known signals to record
    (for instance ``feedforward_torque`` and the references ``ref_<state>``), each (N,)."""

    K: np.ndarray
    g: np.ndarray
    parts: dict[str, np.ndarray] = field(default_factory=dict)


class AssistanceLaw(Protocol):
    name: str

    def affine(self, ctx: LawContext) -> AffineLaw: ...


@dataclass(frozen=True)
class NoAssist:
    """No assistance torque."""

    name: str = "none"

    def affine(self, ctx: LawContext) -> AffineLaw:
        n = ctx.t.size
        return AffineLaw(K=np.zeros(6), g=np.zeros(n), parts={"feedforward_torque": np.zeros(n)})


_REGISTRY: dict[str, Callable[..., AssistanceLaw]] = {"none": lambda **kw: NoAssist()}


def register_law(name: str, factory: Callable[..., AssistanceLaw]) -> None:
    """Make a law available by name to ``ecopilot simulate --assist NAME``.

    ``factory(**options)`` receives the CLI options (speed, alpha_ant, alpha_comp, gains,
    model paths...) and returns an :class:`AssistanceLaw`.
    """
    _REGISTRY[name] = factory


def law_names() -> list[str]:
    _load_providers()
    return sorted(_REGISTRY)


def make_law(name: str, **options: Any) -> AssistanceLaw:
    """Build a registered law by name."""
    _load_providers()
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise InputError(f"assist: unknown law {name!r}; known: {', '.join(sorted(_REGISTRY))}") from None
    return factory(**options)


def _load_providers() -> None:
    """Import the rooms that register laws (the assistance room), if present."""
    import importlib

    try:
        importlib.import_module("services.assistance.laws")
    except ModuleNotFoundError as exc:
        if exc.name not in ("services.assistance.laws",):
            raise
