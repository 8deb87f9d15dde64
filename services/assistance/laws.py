"""Assistance laws of this room, registered with :func:`services.simulation.laws.register_law`.

``shared``       ``alpha_ant Gamma_ref + K (x_vr - x_ref)`` (paper)
``feedforward``  ``alpha_ant Gamma_ref`` only
``feedback``     ``K (x_vr - x_ref)`` only (same K and references)
``shared_tuned`` ``shared`` with the tuned preset for the simulated driver (README)
``rajamani``     classical steady-state feedforward ``alpha_ant Gamma_ss(rho)`` with the same
                 feedback ``K`` on ``x_vr - x_ss(rho)``

Every factory takes keyword options (unknown ones ignored): ``speed`` [m/s], ``alpha_ant``,
``alpha_comp``, ``vehicle``, ``driver`` (the parameters the design model uses; default those
of the simulated driver when the simulator passes them), ``gains`` (a gains file from
``ecopilot design --gains`` or a schedule from ``ecopilot schedule``, interpolated at ``speed``
and ``alpha_ant``; no synthesis then), ``model`` (an identified feedforward model
file, the generator), ``design`` (a design TOML: weights, preview, consistency...). Without
``gains`` the gain is synthesised at start-up (about 1 s, memoised in-process).
"""

from __future__ import annotations

from typing import Any

from ..driver.params import NOMINAL
from ..simulation.laws import register_law
from ..vehicle.params import LS2N
from .controller import SharedController
from .design import DesignSpec, build_generator, cached_design, load_gains
from .generator import steady_state_generator
from .schedule import SCHEDULE_KIND, load_schedule


def _file_kind(path) -> str | None:
    import json
    from pathlib import Path

    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None  # load_gains reports the error
    return d.get("kind") if isinstance(d, dict) else None


def _spec_and_K(opts: dict[str, Any]):
    vp = opts.get("vehicle") or LS2N
    dp = opts.get("driver") or NOMINAL
    gains = opts.get("gains")
    if gains:
        if _file_kind(gains) == SCHEDULE_KIND:
            sch = load_schedule(gains)
            speed = float(opts.get("speed") or sch.spec.speed)
            level = float(opts["alpha_ant"]) if opts.get("alpha_ant") is not None else sch.spec.alpha_ant
            spec = sch.spec_at(speed, level)
            if opts.get("model"):
                spec = spec.replace(generator="model", model=str(opts["model"]))
            return spec, sch.gains(speed, level), vp, dp
        gf = load_gains(gains)
        spec = gf.spec
        if opts.get("model"):
            spec = spec.replace(generator="model", model=str(opts["model"]))
        return spec, gf.K, vp, dp
    spec = DesignSpec.from_toml(opts["design"]) if opts.get("design") else DesignSpec()
    changes: dict[str, Any] = {}
    for key in ("speed", "alpha_ant", "alpha_comp"):
        if opts.get(key) is not None:
            changes[key] = float(opts[key])
    if opts.get("model"):
        changes.update(generator="model", model=str(opts["model"]))
    spec = spec.replace(**changes) if changes else spec
    d = cached_design(spec, vp, dp)
    return spec, d.K, vp, dp


def _make(kind: str, **opts: Any) -> SharedController:
    spec, K, vp, dp = _spec_and_K(opts)
    alpha_ant = float(opts["alpha_ant"]) if opts.get("alpha_ant") is not None else spec.alpha_ant
    cap = float(opts.get("torque_cap") or 10.0)
    slew = float(opts.get("torque_slew") or 100.0)
    if kind == "rajamani":
        gen = steady_state_generator(vp, spec.speed)
        return SharedController(K, gen, alpha_ant, preview=spec.preview, ref_preview=spec.ref_preview, cap=cap,
                                slew=slew, name="rajamani")
    gen = build_generator(spec, vp, dp)
    return SharedController(K, gen, alpha_ant, preview=spec.preview, ref_preview=spec.ref_preview,
                            feedforward=kind != "feedback",
                            feedback=kind != "feedforward", cap=cap, slew=slew, name=kind)


def shared_tuned(**opts: Any) -> SharedController:
    """``shared`` with the tuned preset of the simulated driver (``presets/integral_tuned.toml``
    for a driver with integral action, ``presets/nominal_tuned.toml`` otherwise), unless a
    ``design`` or ``gains`` file is given."""
    from pathlib import Path

    if not opts.get("design") and not opts.get("gains"):
        dp = opts.get("driver") or NOMINAL
        name = "integral_tuned" if dp.integral else "nominal_tuned"
        opts = {**opts, "design": str(Path(__file__).resolve().parent / "presets" / f"{name}.toml")}
    law = _make("shared", **opts)
    law.name = "shared_tuned"
    return law


def shared(**opts: Any) -> SharedController:
    return _make("shared", **opts)


def feedforward(**opts: Any) -> SharedController:
    return _make("feedforward", **opts)


def feedback(**opts: Any) -> SharedController:
    return _make("feedback", **opts)


def rajamani(**opts: Any) -> SharedController:
    return _make("rajamani", **opts)


register_law("shared", shared)
register_law("feedforward", feedforward)
register_law("feedback", feedback)
register_law("rajamani", rajamani)
register_law("shared_tuned", shared_tuned)

from .schedule import tuned_law  # noqa: E402  (the shipped schedules of `ecopilot tune`)

register_law("tuned", tuned_law)
