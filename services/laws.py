"""Assistance laws: the interface every law implements and the typed options of each (ground floor).

Every law of the paper is affine in the vehicle-road state at each sample::

    Gamma_a_command[k] = K @ x_vr[k] + g[k]

with ``K`` a (6,) gain on ``x_vr = [beta, r, psi_L, y_L, delta_d, delta_d_dot]`` and ``g`` a
sequence known before the run (the feedforward ``alpha_ant Gamma_ref`` minus ``K x_ref``). A law
implements :meth:`AssistanceLaw.affine`; the simulator then applies the torque cap and slew limit.

This module imports nothing of the project but :mod:`services.errors`: the simulator
(:mod:`services.simulation.core`) and the assistance room both depend on it, never the reverse.
It declares, per registered law name, the frozen dataclass of its options (:data:`LAW_OPTIONS`),
so a profile, a plan or the CLI is checked (:func:`parse_law_options`) without building a law.
The laws themselves are built by :func:`services.assistance.laws.make_law` (that room owns the
builders; a test checks both tables name the same laws).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol

import numpy as np

from .errors import InputError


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
class IntegralPart:
    """The controller state of a law: ``k_I xi[k]`` added to the command, with
    ``xi[k+1] = xi[k] + dt (x_vr[k][state] - ref[k])`` integrated only while the command is not
    limited and clamped to ``|k_I xi| <= cap`` (:class:`services.lti.Integrator`, the one
    implementation); ``xi[0] = 0``.

    Attributes
    ----------
    k_I : integral gain [N m / (m s)].
    ref : (N,) the reference of the integrated state [m] (``y_L_ref``).
    state : index in ``x_vr`` of the integrated state (3 = ``y_L``).
    """

    k_I: float
    ref: np.ndarray
    state: int = 3


@dataclass(frozen=True)
class AffineLaw:
    """``command[k] = K @ x_vr[k] + g[k]`` (+ ``k_I xi[k]`` with an ``integral`` part); ``parts``
    names known signals to record (for instance ``feedforward_torque`` and the references
    ``ref_<state>``), each (N,)."""

    K: np.ndarray
    g: np.ndarray
    parts: dict[str, np.ndarray] = field(default_factory=dict)
    integral: IntegralPart | None = None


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


def _check_unit(obj: Any, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
            raise InputError(f"law option {name} = {v!r} must be a number in [0, 1]")
        object.__setattr__(obj, name, float(v))


def _check_path(obj: Any, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if v in (None, ""):
            object.__setattr__(obj, name, None)
        elif isinstance(v, str) or hasattr(v, "__fspath__"):
            object.__setattr__(obj, name, str(v))
        else:
            raise InputError(f"law option {name} = {v!r} must be a file path")


@dataclass(frozen=True)
class NoOptions:
    """``none``: no options."""


@dataclass(frozen=True)
class SharedOptions:
    """Options of ``shared``, ``shared_tuned``, ``feedforward``, ``feedback`` and ``rajamani``.

    Attributes
    ----------
    alpha_ant : float or None
        Feedforward share of ``Gamma_ref`` in [0, 1] [-]; None = the design's (or the schedule's).
    alpha_comp : float or None
        Design sharing level in [0, 1] [-]; None = the design's (ignored with a ``gains`` file).
    gains : str or None
        Gains file (``ecopilot design --gains``) or schedule (``ecopilot schedule``), interpolated at
        the run's speed and ``alpha_ant``; None = synthesise at start-up (about 1 s, memoised).
    model : str or None
        Identified feedforward model file: the generator (``rajamani`` keeps its steady-state one).
    design : str or None
        Design TOML (weights, preview, consistency...); ``shared_tuned``: None = the tuned preset.
    """

    alpha_ant: float | None = None
    alpha_comp: float | None = None
    gains: str | None = None
    model: str | None = None
    design: str | None = None

    def __post_init__(self) -> None:
        _check_unit(self, "alpha_ant", "alpha_comp")
        _check_path(self, "gains", "model", "design")


@dataclass(frozen=True)
class TunedOptions:
    """Options of ``tuned`` (the schedule sets the sharing level and previews).

    Attributes
    ----------
    gains : str or None
        A tuned schedule file (``ecopilot tune``); None = the shipped one of the simulated driver.
    """

    gains: str | None = None

    def __post_init__(self) -> None:
        _check_path(self, "gains")


#: registered law name -> the frozen dataclass of its options
LAW_OPTIONS: dict[str, type] = {
    "none": NoOptions, "shared": SharedOptions, "shared_tuned": SharedOptions, "feedforward": SharedOptions,
    "feedback": SharedOptions, "rajamani": SharedOptions, "tuned": TunedOptions,
}


def law_names() -> list[str]:
    """The registered law names, sorted."""
    return sorted(LAW_OPTIONS)


def check_law(name: Any, where: str = "law") -> str:
    """``name`` if it is a registered law, else an :class:`InputError` listing the known ones."""
    if name not in LAW_OPTIONS:
        raise InputError(f"{where}: unknown law {name!r}; known: {', '.join(law_names())}")
    return name


def parse_law_options(law: str, options: Mapping[str, Any] | None = None, where: str = "law_options"):
    """The typed options record of ``law`` from a mapping (a profile table, a plan, the CLI).

    Raises
    ------
    InputError
        An unknown law, an unknown (misspelt) option naming it and the valid ones, or a bad value.
    """
    cls = LAW_OPTIONS[check_law(law, where)]
    options = dict(options or {})
    valid = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise InputError(f"{where}: unknown option(s) {', '.join(map(repr, unknown))} of law {law!r}; valid: "
                         f"{', '.join(valid) or '(none)'}")
    try:
        return cls(**options)
    except InputError as exc:
        raise InputError(f"{where}: {exc} (law {law!r})") from None


def check_run_law(run: Mapping[str, Any], where: str = "profile") -> None:
    """Check the ``law`` and ``law_options`` of a profile's ``[run]`` table (what ``ecopilot up``
    does before it starts anything); an :class:`InputError` names the bad law or option."""
    if not isinstance(run, Mapping):
        return  # the run profile's own parser reports it
    law = check_law(run.get("law", "none"), f"{where} run.law")
    opts = run.get("law_options", {})
    if not isinstance(opts, Mapping):
        raise InputError(f"{where} run.law_options must be a table, got {opts!r}")
    parse_law_options(law, opts, f"{where} run.law_options")


__all__ = ["AffineLaw", "IntegralPart", "AssistanceLaw", "LAW_OPTIONS", "LawContext", "NoAssist", "NoOptions", "SharedOptions",
           "TunedOptions", "check_law", "check_run_law", "law_names", "parse_law_options"]
