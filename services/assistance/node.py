"""Assistance service: a registered assistance law evaluated step by step, with safety limits.

``python -m services.assistance.node --router EP [--rig R] [--profile run.toml]``

Two sources of the road, chosen by the run profile key ``[run] assist_source`` (told to the
operator at start-up, in the log and the ready line):

``"track"`` (default; simulated rigs)
    Every law of :mod:`services.laws` is affine in the vehicle-road state,
    ``command[k] = K @ x_vr[k] + g[k]`` (+ ``k_I xi[k]``, a law with integral action, run by
    :class:`services.lti.Integrator` as in the simulator); the node precomputes ``(K, g)`` with ``law.affine(ctx)``
    for the run from the profile's track (the same context the in-process simulator builds), then
    on each ``vehicle/state`` of step ``k`` publishes ``assist/command`` (step ``k``). Exact for
    simulation: the lockstep run reproduces the in-process co-simulation to rounding.
``"live"`` (lab rigs: the road comes from a simulator adapter)
    The law's trajectory generator runs online, sample by sample, on the curvature received on
    ``road/preview``. On each ``vehicle/state`` the node takes the ``road/preview`` of the same
    step (``round(header.sim_time / dt)`` equal to the state's ``step`` or its own sim time),
    else the latest one received; the curvature the generator reads ``preview`` s ahead is
    interpolated linearly in ``[curvature, curvatures_ahead]`` at the distances
    ``[0, preview_distances]`` [m] at ``speed * preview`` (``speed``: the state's, or
    ``run.speed`` if the state has none); a horizon beyond the farthest published distance is
    clamped to it, logged once as a warning naming the distance needed and counted once in
    health (``preview_clamped``). :meth:`SharedController.step` then gives the torque. Until
    the first ``road/preview`` the command is zero (``no_preview`` counted). Only
    :class:`~services.assistance.controller.SharedController` laws have a stepwise path; any
    other law falls back to the precomputed track path (warned: it follows the step index, not
    the car's position) if ``run.track`` loads, else start-up fails with an error naming
    ``run.assist_source``.

Step period: the node steps by ``run.dt``; over the first 50 ``vehicle/state`` steps it compares
the simulator's period (sim_time per step) with it and, beyond 5 %, warns once in the log (naming
``run.dt``, both periods and the value to set), counts ``dt_mismatch`` and reports it on
``safety/event`` (a lab whose ``[run] dt`` is not its simulator's step).

The logic is :class:`services.assistance.service_core.AssistCore` (no bus); this module wires it
to zenoh. Both publish ``assist/command`` with the torque after the cap and slew limit (:class:`Limits`),
its feedforward part (``alpha_ant Gamma_ref``) and the feedback rest (``torque - feedforward``).

Bounded in every path: a non-finite state is dropped by the subscriber, a non-finite law
value is replaced by zero, and the published torque is always within ``run.torque_cap`` and
changes by at most ``run.torque_slew * dt`` per step. A law with integral action (a 7-gain
``tuned`` schedule or gains file) integrates only samples whose published torque equalled the
command (no windup under the cap, the slew, the authority ramp or a condition's cap), keeps
``|k_I xi|`` within the cap, and is reset to 0 at every START_TRIAL and trial end, on a stale
``vehicle/state`` and after 0.5 s without one (``integrator_resets`` counted).

Conditions (``session/control``): a START_TRIAL that carries ``settings``
(``SessionControl.ConditionSettings``, :mod:`services.session.conditions`) applies that
condition at the trial start, bumplessly: the torque is multiplied by an authority factor that
ramps linearly to the condition's ``scale`` over ``run.swap_time`` s (0 for a manual trial:
once there, exactly 0.0 N m is published), the condition's ``torque_cap`` (never above
``run.torque_cap``) moves at the slew rate, and a condition that changes the law (``law``,
``alpha_ant``, ``alpha_comp``, ``gains``) has it built in a background thread and swapped in like
an identified model (blended over ``run.swap_time``; the authority ramps up once it is in). Bad
settings are logged, counted (``bad_conditions``), reported on ``safety/event`` and give
authority 0. ``--rest-between-trials`` (lab rigs): authority 0 until the first START_TRIAL and
ramp to 0 after each STOP_TRIAL; a START_TRIAL without settings (no plan) then runs the
profile's law at full authority for that trial. ``--condition-file FILE`` (a JSON condition table) applies a
condition from the start (simulated runs without a session). Without either, and without
settings in START_TRIAL, the profile's law runs at full authority as before.

Model swap: an ``ident/model`` message (``IdentifiedModel``, the identified feedforward model
itself, typed: :func:`services.identification.modelfile.from_message`; and/or ``driver`` /
``vehicle`` parameter maps) rebuilds the law in a background thread (the model becomes the law's
generator, handed over in memory, no file). Track source: the new ``(K, g)`` replaces the old one
blended linearly over ``run.swap_time`` seconds. Live source: the new controller's generator is
warm-started on the curvature samples received so far (up to
:data:`~services.assistance.service_core.HISTORY_S` s), so its
reference is the one it would have had running all along, then the old and new controllers'
torques are blended linearly over ``run.swap_time`` (no jump in the reference; both are
slew-limited from the published torque). A bad model is logged, counted (``bad_models``) and
reported on ``safety/event``, never fatal; swaps are counted (``model_swaps``).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

from schemas import assist_pb2, ident_pb2, safety_pb2, session_pb2, vehicle_pb2

from ..bus import keys
from ..errors import InputError
from ..runtime.service import Service, guarded_main, start
from .service_core import AssistCore, prebuild_laws


def _condition_file(path: str):
    """A :class:`~services.session.conditions.ConditionSettings` from a JSON condition table."""
    from ..session.conditions import parse_condition

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"--condition-file {path!r}: cannot read a JSON object: {exc}") from None
    if isinstance(data, dict):
        data = {k: v for k, v in data.items() if k != "name"}
    return parse_condition(data, f"--condition-file {path}").resolved(Path(path).resolve().parent)


def _add_args(p) -> None:
    p.add_argument("--rest-between-trials", action="store_true",
                   help="authority 0 until the first START_TRIAL and after each STOP_TRIAL (lab rigs)")
    p.add_argument("--condition-file", default=None,
                   help="JSON condition table applied from the start (services/session/conditions.py)")


def run(svc: Service) -> int:
    from ..session.conditions import from_message

    prof, rig, dt = svc.profile, svc.rig, svc.profile.dt
    args = svc.args
    cond0 = _condition_file(args.condition_file) if getattr(args, "condition_file", None) else None
    rest = bool(getattr(args, "rest_between_trials", False))
    p_cmd = svc.pub(keys.assist_command(rig), assist_pb2.AssistCommand)
    p_evt = svc.pub(keys.safety_event(rig), safety_pb2.SafetyEvent)

    def event(source: str, reason: str) -> None:
        p_evt.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.BAD_MESSAGE, source=source, reason=reason))

    core = AssistCore(prof, cond0, rest, rig=rig, count=svc.count, log=svc.log, event=event)
    svc.log.info("assist source: %s", core.mode)
    cmd = assist_pb2.AssistCommand()

    def on_state(msg, key, recv_ns) -> None:  # noqa: ARG001
        fields = core.step(msg)
        if fields is not None:
            cmd.torque, cmd.feedforward_torque, cmd.feedback_torque, cmd.model_id, cmd.model_version = fields
            cmd.step = msg.step
            p_cmd.put(cmd, sim_time=msg.step * dt)

    def worker(target, *a) -> None:
        threading.Thread(target=target, args=a, name=f"{target.__name__}-thread", daemon=True).start()

    def on_session(msg, key, recv_ns) -> None:  # noqa: ARG001
        C = session_pb2.SessionControl
        if msg.command == C.START_TRIAL and msg.HasField("settings"):
            label = f"{msg.condition or '?'}/t{msg.trial}"
            try:
                settings = from_message(msg.settings)
            except InputError as exc:
                core.reject_condition(label, exc)
                return
            gen = core.apply_condition(label, settings)
            if gen is not None:
                worker(core.build_condition, gen, settings, label)
        elif msg.command == C.START_TRIAL and rest:   # no settings: the condition is a label only
            core.start_trial(f"{msg.condition or '?'}/t{msg.trial}")
        elif msg.command in (C.STOP_TRIAL, C.SHUTDOWN) and rest:
            core.end_trial(C.Command.Name(msg.command))

    core.prebuilt.update(prebuild_laws(getattr(args, "profile", None), core.condition_law, svc.log))
    # what a condition's law needs to warm its generator (services.lti.first_order), imported now:
    # imported by the build thread at a trial's start, beside the 1 kHz steps holding the GIL, it
    # took longer than a 3 s trial and the condition's law never came in
    import scipy.signal  # noqa: F401
    svc.sub(keys.ident_model(rig), ident_pb2.IdentifiedModel, lambda msg, *_: worker(core.build_model, msg))
    svc.sub(keys.session_control(rig), session_pb2.SessionControl, on_session)
    if core.online:
        svc.sub(keys.road_preview(rig), vehicle_pb2.RoadPreview, lambda msg, *_: core.on_preview(msg))
    svc.sub(keys.vehicle_state(rig), vehicle_pb2.VehicleState, on_state)
    svc.ready(f"law={core.law.name} cap={prof.torque_cap} source={'live' if core.online else 'track'} "
              f"authority={core.gate.now:g}" + (" rest-between-trials" if rest else ""))
    svc.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    svc = start("assistance", argv, "Assistance service: a law evaluated stepwise, with safety limits.", _add_args)
    guarded_main(svc, run)
    return 0


if __name__ == "__main__":
    main()
