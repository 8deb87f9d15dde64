"""Assistance service: a registered assistance law evaluated step by step, with safety limits.

``python -m services.assistance.node --router EP [--rig R] [--profile run.toml]``

Two sources of the road, chosen by the run profile key ``[run] assist_source`` (told to the
operator at start-up, in the log and the ready line):

``"track"`` (default; simulated rigs)
    Every law of :mod:`services.laws` is affine in the vehicle-road state,
    ``command[k] = K @ x_vr[k] + g[k]``; the node precomputes ``(K, g)`` with ``law.affine(ctx)``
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

Both publish ``assist/command`` with the torque after the cap and slew limit (:class:`Limits`),
its feedforward part (``alpha_ant Gamma_ref``) and the feedback rest (``torque - feedforward``).

Bounded in every path: a non-finite state is dropped by the subscriber, a non-finite law
value is replaced by zero, and the published torque is always within ``run.torque_cap`` and
changes by at most ``run.torque_slew * dt`` per step.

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
ramp to 0 after each STOP_TRIAL. ``--condition-file FILE`` (a JSON condition table) applies a
condition from the start (simulated runs without a session). Without either, and without
settings in START_TRIAL, the profile's law runs at full authority as before.

Model swap: an ``ident/model`` message whose ``model_json`` is a JSON object with any of
``{"driver": {DriverParams fields}, "vehicle": {...}, "law": name, "law_options": {...},
"model_doc": {model file}}`` (what the identification service publishes), or a bare
identified feedforward model document (``kind = "ecopilot.feedforward"``, the JSON model file of
:mod:`services.identification.modelfile`), rebuilds the law in a background thread (the
model becomes the law's generator). Track source: the new ``(K, g)`` replaces the old one
blended linearly over ``run.swap_time`` seconds. Live source: the new controller's generator is
warm-started on the curvature samples received so far (up to :data:`HISTORY_S` s), so its
reference is the one it would have had running all along, then the old and new controllers'
torques are blended linearly over ``run.swap_time`` (no jump in the reference; both are
slew-limited from the published torque). A bad model is logged, counted (``bad_models``) and
reported on ``safety/event``, never fatal; swaps are counted (``model_swaps``).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from schemas import assist_pb2, ident_pb2, safety_pb2, session_pb2, vehicle_pb2

from ..bus import keys
from ..errors import InputError
from ..runtime.service import Service, guarded_main, start
from ..lti import Limits
from ..laws import LawContext
from .laws import make_law

KEEP = 8
#: [s] curvature history kept in live mode to warm-start a swapped-in generator
HISTORY_S = 30.0
#: identified feedforward model file kind (``services.identification.modelfile.KIND``)
MODEL_KIND = "ecopilot.feedforward"


def preview_curvature(curvature: float, distances, ahead, distance: float) -> tuple[float, bool]:
    """Curvature [1/m] at ``distance`` [m] ahead, interpolated linearly in a ``road/preview``.

    The points are ``(0, curvature)`` and ``(distances[i], ahead[i])`` (pairs with a non-finite
    value or a distance <= 0 are skipped; the distances need not be sorted). Returns
    ``(rho, clamped)``: ``clamped`` is True when ``distance`` lies beyond the farthest point
    (then ``rho`` is that point's curvature). A negative ``distance`` reads the curvature now.
    """
    pts = sorted((float(d), float(c)) for d, c in zip(distances, ahead)
                 if math.isfinite(d) and math.isfinite(c) and d > 0.0)
    x0, y0 = 0.0, float(curvature)
    if not (distance > 0.0):
        return y0, False
    for d, c in pts:
        if distance <= d:
            return y0 + (c - y0) * (distance - x0) / (d - x0), False
        x0, y0 = d, c
    return y0, True


def law_context(prof, track, vehicle=None, driver=None, n: int | None = None) -> LawContext:
    """The :class:`LawContext` of the in-process simulator for this run (``n`` steps)."""
    n = prof.steps(track) if n is None else n
    t = np.arange(n + 1) * prof.dt
    s = prof.speed * t
    rho = track.curvature_at(s)
    return LawContext(t=t[:n], s=s[:n], curvature=rho[:n], track=track, speed=float(prof.speed),
                      dt=float(prof.dt), vehicle=vehicle or prof.vehicle_params(),
                      driver=driver or prof.driver_params())


class Evaluator:
    """``(K, g, ff)`` of a law over ``n`` steps, with a bumpless blend to a new one."""

    def __init__(self, K, g, ff, model_id: str = "builtin", version: int = 0) -> None:
        self.K, self.g, self.ff = K, g, ff
        self._fast = self._compile(K, g, ff)
        self.model_id, self.version = model_id, version
        self.old = None
        self._old_fast = None
        self.blend_from = 0
        self.blend_steps = 1

    @staticmethod
    def from_law(law, ctx):
        aff = law.affine(ctx)
        n = ctx.t.size
        K = np.asarray(aff.K, dtype=float).reshape(6)
        g = np.asarray(aff.g, dtype=float).reshape(n)
        ff = np.asarray(aff.parts.get("feedforward_torque", np.zeros(n)), dtype=float).reshape(n)
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(g)) and np.all(np.isfinite(ff))):
            raise InputError(f"law {getattr(law, 'name', law)!r}: non-finite gains or feedforward")
        return K, g, ff

    @staticmethod
    def _compile(K, g, ff):
        """``(K @ x as Python code, g list, ff list)``: no numpy on the per-step path."""
        from ..lti import affine, state_names, unpack

        dot = affine([(np.asarray(K, dtype=float).reshape(6), state_names(6))], ["x"], prelude=[unpack(6)],
                     scalar=True, name="assist_gain")
        return dot, np.asarray(g, dtype=float).tolist(), np.asarray(ff, dtype=float).tolist()

    def swap(self, K, g, ff, model_id: str, version: int, at: int, steps: int) -> None:
        self.old = (self.K, self.g, self.ff)
        self._old_fast = self._fast
        self._fast = self._compile(K, g, ff)
        self.K, self.g, self.ff = K, g, ff
        self.model_id, self.version = model_id, version
        self.blend_from, self.blend_steps = at, max(int(steps), 1)

    def __call__(self, k: int, x) -> tuple[float, float]:
        """Unlimited command and its feedforward part at step ``k`` (``x``: 6 floats)."""
        dot, g, ffs = self._fast
        i = min(k, len(g) - 1)
        c = dot(x) + g[i]
        ff = ffs[i]
        if self.old is not None:
            w = (k - self.blend_from) / self.blend_steps
            if w >= 1.0:
                self.old = None
                self._old_fast = None
            else:
                w = max(w, 0.0)
                dot_o, go, ffo = self._old_fast
                c = (1.0 - w) * (dot_o(x) + go[i]) + w * c
                ff = (1.0 - w) * ffo[i] + w * ff
        return c, ff


class OnlineEvaluator:
    """A :class:`SharedController` stepped online, with a bumpless swap to a new one.

    ``__call__(x, rho_p, rho_r, prev)`` -> ``(torque, feedforward)``: the controller's bounded
    torque [N m] (slew-limited from ``prev``, the torque published last) and its feedforward
    part. The curvature samples seen are kept (``HISTORY_S`` s) to warm-start a new controller.
    """

    def __init__(self, ctrl, dt: float, model_id: str, version: int = 0) -> None:
        ctrl.reset(dt)
        self.ctrl, self.dt = ctrl, float(dt)
        self.model_id, self.version = model_id, version
        self.two = ctrl.ref_preview != ctrl.preview
        self.samples = 0
        self.hist: deque = deque(maxlen=max(int(round(HISTORY_S / dt)), 10))   # (sample, rho_p, rho_r)
        self.lock = threading.Lock()          # guards hist (read by the builder thread)
        self.old = None
        self.blend_from = 0
        self.blend_steps = 1

    def snapshot(self) -> list:
        with self.lock:
            return list(self.hist)

    def warm(self, ctrl, hist: list) -> int:
        """Reset ``ctrl`` and run its generator over ``hist``; returns the last sample number fed."""
        ctrl.reset(self.dt)
        if hist:
            ctrl.advance([h[1] for h in hist], [h[2] for h in hist] if ctrl.ref_preview != ctrl.preview else None)
        return hist[-1][0] if hist else 0

    def swap(self, ctrl, fed_to: int, model_id: str, version: int, steps: int) -> None:
        """Swap in ``ctrl`` (warm-started up to sample ``fed_to``), blended over ``steps`` samples."""
        with self.lock:
            rest = [h for h in self.hist if h[0] > fed_to]
        if rest:
            ctrl.advance([h[1] for h in rest], [h[2] for h in rest] if ctrl.ref_preview != ctrl.preview else None)
        ctrl.take_over(self.ctrl, max(int(steps), 1) * self.dt)   # references: value, slope, curvature matched
        self.old = self.ctrl
        self.ctrl = ctrl
        self.model_id, self.version = model_id, version
        self.blend_from, self.blend_steps = self.samples, max(int(steps), 1)

    def __call__(self, x, rho_p: float, rho_r: float, prev: float) -> tuple[float, float]:
        self.samples += 1
        with self.lock:
            self.hist.append((self.samples, rho_p, rho_r))
        ctrl = self.ctrl
        ctrl.set_last_torque(prev)
        a = ctrl.step(x, rho_p, rho_r if ctrl.ref_preview != ctrl.preview else None)
        ff = ctrl.last_feedforward
        if self.old is not None:
            w = (self.samples - self.blend_from) / self.blend_steps
            if w >= 1.0:
                self.old = None
            else:
                o = self.old
                o.set_last_torque(prev)
                ao = o.step(x, rho_p, rho_r if o.ref_preview != o.preview else None)
                a = (1.0 - w) * ao + w * a
                ff = (1.0 - w) * o.last_feedforward + w * ff
        return a, ff


class AuthorityGate:
    """Authority factor on the law's torque, ramped linearly to a target (bumpless conditions).

    Parameters
    ----------
    scale : float
        Initial factor in [0, 1] [-].
    ramp_s : float
        [s] time of a full 0 -> 1 ramp.
    """

    def __init__(self, scale: float = 1.0, ramp_s: float = 1.0) -> None:
        self.now = self.target = float(scale)
        self.ramp_s = max(float(ramp_s), 1e-9)

    def step(self, dt: float) -> float:
        """Advance by ``dt`` [s]; returns the factor of this step (exactly the target once reached)."""
        d = self.target - self.now
        inc = dt / self.ramp_s
        self.now = self.target if abs(d) <= inc else self.now + math.copysign(inc, d)
        return self.now

    def apply(self, torque: float, scale: float) -> float:
        """``scale * torque`` [N m]; exactly 0.0 for a zero factor (also for a non-finite torque)."""
        if scale == 0.0:
            return 0.0
        return scale * torque if scale != 1.0 else torque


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


def _prebuild(svc, condition_law) -> dict:
    """Laws of the conditions of the plan named in the profile's ``[session] plan`` that change
    the law (built before the service is ready, so a trial start does not wait for a synthesis).
    A condition that fails is logged and left to fail again, visibly, at its trial start."""
    from ..session.plan import load_plan
    from ..tomlio import read_toml

    path = getattr(svc.args, "profile", None)
    if not path:
        return {}
    try:
        sess = read_toml(path, "profile").get("session", {})
        plan_path = sess.get("plan") if isinstance(sess, dict) else None
        if not plan_path:
            return {}
        pp = Path(plan_path)
        if not pp.is_absolute() and not pp.exists():
            pp = Path(path).resolve().parent.parent / pp
        plan = load_plan(pp)
    except InputError as exc:
        svc.log.warning("cannot read the profile's [session] plan to prebuild condition laws: %s", exc)
        return {}
    out: dict = {}
    for c in plan.conditions:
        try:
            s = c.settings.resolved(Path(plan.source).resolve().parent)
            if not s.rebuilds_law or s.law_key() in out:
                continue
            t0 = time.monotonic()
            out[s.law_key()] = condition_law(s)
            svc.log.info("prebuilt the law of condition %s in %.2f s", c.name, time.monotonic() - t0)
        except Exception as exc:  # noqa: BLE001
            svc.log.warning("condition %s of %s: law not prebuilt: %s", c.name, plan.source, exc)
    return out


def _add_args(p) -> None:
    p.add_argument("--rest-between-trials", action="store_true",
                   help="authority 0 until the first START_TRIAL and after each STOP_TRIAL (lab rigs)")
    p.add_argument("--condition-file", default=None,
                   help="JSON condition table applied from the start (services/session/conditions.py)")


def _track_or_none(prof):
    """``(track, None)`` if ``run.track`` loads, else ``(None, the reason)``."""
    if not str(prof.track).strip():
        return None, "run.track is empty"
    try:
        return prof.track_obj(), None
    except InputError as exc:
        return None, str(exc)


def run(svc: Service) -> int:
    from .controller import SharedController

    prof = svc.profile
    rig = svc.rig
    dt = prof.dt
    source = prof.assist_source
    from ..session.conditions import from_message

    args = svc.args
    cond0 = _condition_file(args.condition_file) if getattr(args, "condition_file", None) else None
    rest = bool(getattr(args, "rest_between_trials", False))

    def condition_law(settings):
        """The law of a condition (the profile's law with the condition's options)."""
        opts = {"speed": prof.speed, "dt": dt, "vehicle": prof.vehicle_params(), "driver": prof.driver_params(),
                "torque_cap": prof.torque_cap, "torque_slew": prof.torque_slew, **dict(prof.law_options),
                **settings.law_options()}
        if settings.gains and settings.gains_sha256:
            import hashlib

            try:
                sha = hashlib.sha256(Path(settings.gains).read_bytes()).hexdigest()
            except OSError as exc:
                raise InputError(f"condition gains {settings.gains!r}: {exc}") from None
            if sha != settings.gains_sha256:
                raise InputError(f"condition gains {settings.gains!r}: sha256 {sha[:12]} differs from the "
                                 f"session's {settings.gains_sha256[:12]} (another file on this host)")
        return make_law(settings.law or prof.law, "condition law options", **opts)

    law = condition_law(cond0) if cond0 is not None and cond0.rebuilds_law else prof.make_law()
    online = source == "live" and isinstance(law, SharedController)
    track = n = ev = None
    if not online:
        track, why = _track_or_none(prof)
        if track is None:
            raise InputError(f"profile run.assist_source = {source!r}: law {law.name!r} has no stepwise path "
                             f"(not a SharedController) and needs the run's track, which is not known: {why}")
        n = prof.steps(track)
        ev = Evaluator(*Evaluator.from_law(law, law_context(prof, track, n=n)), model_id=f"law:{law.name}")
        if source == "live":
            svc.log.warning("assist source 'live' requested, but law %r has no stepwise path: falling back to the "
                            "law precomputed on track %r by step index (it does not follow road/preview)",
                            law.name, prof.track)
            mode = f"track-fallback (law {law.name} precomputed on {prof.track})"
        else:
            mode = f"track (law precomputed on {prof.track}, {n} steps)"
    else:
        ev = OnlineEvaluator(law, dt, model_id=f"law:{law.name}")
        mode = (f"live (generator online on road/preview, preview {law.preview:g} s"
                + (f", references {law.ref_preview:g} s" if law.ref_preview != law.preview else "") + ")")
    svc.log.info("assist source: %s", mode)
    limits = Limits(prof.torque_cap, prof.torque_slew)
    gate = AuthorityGate(cond0.scale if cond0 is not None else (0.0 if rest else 1.0), prof.swap_time)
    cond = {"cap": prof.torque_cap, "cap_target": prof.torque_cap, "key": cond0.law_key() if cond0 else (),
            "in_trial": False, "label": "initial", "gen": 0}
    if cond0 is not None and cond0.torque_cap is not None:
        cond["cap"] = cond["cap_target"] = min(cond0.torque_cap, prof.torque_cap)
    pending_cond: list = []   # (generation, law item, settings): a condition's law waiting for the next step
    prebuilt: dict = {}       # law_key -> law of the plan's conditions, built before ready
    p_cmd = svc.pub(keys.assist_command(rig), assist_pb2.AssistCommand)
    p_evt = svc.pub(keys.safety_event(rig), safety_pb2.SafetyEvent)
    lock = threading.Lock()
    st = {"prev": 0.0, "last_step": -1, "clamp_warned": False, "no_preview_warned": False}
    sent: dict[int, tuple] = {}   # step -> the fields published (a re-published state gets the same answer)
    pending: list = []   # a swapped-in model waiting for the next step
    cmd = assist_pb2.AssistCommand()
    previews: dict[int, object] = {}   # step (round(sim_time / dt)) -> RoadPreview (live)
    latest = {"pv": None}

    def on_preview(msg, key, recv_ns) -> None:  # noqa: ARG001
        k = int(round(msg.header.sim_time / dt))
        with lock:
            previews[k] = msg
            latest["pv"] = msg
            if len(previews) > 4 * KEEP:
                for old in sorted(previews)[:-KEEP]:
                    del previews[old]

    def live_curvature(msg) -> tuple[float, float] | None:
        """``(rho_preview, rho_ref)`` for this state from the matching or latest road/preview."""
        pv = previews.get(msg.step)
        if pv is None:
            pv = previews.get(int(round(msg.header.sim_time / dt)))
        if pv is None:
            pv = latest["pv"]
            if pv is None:
                return None
            svc.count("preview_latest")
        v = msg.speed if (math.isfinite(msg.speed) and msg.speed > 0.0) else prof.speed
        ctrl = ev.ctrl
        out = []
        for T in (ctrl.preview, ctrl.ref_preview):
            d = v * T
            rho, clamped = preview_curvature(pv.curvature, pv.preview_distances, pv.curvatures_ahead, d)
            if clamped and not st["clamp_warned"]:
                st["clamp_warned"] = True
                svc.count("preview_clamped")
                far = max([x for x in pv.preview_distances if math.isfinite(x)] or [0.0])
                svc.log.warning("road/preview reaches %.2f m but the generator reads %.2f s ahead = %.2f m at "
                                "%.2f m/s: clamped to the farthest curvature; publish a preview distance >= %.2f m",
                                far, T, d, v, d)
            out.append(rho)
        return out[0], out[1]

    def on_state(msg, key, recv_ns) -> None:  # noqa: ARG001
        k = msg.step
        with lock:
            if k in sent:          # re-published step: same answer
                cmd.torque, cmd.feedforward_torque, cmd.feedback_torque, cmd.model_id, cmd.model_version = sent[k]
                cmd.step = k
                p_cmd.put(cmd, sim_time=k * dt)
                svc.count("repeats")
                return
            if k < st["last_step"]:
                svc.count("stale_states")
                return
            if pending:
                item = pending.pop()
                pending.clear()
                steps = round(prof.swap_time / dt)
                if online:
                    ctrl, fed_to, mid, ver = item
                    ev.swap(ctrl, fed_to, mid, ver, steps=steps)
                else:
                    K, g, ff, mid, ver = item
                    ev.swap(K, g, ff, mid, ver, at=k, steps=steps)
                svc.count("model_swaps")
                svc.log.info("swapped in model %s v%d at step %d (blend %.2f s)", mid, ver, k, prof.swap_time)
            if pending_cond:
                gen, item, settings = pending_cond.pop()
                pending_cond.clear()
                if gen == cond["gen"]:      # still the condition in force
                    steps = round(prof.swap_time / dt)
                    if online:
                        ctrl, fed_to, mid, ver = item
                        ev.swap(ctrl, fed_to, mid, ver, steps=steps)
                    else:
                        K, g, ff, mid, ver = item
                        ev.swap(K, g, ff, mid, ver, at=k, steps=steps)
                    cond["key"] = settings.law_key()
                    gate.target = settings.scale
                    svc.count("condition_laws")
                    svc.log.info("condition %s: law %s in at step %d, authority -> %g", cond["label"], mid, k,
                                 settings.scale)
            x = (msg.slip_angle, msg.yaw_rate, msg.heading_error, msg.lateral_offset,
                 msg.steering_angle, msg.steering_rate)
            if online:
                rr = live_curvature(msg)
                if rr is None:
                    svc.count("no_preview")
                    if not st["no_preview_warned"]:
                        st["no_preview_warned"] = True
                        svc.log.warning("no road/preview received yet: commanding zero torque")
                    c, ff = 0.0, 0.0
                else:
                    c, ff = ev(x, rr[0], rr[1], st["prev"])
            else:
                c, ff = ev(k, x)
            if not math.isfinite(c):
                svc.count("non_finite_command")
                c = 0.0
            if not math.isfinite(ff):
                ff = 0.0
            scale = gate.step(dt)
            c, ff = gate.apply(c, scale), gate.apply(ff, scale)
            a = limits.apply(c, st["prev"], dt)
            if cond["cap"] != cond["cap_target"]:    # a condition's cap moves at the slew rate
                d = cond["cap_target"] - cond["cap"]
                inc = prof.torque_slew * dt
                cond["cap"] = cond["cap_target"] if abs(d) <= inc else cond["cap"] + math.copysign(inc, d)
            a = min(max(a, -cond["cap"]), cond["cap"])
            if a == 0.0:
                a = 0.0      # never -0.0 on the wire
            st["prev"], st["last_step"] = a, k
            fields = (a, ff, a - ff, ev.model_id, ev.version)
            cmd.torque, cmd.feedforward_torque, cmd.feedback_torque, cmd.model_id, cmd.model_version = fields
            cmd.step = k
            p_cmd.put(cmd, sim_time=k * dt)
            sent[k] = fields
            sent.pop(k - KEEP - 1, None)
            if not k & 255:
                for old in [s for s in sent if s < k - KEEP]:
                    del sent[old]

    def reject_condition(label: str, exc: Exception) -> None:
        with lock:
            gate.target = 0.0
        svc.count("bad_conditions")
        svc.log.warning("condition %s rejected, authority -> 0: %s", label, exc)
        p_evt.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.BAD_MESSAGE, source=keys.session_control(rig),
                                         reason=f"condition {label} rejected: {exc}"[:200]))

    def build_condition(gen: int, settings, label: str) -> None:
        try:
            t_b = time.monotonic()
            cached = prebuilt.get(settings.law_key())
            if cached is not None:
                import copy

                new_law = copy.copy(cached) if online else cached   # a fresh stepwise state
            else:
                new_law = condition_law(settings)
            mid = f"law:{getattr(new_law, 'name', settings.law or prof.law)}@{label}"
            if online:
                if not isinstance(new_law, SharedController):
                    raise InputError(f"law {getattr(new_law, 'name', new_law)!r} has no stepwise path "
                                     f"(not a SharedController), cannot run live")
                item = (new_law, ev.warm(new_law, ev.snapshot()), mid, 0)
            else:
                K, g, ff = Evaluator.from_law(new_law, law_context(prof, track, n=n))
                item = (K, g, ff, mid, 0)
        except Exception as exc:
            reject_condition(label, exc)
            return
        svc.log.info("condition %s: law ready in %.2f s (%s)", label, time.monotonic() - t_b,
                     "prebuilt" if cached is not None else "built now")
        with lock:
            pending_cond.append((gen, item, settings))

    def apply_condition(msg) -> None:
        label = f"{msg.condition or '?'}/t{msg.trial}"
        try:
            settings = from_message(msg.settings)
        except InputError as exc:
            reject_condition(label, exc)
            return
        with lock:
            cond["gen"] += 1
            gen = cond["gen"]
            cond["label"], cond["in_trial"] = label, True
            pending_cond.clear()
            cap = prof.torque_cap
            if settings.torque_cap is not None and settings.torque_cap < cap:
                cap = settings.torque_cap
            elif settings.torque_cap is not None and settings.torque_cap > cap:
                svc.log.warning("condition %s asks torque_cap %g N m above run.torque_cap %g: kept at %g",
                                label, settings.torque_cap, prof.torque_cap, prof.torque_cap)
            cond["cap_target"] = cap
            rebuild = settings.assistance and settings.law_key() != cond["key"]
            if not rebuild:
                gate.target = settings.scale
        svc.count("conditions")
        svc.log.info("condition %s: %s%s", label, settings.describe(),
                     " (building its law)" if rebuild else "")
        if rebuild:
            threading.Thread(target=build_condition, args=(gen, settings, label), name="condition-build",
                             daemon=True).start()

    def on_session(msg, key, recv_ns) -> None:  # noqa: ARG001
        C = session_pb2.SessionControl
        if msg.command == C.START_TRIAL and msg.HasField("settings"):
            apply_condition(msg)
        elif msg.command in (C.STOP_TRIAL, C.SHUTDOWN) and rest:
            with lock:
                cond["gen"] += 1
                pending_cond.clear()
                gate.target = 0.0
                cond["in_trial"] = False
            svc.log.info("trial ended (%s): authority -> 0 between trials", C.Command.Name(msg.command))

    def build_model(msg) -> None:
        try:
            try:
                spec = json.loads(msg.model_json or "{}")
            except ValueError as exc:
                raise InputError(f"ident/model {msg.model_id!r} v{msg.version}: model_json is not JSON: {exc}") from None
            if not isinstance(spec, dict):
                raise InputError(f"ident/model {msg.model_id!r}: model_json must be an object, got {spec!r:.60}")
            if "kind" in spec:     # a bare model file document
                if spec.get("kind") != MODEL_KIND:
                    raise InputError(f"ident/model {msg.model_id!r}: model_json kind {spec.get('kind')!r} is not "
                                     f"{MODEL_KIND!r}")
                spec = {"model_doc": spec}
            unknown = set(spec) - {"driver", "vehicle", "law", "law_options", "model_doc"}
            if unknown:
                raise InputError(f"ident/model {msg.model_id!r}: unknown model_json key(s) {sorted(unknown)}")
            dp = prof.driver_params().replace(**spec.get("driver", {}))
            vp = prof.vehicle_params().replace(**spec.get("vehicle", {}))
            opts = {"speed": prof.speed, "dt": dt, "vehicle": vp, "driver": dp, "torque_cap": prof.torque_cap,
                    "torque_slew": prof.torque_slew, **dict(prof.law_options), **spec.get("law_options", {})}
            mpath = opts.get("model")
            if "model_doc" in spec and (not mpath or not Path(mpath).is_file()):
                # the model file is on another host: write the document it carries
                import tempfile

                fd, tmp = tempfile.mkstemp(prefix=f"model_{msg.version}_", suffix=".json")
                with os.fdopen(fd, "w") as fh:
                    json.dump(spec["model_doc"], fh)
                opts["model"] = tmp
            if "law" in spec or "law_options" in spec or "model_doc" in spec:
                new_law = make_law(spec.get("law", prof.law), f"ident/model {msg.model_id!r} law_options", **opts)
            elif online:
                import copy

                new_law = copy.copy(law)   # same law: a fresh stepwise state
            else:
                new_law = law
            mid, ver = msg.model_id or "ident", int(msg.version)
            if online:
                if not isinstance(new_law, SharedController):
                    raise InputError(f"ident/model {msg.model_id!r}: law {getattr(new_law, 'name', new_law)!r} has "
                                     f"no stepwise path (not a SharedController), cannot run live")
                fed_to = ev.warm(new_law, ev.snapshot())
                item = (new_law, fed_to, mid, ver)
            else:
                K, g, ff = Evaluator.from_law(new_law, law_context(prof, track, vehicle=vp, driver=dp, n=n))
                item = (K, g, ff, mid, ver)
        except Exception as exc:
            svc.count("bad_models")
            svc.log.warning("model %r v%d rejected: %s", msg.model_id, msg.version, exc)
            p_evt.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.BAD_MESSAGE, source=keys.ident_model(rig),
                                             reason=f"model {msg.model_id} v{msg.version} rejected: {exc}"[:200]))
            return
        with lock:
            pending.append(item)

    def on_model(msg, key, recv_ns) -> None:  # noqa: ARG001
        threading.Thread(target=build_model, args=(msg,), name="model-build", daemon=True).start()

    prebuilt.update(_prebuild(svc, condition_law))
    svc.sub(keys.ident_model(rig), ident_pb2.IdentifiedModel, on_model)
    svc.sub(keys.session_control(rig), session_pb2.SessionControl, on_session)
    if online:
        svc.sub(keys.road_preview(rig), vehicle_pb2.RoadPreview, on_preview)
    svc.sub(keys.vehicle_state(rig), vehicle_pb2.VehicleState, on_state)
    svc.ready(f"law={law.name} cap={prof.torque_cap} source={'live' if online else 'track'} "
              f"authority={gate.now:g}" + (" rest-between-trials" if rest else ""))
    svc.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    svc = start("assistance", argv, "Assistance service: a law evaluated stepwise, with safety limits.", _add_args)
    guarded_main(svc, run)
    return 0


if __name__ == "__main__":
    main()
