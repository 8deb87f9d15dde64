"""The assistance laws, built by name (the options of each are typed in :mod:`services.laws`).

``none``         no torque
``shared``       ``alpha_ant Gamma_ref + K (x_vr - x_ref)`` (paper)
``feedforward``  ``alpha_ant Gamma_ref`` only
``feedback``     ``K (x_vr - x_ref)`` only (same K and references)
``shared_tuned`` ``shared`` with the tuned preset for the simulated driver (README)
``rajamani``     classical steady-state feedforward ``alpha_ant Gamma_ss(rho)`` with the same
                 feedback ``K`` on ``x_vr - x_ss(rho)``
``tuned``        ``shared`` with the shipped schedule of ``ecopilot tune`` (:func:`.schedule.tuned_law`)

:func:`make_law` takes the run's context (``speed`` [m/s], ``dt`` [s], ``vehicle``, ``driver``,
``torque_cap`` [N m], ``torque_slew`` [N m/s]) and the law's options; an option the law does not
have is an error naming it and the valid ones. This room sits above :mod:`services.laws` and
:mod:`services.simulation`; nothing below imports it (no circle).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

from ..driver.params import NOMINAL, driver_of
from ..laws import NoAssist, SharedOptions, law_names, parse_law_options
from ..vehicle.params import LS2N, vehicle_of
from .controller import SharedController
from .design import DesignSpec, build_generator, design_gain, load_gains
from .generator import steady_state_generator
from .schedule import SCHEDULE_KIND, load_schedule, tuned_law

#: the run's context a builder receives besides the law's options
CONTEXT_KEYS = ("speed", "dt", "vehicle", "driver", "torque_cap", "torque_slew")


def _file_kind(path) -> str | None:
    import json

    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None  # load_gains reports the error
    return d.get("kind") if isinstance(d, dict) else None


def _spec_and_K(o: SharedOptions, speed, vp, dp):
    """The design spec (its ``alpha_ant`` the one the law applies) and the gain K (6,)."""
    model = {"generator": "model", "model": o.model} if o.model else {}
    if o.gains and _file_kind(o.gains) == SCHEDULE_KIND:
        sch = load_schedule(o.gains)
        speed = float(speed or sch.spec.speed)
        level = o.alpha_ant if o.alpha_ant is not None else sch.spec.alpha_ant
        return sch.spec_at(speed, level).replace(**model), sch.gains(speed, level)
    if o.gains:
        gf = load_gains(o.gains)
        alpha = {"alpha_ant": o.alpha_ant} if o.alpha_ant is not None else {}
        return gf.spec.replace(**model, **alpha), gf.K
    spec = DesignSpec.from_toml(o.design) if o.design else DesignSpec()
    changes = {k: v for k, v in (("speed", speed), ("alpha_ant", o.alpha_ant), ("alpha_comp", o.alpha_comp))
               if v is not None}
    spec = spec.replace(**{k: float(v) for k, v in changes.items()}, **model)
    return spec, design_gain(spec, vp, dp)


def _shared(kind: str, o: SharedOptions, speed=None, vehicle=None, driver=None, torque_cap=None,
            torque_slew=None, dt=None) -> SharedController:
    vp, dp = vehicle or LS2N, driver or NOMINAL
    spec, K = _spec_and_K(o, speed, vp, dp)
    if spec.generator == "model" and not spec.model and kind != "rajamani":
        logging.getLogger(__name__).info(
            "law %s: no model file, the generator is the default identified model (virtual driver alone on %s, "
            "order %d, %.1f m/s), identified once and cached as a model file under $ECOPILOT_CACHE or "
            "~/.cache/ecopilot/feedforward", kind, spec.model_track, spec.model_order, spec.speed)
    gen = steady_state_generator(vp, spec.speed) if kind == "rajamani" else build_generator(spec, vp, dp)
    return SharedController(K, gen, spec.alpha_ant, preview=spec.preview, ref_preview=spec.ref_preview,
                            feedforward=kind != "feedback", feedback=kind != "feedforward",
                            cap=float(torque_cap or 10.0), slew=float(torque_slew or 100.0), name=kind)


def _shared_tuned(o: SharedOptions, **ctx: Any) -> SharedController:
    """``shared`` with the tuned preset of the simulated driver (``presets/integral_tuned.toml``
    for a driver with integral action, ``presets/nominal_tuned.toml`` otherwise), unless a
    ``design`` or ``gains`` file is given."""
    if not o.design and not o.gains:
        name = "integral_tuned" if (ctx.get("driver") or NOMINAL).integral else "nominal_tuned"
        o = SharedOptions(o.alpha_ant, o.alpha_comp, o.gains, o.model,
                          str(Path(__file__).resolve().parent / "presets" / f"{name}.toml"))
    law = _shared("shared", o, **ctx)
    law.name = "shared_tuned"
    return law


#: registered law name -> builder ``(options record, **context) -> law``
BUILDERS: dict[str, Callable[..., Any]] = {
    "none": lambda o, **ctx: NoAssist(),
    "shared": lambda o, **ctx: _shared("shared", o, **ctx),
    "feedforward": lambda o, **ctx: _shared("feedforward", o, **ctx),
    "feedback": lambda o, **ctx: _shared("feedback", o, **ctx),
    "rajamani": lambda o, **ctx: _shared("rajamani", o, **ctx),
    "shared_tuned": _shared_tuned,
    "tuned": tuned_law,
}


def make_law(name: str, where: str = "law_options", **kwargs: Any):
    """Build the registered law ``name``.

    Parameters
    ----------
    name : a name of :func:`services.laws.law_names`.
    where : what the options came from, for the error message (``"profile run.law_options"``...).
    **kwargs : the run's context (:data:`CONTEXT_KEYS`) and the law's options (its record in
        :data:`services.laws.LAW_OPTIONS`); a ``None`` option is the law's default.

    Raises
    ------
    InputError
        An unknown law or option (named, with the valid ones) or a bad value.
    """
    ctx = {k: kwargs.pop(k) for k in CONTEXT_KEYS if k in kwargs}
    opts = parse_law_options(name, {k: v for k, v in kwargs.items() if v is not None}, where)
    return BUILDERS[name](opts, **ctx)



def law_of(run):
    """The law of a run profile (:class:`services.runtime.profile.RunProfile`): ``run.law`` with
    the run's context and ``run.law_options`` (an unknown option names the profile)."""
    opts = {"speed": run.speed, "dt": run.dt, "vehicle": vehicle_of(run), "driver": driver_of(run),
            "torque_cap": run.torque_cap, "torque_slew": run.torque_slew}
    opts.update(dict(run.law_options))
    return make_law(run.law, "profile run.law_options", **opts)


def scenario_of(run, track=None, scheme: str = "cosim"):
    """The in-process :class:`services.simulation.Scenario` a run profile reproduces (its driver
    delay, remnant, wind, limits and law); ``track`` defaults to the profile's."""
    from ..simulation import Scenario

    track = track if track is not None else run.track_obj()
    return Scenario(track=track, speed=run.speed, dt=run.dt, duration=run.duration,
                    vehicle=vehicle_of(run), driver=driver_of(run), assist=law_of(run),
                    delay=run.delay, scheme=scheme, torque_cap=run.torque_cap,
                    torque_slew=run.torque_slew, wind=run.wind, remnant_rms=run.remnant_rms,
                    remnant_cutoff_hz=run.remnant_cutoff_hz, seed=run.seed)


__all__ = ["BUILDERS", "CONTEXT_KEYS", "law_names", "law_of", "make_law", "scenario_of"]
