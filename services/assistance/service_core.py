"""The assistance service's logic, without the bus: evaluators, the authority gate, conditions, model swaps.

:class:`AssistCore` is what :mod:`services.assistance.node` wires to zenoh: ``on_preview`` takes a
``road/preview``, ``step`` answers a ``vehicle/state`` with the fields of its ``assist/command``,
``apply_condition`` / ``end_trial`` follow ``session/control`` and ``build_model`` / ``build_condition``
(run on a worker thread by the node) make the law that is swapped in at the next step. Everything
the node does not publish itself goes through three callables: ``count(name)`` (health counters),
``log`` (a :class:`logging.Logger`) and ``event(source_key, reason)`` (a ``safety/event``).
See the node's docstring for the behaviour (sources, bounds, conditions, model swap).
"""

from __future__ import annotations

import copy
import hashlib
import logging
import math
import statistics
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np

from ..bus import keys
from ..errors import InputError
from ..lti import Limits
from ..laws import LawContext
from ..driver.params import driver_of
from ..vehicle.params import vehicle_of
from .laws import law_of, make_law

KEEP = 8
#: [s] curvature history kept in live mode to warm-start a swapped-in generator
HISTORY_S = 30.0
#: [s] no vehicle state for longer than this resets the integral action (stale state)
INTEGRATOR_GAP_S = 0.5
#: steps whose sim_time the step-period check compares with ``run.dt``, and its relative tolerance
PERIOD_SAMPLES = 50
PERIOD_TOL = 0.05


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
                      dt=float(prof.dt), vehicle=vehicle or vehicle_of(prof),
                      driver=driver or driver_of(prof))


class Evaluator:
    """``(K, g, ff)`` of a law over ``n`` steps, with a bumpless blend to a new one, and the law's
    integral action (``integral = (k_I, ref (n,), state index, dt, cap)`` or None), run by
    :class:`services.lti.Integrator` exactly as the in-process simulator runs it."""

    def __init__(self, K, g, ff, model_id: str = "builtin", version: int = 0, integral=None) -> None:
        self.K, self.g, self.ff = K, g, ff
        self._fast = self._compile(K, g, ff)
        self.model_id, self.version = model_id, version
        self.old = None
        self._old_fast = None
        self.blend_from = 0
        self.blend_steps = 1
        self.integ = self.i_ref = None
        self.i_state = 3
        self._old_itorque = 0.0
        self._pending = None
        self._set_integral(integral)

    def _set_integral(self, integral) -> None:
        from ..lti import Integrator

        if integral is None:
            self.integ = self.i_ref = None
            return
        k_I, ref, state, dt, cap = integral
        t = self.integ.torque if self.integ is not None else 0.0
        self.integ = Integrator(float(k_I), float(dt), float(cap))
        self.integ.xi = min(max(t, -self.integ.cap), self.integ.cap) / self.integ.k_I   # bumpless
        self.i_ref, self.i_state = list(ref), int(state)

    def reset_integrator(self) -> None:
        """``xi = 0``: the integral part of the next command is exactly 0 N m."""
        if self.integ is not None:
            self.integ.reset()
        self._old_itorque = 0.0
        self._pending = None

    @staticmethod
    def from_law(law, ctx, cap: float = math.inf):
        """``(K, g, ff, integral)`` of ``law`` over ``ctx`` (``cap`` [N m] bounds ``|k_I xi|``)."""
        aff = law.affine(ctx)
        n = ctx.t.size
        K = np.asarray(aff.K, dtype=float).reshape(6)
        g = np.asarray(aff.g, dtype=float).reshape(n)
        ff = np.asarray(aff.parts.get("feedforward_torque", np.zeros(n)), dtype=float).reshape(n)
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(g)) and np.all(np.isfinite(ff))):
            raise InputError(f"law {getattr(law, 'name', law)!r}: non-finite gains or feedforward")
        integral = None
        if aff.integral is not None:
            ref = np.asarray(aff.integral.ref, dtype=float).reshape(n)
            if not (math.isfinite(float(aff.integral.k_I)) and np.all(np.isfinite(ref))):
                raise InputError(f"law {getattr(law, 'name', law)!r}: non-finite integral gain or reference")
            integral = (float(aff.integral.k_I), ref, int(aff.integral.state), float(ctx.dt), float(cap))
        return K, g, ff, integral

    @staticmethod
    def _compile(K, g, ff):
        """``(K @ x as Python code, g list, ff list)``: no numpy on the per-step path."""
        from ..lti import affine, state_names, unpack

        dot = affine([(np.asarray(K, dtype=float).reshape(6), state_names(6))], ["x"], prelude=[unpack(6)],
                     scalar=True, name="assist_gain")
        return dot, np.asarray(g, dtype=float).tolist(), np.asarray(ff, dtype=float).tolist()

    def swap(self, K, g, ff, model_id: str, version: int, at: int, steps: int, integral=None) -> None:
        self.old = (self.K, self.g, self.ff)
        self._old_fast = self._fast
        self._fast = self._compile(K, g, ff)
        self.K, self.g, self.ff = K, g, ff
        self.model_id, self.version = model_id, version
        self.blend_from, self.blend_steps = at, max(int(steps), 1)
        # a law without integral action after one with it: the old integral torque, frozen, is blended out
        self._old_itorque = self.integ.torque if (self.integ is not None and integral is None) else 0.0
        self._set_integral(integral)
        self._pending = None

    def __call__(self, k: int, x, prev: float = 0.0) -> tuple[float, float]:
        """Unlimited command and its feedforward part at step ``k`` (``x``: 6 floats; ``prev`` the
        torque [N m] applied at the step before, which decides whether its error is integrated)."""
        dot, g, ffs = self._fast
        i = min(k, len(g) - 1)
        integ = self.integ
        if integ is not None and self._pending is not None:
            integ.advance(self._pending[0], self._pending[1], prev)
        c = dot(x) + g[i]
        ff = ffs[i]
        it = integ.torque if integ is not None else 0.0
        if self.old is not None:
            w = (k - self.blend_from) / self.blend_steps
            if w >= 1.0:
                self.old = None
                self._old_fast = None
                self._old_itorque = 0.0
            else:
                w = max(w, 0.0)
                dot_o, go, ffo = self._old_fast
                c = (1.0 - w) * (dot_o(x) + go[i] + self._old_itorque) + w * c
                ff = (1.0 - w) * ffo[i] + w * ff
        c += it
        if integ is not None:
            e = x[self.i_state] - self.i_ref[i]
            self._pending = (e, c) if math.isfinite(e) else None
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

    def reset_integrator(self) -> None:
        """The integral action of the controller (and of the one being blended out) back to 0."""
        self.ctrl.reset_integrator()
        if self.old is not None:
            self.old.reset_integrator()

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



def track_or_none(prof):
    """``(track, None)`` if ``run.track`` loads, else ``(None, the reason)``."""
    if not str(prof.track).strip():
        return None, "run.track is empty"
    try:
        return prof.track_obj(), None
    except InputError as exc:
        return None, str(exc)


def _nothing(*_a) -> None:
    return None


class AssistCore:
    """One assistance run: the law evaluated per step, bounded, under conditions and model swaps.

    Parameters
    ----------
    prof : RunProfile
        The run profile (``dt`` [s], ``speed`` [m/s], ``torque_cap`` [N m], ``torque_slew`` [N m/s],
        ``swap_time`` [s], ``law``, ``law_options``, ``assist_source``, ``track``).
    cond0 : ConditionSettings or None
        A condition applied from the start (``--condition-file``).
    rest : bool
        Authority 0 until the first START_TRIAL and after each STOP_TRIAL.
    rig : str
        Rig name of the ``safety/event`` sources (default ``prof.rig``).
    count, log, event : callables
        Health counter ``count(name)``, a logger, ``event(source_key, reason)`` for ``safety/event``.

    Raises
    ------
    InputError
        A law without a stepwise path whose track does not load (names ``run.assist_source``).
    """

    def __init__(self, prof, cond0=None, rest: bool = False, rig: str | None = None,
                 count: Callable[[str], None] = _nothing,
                 log: logging.Logger | None = None, event: Callable[[str, str], None] = _nothing) -> None:
        from .controller import SharedController

        self.prof, self.dt, self.rest, self.rig = prof, prof.dt, rest, rig or prof.rig
        self.count, self.log, self.event = count, log or logging.getLogger("assistance"), event
        self._stepwise = SharedController
        source = prof.assist_source
        law = self.condition_law(cond0) if cond0 is not None and cond0.rebuilds_law else law_of(prof)
        self.law = law
        self.online = source == "live" and isinstance(law, SharedController)
        self.track = self.n = None
        if not self.online:
            track, why = track_or_none(prof)
            if track is None:
                raise InputError(f"profile run.assist_source = {source!r}: law {law.name!r} has no stepwise path "
                                 f"(not a SharedController) and needs the run's track, which is not known: {why}")
            self.track, self.n = track, prof.steps(track)
            K, g, ff, integral = Evaluator.from_law(law, law_context(prof, track, n=self.n), prof.torque_cap)
            self.ev = Evaluator(K, g, ff, model_id=f"law:{law.name}", integral=integral)
            if source == "live":
                self.log.warning("assist source 'live' requested, but law %r has no stepwise path: falling back to "
                                 "the law precomputed on track %r by step index (it does not follow road/preview)",
                                 law.name, prof.track)
                self.mode = f"track-fallback (law {law.name} precomputed on {prof.track})"
            else:
                self.mode = f"track (law precomputed on {prof.track}, {self.n} steps)"
        else:
            self.ev = OnlineEvaluator(law, self.dt, model_id=f"law:{law.name}")
            self.mode = (f"live (generator online on road/preview, preview {law.preview:g} s"
                         + (f", references {law.ref_preview:g} s" if law.ref_preview != law.preview else "") + ")")
        self.limits = Limits(prof.torque_cap, prof.torque_slew)
        self.gate = AuthorityGate(cond0.scale if cond0 is not None else (0.0 if rest else 1.0), prof.swap_time)
        self.cond = {"cap": prof.torque_cap, "cap_target": prof.torque_cap, "key": cond0.law_key() if cond0 else (),
                     "in_trial": False, "label": "initial", "gen": 0}
        if cond0 is not None and cond0.torque_cap is not None:
            self.cond["cap"] = self.cond["cap_target"] = min(cond0.torque_cap, prof.torque_cap)
        self.pending_cond: list = []   # (generation, law item, settings): a condition's law waiting for a step
        self.prebuilt: dict = {}       # law_key -> law of the plan's conditions, built before ready
        self.lock = threading.Lock()
        self.st = {"prev": 0.0, "last_step": -1, "clamp_warned": False, "no_preview_warned": False}
        self.sent: dict[int, tuple] = {}   # step -> the fields published (a re-published state: same answer)
        self.pending: list = []            # a swapped-in model waiting for the next step
        self.previews: dict[int, object] = {}   # step (round(sim_time / dt)) -> RoadPreview (live)
        self.latest_pv = None
        #: a gap of more states than this resets the integral action (a stale vehicle state)
        self.gap_steps = max(int(round(INTEGRATOR_GAP_S / self.dt)), 1)
        #: the simulator's step period seen so far: (last step, last sim_time), periods [s]; None once checked
        self.period: dict | None = {"last": None, "seen": []}

    def _reset_integrator(self, why: str) -> None:
        """The law's integral action back to 0 (lock held); counted as ``integrator_resets``."""
        self.ev.reset_integrator()
        self.count("integrator_resets")
        self.log.debug("integral action reset: %s", why)

    # --- laws -----------------------------------------------------------------------------
    def _base_options(self, vehicle=None, driver=None) -> dict:
        p = self.prof
        return {"speed": p.speed, "dt": self.dt, "vehicle": vehicle or vehicle_of(p),
                "driver": driver or driver_of(p), "torque_cap": p.torque_cap, "torque_slew": p.torque_slew,
                **dict(p.law_options)}

    def condition_law(self, settings):
        """The law of a condition (the profile's law with the condition's options)."""
        opts = {**self._base_options(), **settings.law_options()}
        if settings.gains and settings.gains_sha256:
            try:
                sha = hashlib.sha256(Path(settings.gains).read_bytes()).hexdigest()
            except OSError as exc:
                raise InputError(f"condition gains {settings.gains!r}: {exc}") from None
            if sha != settings.gains_sha256:
                raise InputError(f"condition gains {settings.gains!r}: sha256 {sha[:12]} differs from the "
                                 f"session's {settings.gains_sha256[:12]} (another file on this host)")
        return make_law(settings.law or self.prof.law, "condition law options", **opts)

    def _item(self, new_law, mid: str, ver: int, what: str, vehicle=None, driver=None) -> tuple:
        """What :meth:`step` swaps in: a warm-started controller (live) or ``(K, g, ff)`` (track)."""
        if self.online:
            if not isinstance(new_law, self._stepwise):
                raise InputError(f"{what}law {getattr(new_law, 'name', new_law)!r} has no stepwise path "
                                 f"(not a SharedController), cannot run live")
            return (new_law, self.ev.warm(new_law, self.ev.snapshot()), mid, ver)
        ctx = law_context(self.prof, self.track, vehicle=vehicle, driver=driver, n=self.n)
        return (*Evaluator.from_law(new_law, ctx, self.prof.torque_cap), mid, ver)

    def _swap(self, item, k: int) -> None:
        steps = round(self.prof.swap_time / self.dt)
        if self.online:
            ctrl, fed_to, mid, ver = item
            self.ev.swap(ctrl, fed_to, mid, ver, steps=steps)
        else:
            K, g, ff, integral, mid, ver = item
            self.ev.swap(K, g, ff, mid, ver, at=k, steps=steps, integral=integral)

    # --- the bus inputs ---------------------------------------------------------------------
    def on_preview(self, msg) -> None:
        """Keep a ``road/preview`` (the last ``4 KEEP`` steps, by ``round(sim_time / dt)``)."""
        k = int(round(msg.header.sim_time / self.dt))
        with self.lock:
            self.previews[k] = msg
            self.latest_pv = msg
            if len(self.previews) > 4 * KEEP:
                for old in sorted(self.previews)[:-KEEP]:
                    del self.previews[old]

    def live_curvature(self, msg) -> tuple[float, float] | None:
        """``(rho_preview, rho_ref)`` [1/m] for this state from the matching or latest road/preview."""
        pv = self.previews.get(msg.step)
        if pv is None:
            pv = self.previews.get(int(round(msg.header.sim_time / self.dt)))
        if pv is None:
            pv = self.latest_pv
            if pv is None:
                return None
            self.count("preview_latest")
        v = msg.speed if (math.isfinite(msg.speed) and msg.speed > 0.0) else self.prof.speed
        ctrl = self.ev.ctrl
        out = []
        for T in (ctrl.preview, ctrl.ref_preview):
            d = v * T
            rho, clamped = preview_curvature(pv.curvature, pv.preview_distances, pv.curvatures_ahead, d)
            if clamped and not self.st["clamp_warned"]:
                self.st["clamp_warned"] = True
                self.count("preview_clamped")
                far = max([x for x in pv.preview_distances if math.isfinite(x)] or [0.0])
                self.log.warning("road/preview reaches %.2f m but the generator reads %.2f s ahead = %.2f m at "
                                 "%.2f m/s: clamped to the farthest curvature; publish a preview distance >= %.2f m",
                                 far, T, d, v, d)
            out.append(rho)
        return out[0], out[1]

    def _check_period(self, msg, k: int) -> None:
        """Compare the simulator's step period (``vehicle/state`` sim_time per step, median over
        :data:`PERIOD_SAMPLES` steps) with ``run.dt`` once; a mismatch beyond :data:`PERIOD_TOL` is
        logged as a warning naming ``run.dt``, counted (``dt_mismatch``) and reported on
        ``safety/event``: the live generator and the slew limit step by ``run.dt``."""
        per = self.period
        t = float(msg.header.sim_time)
        last = per["last"]
        per["last"] = (k, t)
        if last is None or not math.isfinite(t) or not (0 < k - last[0] <= 10) or t <= last[1]:
            return
        per["seen"].append((t - last[1]) / (k - last[0]))
        if len(per["seen"]) < PERIOD_SAMPLES:
            return
        sim_dt = statistics.median(per["seen"])
        self.period = None
        if abs(sim_dt / self.dt - 1.0) > PERIOD_TOL:
            self.count("dt_mismatch")
            why = (f"run.dt = {self.dt:g} s but the simulator steps every {sim_dt:.6g} s (vehicle/state sim_time "
                   f"per step): set [run] dt = {sim_dt:.6g} in the profile")
            r = sim_dt / self.dt
            self.log.warning("%s; the live generator and the slew limit run %.3gx too %s", why,
                             max(r, 1.0 / r), "slow" if r > 1.0 else "fast")
            self.event(keys.vehicle_state(self.rig), why[:200])

    def step(self, msg) -> tuple | None:
        """The ``assist/command`` fields ``(torque, feedforward, feedback, model_id, model_version)``
        for a ``vehicle/state`` (the same fields again for a re-published step), or None for a stale one."""
        k = msg.step
        st, cond, gate, dt = self.st, self.cond, self.gate, self.dt
        with self.lock:
            if k in self.sent:          # re-published step: same answer
                self.count("repeats")
                return self.sent[k]
            if k < st["last_step"]:
                self.count("stale_states")
                self._reset_integrator("stale vehicle state (step %d after %d)" % (k, st["last_step"]))
                return None
            if self.period is not None:
                self._check_period(msg, k)
            if st["last_step"] >= 0 and k - st["last_step"] > self.gap_steps:
                self._reset_integrator("no vehicle state for %d steps" % (k - st["last_step"]))
            if self.pending:
                item = self.pending.pop()
                self.pending.clear()
                self._swap(item, k)
                self.count("model_swaps")
                self.log.info("swapped in model %s v%d at step %d (blend %.2f s)", item[-2], item[-1], k,
                              self.prof.swap_time)
            if self.pending_cond:
                gen, item, settings = self.pending_cond.pop()
                self.pending_cond.clear()
                if gen == cond["gen"]:      # still the condition in force
                    self._swap(item, k)
                    cond["key"] = settings.law_key()
                    gate.target = settings.scale
                    self.count("condition_laws")
                    self.log.info("condition %s: law %s in at step %d, authority -> %g", cond["label"], item[-2], k,
                                  settings.scale)
            x = (msg.slip_angle, msg.yaw_rate, msg.heading_error, msg.lateral_offset,
                 msg.steering_angle, msg.steering_rate)
            if self.online:
                rr = self.live_curvature(msg)
                if rr is None:
                    self.count("no_preview")
                    if not st["no_preview_warned"]:
                        st["no_preview_warned"] = True
                        self.log.warning("no road/preview received yet: commanding zero torque")
                    c, ff = 0.0, 0.0
                else:
                    c, ff = self.ev(x, rr[0], rr[1], st["prev"])
            else:
                c, ff = self.ev(k, x, st["prev"])
            if not math.isfinite(c):
                self.count("non_finite_command")
                c = 0.0
            if not math.isfinite(ff):
                ff = 0.0
            scale = gate.step(dt)
            c, ff = gate.apply(c, scale), gate.apply(ff, scale)
            a = self.limits.apply(c, st["prev"], dt)
            if cond["cap"] != cond["cap_target"]:    # a condition's cap moves at the slew rate
                d = cond["cap_target"] - cond["cap"]
                inc = self.prof.torque_slew * dt
                cond["cap"] = cond["cap_target"] if abs(d) <= inc else cond["cap"] + math.copysign(inc, d)
            a = min(max(a, -cond["cap"]), cond["cap"])
            if a == 0.0:
                a = 0.0      # never -0.0 on the wire
            st["prev"], st["last_step"] = a, k
            fields = (a, ff, a - ff, self.ev.model_id, self.ev.version)
            sent = self.sent
            sent[k] = fields
            sent.pop(k - KEEP - 1, None)
            if not k & 255:
                for old in [s for s in sent if s < k - KEEP]:
                    del sent[old]
            return fields

    # --- conditions (session/control) ---------------------------------------------------------
    def reject_condition(self, label: str, exc: Exception) -> None:
        with self.lock:
            self.gate.target = 0.0
        self.count("bad_conditions")
        self.log.warning("condition %s rejected, authority -> 0: %s", label, exc)
        self.event(keys.session_control(self.rig), f"condition {label} rejected: {exc}"[:200])

    def build_condition(self, gen: int, settings, label: str) -> None:
        """Build a condition's law (slow: run it on a worker thread); it goes in at the next step."""
        try:
            t_b = time.monotonic()
            cached = self.prebuilt.get(settings.law_key())
            if cached is not None:
                new_law = copy.copy(cached) if self.online else cached   # a fresh stepwise state
            else:
                new_law = self.condition_law(settings)
            mid = f"law:{getattr(new_law, 'name', settings.law or self.prof.law)}@{label}"
            item = self._item(new_law, mid, 0, "")
        except Exception as exc:
            self.reject_condition(label, exc)
            return
        self.log.info("condition %s: law ready in %.2f s (%s)", label, time.monotonic() - t_b,
                      "prebuilt" if cached is not None else "built now")
        with self.lock:
            self.pending_cond.append((gen, item, settings))

    def apply_condition(self, label: str, settings) -> int | None:
        """Apply a START_TRIAL's condition; returns the generation whose law must be built
        (:meth:`build_condition`), or None when the law stays."""
        prof, cond = self.prof, self.cond
        with self.lock:
            cond["gen"] += 1
            gen = cond["gen"]
            cond["label"], cond["in_trial"] = label, True
            self.pending_cond.clear()
            cap = prof.torque_cap
            if settings.torque_cap is not None and settings.torque_cap < cap:
                cap = settings.torque_cap
            elif settings.torque_cap is not None and settings.torque_cap > cap:
                self.log.warning("condition %s asks torque_cap %g N m above run.torque_cap %g: kept at %g",
                                 label, settings.torque_cap, prof.torque_cap, prof.torque_cap)
            cond["cap_target"] = cap
            self._reset_integrator(f"START_TRIAL {label}")
            rebuild = settings.assistance and settings.law_key() != cond["key"]
            if not rebuild:
                self.gate.target = settings.scale
        self.count("conditions")
        self.log.info("condition %s: %s%s", label, settings.describe(), " (building its law)" if rebuild else "")
        return gen if rebuild else None

    def start_trial(self, label: str) -> None:
        """A START_TRIAL without condition settings (a session with no plan: the condition is a
        label) while resting between trials: the profile's own law at full authority (what it
        runs without ``rest``), ramped in over ``run.swap_time``, until the trial ends."""
        with self.lock:
            self.cond["gen"] += 1
            self.pending_cond.clear()
            self.cond["label"], self.cond["in_trial"] = label, True
            self.cond["cap_target"] = self.prof.torque_cap
            self._reset_integrator(f"START_TRIAL {label}")
            self.gate.target = 1.0
        self.log.info("trial %s without condition settings: the profile's law at full authority", label)

    def end_trial(self, why: str) -> None:
        """STOP_TRIAL / SHUTDOWN with ``rest``: authority ramps to 0 between trials."""
        with self.lock:
            self.cond["gen"] += 1
            self.pending_cond.clear()
            self.gate.target = 0.0
            self.cond["in_trial"] = False
            self._reset_integrator(f"trial ended ({why})")
        self.log.info("trial ended (%s): authority -> 0 between trials", why)

    # --- identified models (ident/model) ----------------------------------------------------
    def build_model(self, msg) -> None:
        """Build the law of an ``IdentifiedModel`` (slow: run it on a worker thread); it is swapped
        in at the next step. A bad model is counted, logged and reported, never raised."""
        from ..identification.modelfile import from_message, model_ref

        try:
            prof = self.prof
            dp = driver_of(prof).replace(**{q.name: q.value for q in msg.driver})
            vp = vehicle_of(prof).replace(**{q.name: q.value for q in msg.vehicle})
            if msg.outputs:      # the model itself: the law's generator (and its gain synthesised for it)
                opts = {**self._base_options(vp, dp), "model": model_ref(from_message(msg))}
                new_law = make_law(prof.law, "ident/model law options", **opts)
            elif self.online:
                new_law = copy.copy(self.law)   # same law: a fresh stepwise state
            else:
                new_law = self.law
            item = self._item(new_law, msg.model_id or "ident", int(msg.version), f"ident/model {msg.model_id!r}: ",
                              vehicle=vp, driver=dp)
        except Exception as exc:
            self.count("bad_models")
            self.log.warning("model %r v%d rejected: %s", msg.model_id, msg.version, exc)
            self.event(keys.ident_model(self.rig), f"model {msg.model_id} v{msg.version} rejected: {exc}"[:200])
            return
        with self.lock:
            self.pending.append(item)


def prebuild_laws(profile_path: str | None, condition_law, log: logging.Logger) -> dict:
    """Laws of the conditions of the plan named in the profile's ``[session] plan`` that change
    the law (built before the service is ready, so a trial start does not wait for a synthesis).
    A condition that fails is logged and left to fail again, visibly, at its trial start."""
    from ..session.plan import load_plan
    from ..tomlio import read_toml

    if not profile_path:
        return {}
    try:
        sess = read_toml(profile_path, "profile").get("session", {})
        plan_path = sess.get("plan") if isinstance(sess, dict) else None
        if not plan_path:
            return {}
        pp = Path(plan_path)
        if not pp.is_absolute() and not pp.exists():
            pp = Path(profile_path).resolve().parent.parent / pp
        plan = load_plan(pp)
    except InputError as exc:
        log.warning("cannot read the profile's [session] plan to prebuild condition laws: %s", exc)
        return {}
    out: dict = {}
    for c in plan.conditions:
        try:
            s = c.settings.resolved(Path(plan.source).resolve().parent)
            if not s.rebuilds_law or s.law_key() in out:
                continue
            t0 = time.monotonic()
            out[s.law_key()] = condition_law(s)
            log.info("prebuilt the law of condition %s in %.2f s", c.name, time.monotonic() - t0)
        except Exception as exc:  # noqa: BLE001
            log.warning("condition %s of %s: law not prebuilt: %s", c.name, plan.source, exc)
    return out
