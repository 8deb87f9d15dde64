"""Assistance service: a registered assistance law evaluated step by step, with safety limits.

``python -m services.assistance.node --router EP [--rig R] [--profile run.toml]``

Every law of :mod:`services.simulation.laws` is affine in the vehicle-road state,
``command[k] = K @ x_vr[k] + g[k]``; the node precomputes ``(K, g)`` with ``law.affine(ctx)``
for the run (the same context the in-process simulator builds), then on each
``vehicle/state`` of step ``k`` publishes ``assist/command`` (step ``k``) with the torque after
the cap and slew limit (:class:`Limits`), its feedforward part and the feedback rest.

Bounded in every path: a non-finite state is dropped by the subscriber, a non-finite law
value is replaced by zero, and the published torque is always within ``run.torque_cap``.

Model swap: an ``ident/model`` message whose ``model_json`` is a JSON object with any of
``{"driver": {DriverParams fields}, "vehicle": {...}, "law": name, "law_options": {...}}``
rebuilds the law in a background thread; the new ``(K, g)`` replaces the old one blended
linearly over ``run.swap_time`` seconds (bumpless). A bad model is logged and counted.
"""

from __future__ import annotations

import json
import math
import os
import threading
from pathlib import Path

import numpy as np

from schemas import assist_pb2, ident_pb2, safety_pb2, vehicle_pb2

from ..bus import keys
from ..errors import InputError
from ..runtime.service import Service, guarded_main, start
from ..simulation.discrete import Limits
from ..simulation.laws import LawContext, make_law

KEEP = 8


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
        from ..runtime.fastlin import affine, state_names, unpack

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


def run(svc: Service) -> int:
    prof = svc.profile
    rig = svc.rig
    track = prof.track_obj()
    n = prof.steps(track)
    dt = prof.dt
    law = prof.make_law()
    ev = Evaluator(*Evaluator.from_law(law, law_context(prof, track, n=n)), model_id=f"law:{law.name}")
    limits = Limits(prof.torque_cap, prof.torque_slew)
    p_cmd = svc.pub(keys.assist_command(rig), assist_pb2.AssistCommand)
    p_evt = svc.pub(keys.safety_event(rig), safety_pb2.SafetyEvent)
    lock = threading.Lock()
    st = {"prev": 0.0, "last_step": -1}
    sent: dict[int, tuple] = {}   # step -> the fields published (a re-published state gets the same answer)
    pending: list = []   # a swapped-in model waiting for the next step
    cmd = assist_pb2.AssistCommand()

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
                K, g, ff, mid, ver = pending.pop()
                pending.clear()
                ev.swap(K, g, ff, mid, ver, at=k, steps=round(prof.swap_time / dt))
                svc.count("model_swaps")
                svc.log.info("swapped in model %s v%d at step %d (blend %.2f s)", mid, ver, k, prof.swap_time)
            x = (msg.slip_angle, msg.yaw_rate, msg.heading_error, msg.lateral_offset,
                 msg.steering_angle, msg.steering_rate)
            c, ff = ev(k, x)
            if not math.isfinite(c):
                svc.count("non_finite_command")
                c = 0.0
            if not math.isfinite(ff):
                ff = 0.0
            a = limits.apply(c, st["prev"], dt)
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

    def build_model(msg) -> None:
        try:
            try:
                spec = json.loads(msg.model_json or "{}")
            except ValueError as exc:
                raise InputError(f"ident/model {msg.model_id!r} v{msg.version}: model_json is not JSON: {exc}") from None
            if not isinstance(spec, dict):
                raise InputError(f"ident/model {msg.model_id!r}: model_json must be an object, got {spec!r:.60}")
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
                new_law = make_law(spec.get("law", prof.law), **opts)
            else:
                new_law = law
            K, g, ff = Evaluator.from_law(new_law, law_context(prof, track, vehicle=vp, driver=dp, n=n))
        except Exception as exc:
            svc.count("bad_models")
            svc.log.warning("model %r v%d rejected: %s", msg.model_id, msg.version, exc)
            p_evt.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.BAD_MESSAGE, source=keys.ident_model(rig),
                                             reason=f"model {msg.model_id} v{msg.version} rejected: {exc}"[:200]))
            return
        with lock:
            pending.append((K, g, ff, msg.model_id or "ident", int(msg.version)))

    def on_model(msg, key, recv_ns) -> None:  # noqa: ARG001
        threading.Thread(target=build_model, args=(msg,), name="model-build", daemon=True).start()

    svc.sub(keys.ident_model(rig), ident_pb2.IdentifiedModel, on_model)
    svc.sub(keys.vehicle_state(rig), vehicle_pb2.VehicleState, on_state)
    svc.ready(f"law={law.name} cap={prof.torque_cap}")
    svc.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    svc = start("assistance", argv, "Assistance service: a law evaluated stepwise, with safety limits.")
    guarded_main(svc, run)
    return 0


if __name__ == "__main__":
    main()
