"""The shared controller ``Gamma_a = alpha_ant Gamma_ref + K (x_vr - x_ref)`` (paper Fig. 1).

Two ways to run it, with identical numbers:

* in-process, vectorised: :meth:`SharedController.affine` gives the simulator the affine law
  ``command[k] = K x_vr[k] + g[k]`` with ``g = alpha_ant Gamma_ref - K x_ref`` (the simulator
  applies the cap and slew limit);
* stepwise, for the assistance service: :meth:`SharedController.step` takes the measured
  ``x_vr`` and the curvature the generator reads (previewed by ``preview`` seconds if the design
  used preview) and returns the bounded torque; :meth:`SharedController.reset` restarts it.
  :meth:`SharedController.advance` runs the generator over curvature samples without a torque
  (warm start of a controller swapped in while running), :meth:`SharedController.take_over` continues
  the references of the controller it replaces bumplessly (:meth:`.generator.GeneratorStepper.blend_from`),
  :meth:`SharedController.set_last_torque`
  sets the torque the next slew limit starts from, and :attr:`SharedController.last_feedforward`
  / :attr:`SharedController.last_reference` give the parts of the last step.

The torque is bounded in both paths: ``|Gamma_a| <= cap`` [N m], ``|dGamma_a/dt| <= slew`` [N m/s].
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..lti import Integrator, bound_torque
from ..laws import AffineLaw, IntegralPart, LawContext
from ..vehicle.model import STATES
from .generator import LinearGenerator

Y_L = STATES.index("lateral_offset")


class SharedController:
    """Shared controller; see module doc.

    Parameters
    ----------
    K : (6,) feedback gain on ``x_vr - x_ref`` [N m per SI unit of each state], or (7,): the same
        and the integral gain ``k_I`` [N m / (m s)] on ``xi = int (y_L - y_L_ref) dt`` (a designed
        integral action, :func:`.design_model.design_plant` with ``weights.c_int > 0``), run by
        :class:`services.lti.Integrator` (conditional integration, clamp ``|k_I xi| <= cap``,
        reset by :meth:`reset` and :meth:`reset_integrator`).
    generator : the trajectory generator (``rho -> [Gamma_ref, x_ref]``).
    alpha_ant : share of ``Gamma_ref`` applied as feedforward, in [0, 1].
    preview : [s] the feedforward generator reads the curvature this far ahead.
    ref_preview : [s] the references ``x_ref`` are computed from the curvature this far ahead
        (``None``: same as ``preview``, one generator run).
    feedforward, feedback : switch either part off (the "feedback only" and "feedforward only" laws).
    cap, slew : torque bound [N m] and slew-rate bound [N m/s] of the stepwise path.
    name : the law's name.
    """

    def __init__(self, K, generator: LinearGenerator, alpha_ant: float = 0.5, preview: float = 0.0,
                 ref_preview: float | None = None, feedforward: bool = True, feedback: bool = True, cap: float = 10.0, slew: float = 100.0,
                 name: str = "shared") -> None:
        K = np.asarray(K, dtype=float).ravel()
        if K.size not in (6, 7) or not np.all(np.isfinite(K)):
            raise InputError(f"K must be 6 (or 7, with the integral gain) finite numbers, got {K.tolist()!r}")
        k_I = float(K[6]) if K.size == 7 else 0.0
        K = K[:6]
        if not (0.0 <= alpha_ant <= 1.0):
            raise InputError(f"alpha_ant must be in [0, 1], got {alpha_ant!r}")
        if not (cap > 0 and slew > 0):
            raise InputError(f"cap and slew must be > 0, got {cap!r}, {slew!r}")
        self.K = K if feedback else np.zeros(6)
        self.k_I = k_I if feedback else 0.0
        self.generator = generator
        self.alpha_ant = float(alpha_ant) if feedforward else 0.0
        self.preview = float(preview)
        self.ref_preview = self.preview if ref_preview is None else float(ref_preview)
        self.cap, self.slew = float(cap), float(slew)
        self.name = name
        self._stepper = None
        self._stepper_ref = None
        self._dt = None
        self._prev = 0.0
        self._ff = 0.0
        self._ref = None
        self._integ = None
        self._pending = None   # (error, unlimited command) of the last step, integrated at the next

    @property
    def has_integral(self) -> bool:
        return self.k_I != 0.0

    # -- in-process ----------------------------------------------------------------------------
    def generator_curvature(self, ctx: LawContext, preview: float | None = None) -> np.ndarray:
        """Curvature (N,) [1/m] read ``preview`` s ahead (default the feedforward preview)."""
        T = self.preview if preview is None else preview
        if T > 0:
            return np.asarray(ctx.track.curvature_at(ctx.s + ctx.speed * T), dtype=float)
        return np.asarray(ctx.curvature, dtype=float)

    def affine(self, ctx: LawContext) -> AffineLaw:
        g_ref, x_ref = self.generator.run(self.generator_curvature(ctx), ctx.dt)
        if self.ref_preview != self.preview:
            _, x_ref = self.generator.run(self.generator_curvature(ctx, self.ref_preview), ctx.dt)
        ff = self.alpha_ant * g_ref
        g = ff - x_ref @ self.K
        parts = {"feedforward_torque": ff, "gamma_ref": g_ref}
        for i, nm in enumerate(STATES):
            parts[f"ref_{nm}"] = x_ref[:, i]
        integral = IntegralPart(k_I=self.k_I, ref=x_ref[:, Y_L].copy(), state=Y_L) if self.has_integral else None
        return AffineLaw(K=self.K.copy(), g=g, parts=parts, integral=integral)

    # -- stepwise ------------------------------------------------------------------------------
    def reset(self, dt: float) -> None:
        """Start a stepwise run at sample time ``dt`` [s] (generator at rest, torque 0)."""
        if not (dt > 0 and math.isfinite(dt)):
            raise InputError(f"dt must be > 0, got {dt!r}")
        self._dt = float(dt)
        self._stepper = self.generator.stepper(self._dt)
        self._stepper_ref = self.generator.stepper(self._dt) if self.ref_preview != self.preview else None
        self._prev = 0.0
        self._ff = 0.0
        self._ref = None
        self._integ = Integrator(self.k_I, self._dt, self.cap) if self.has_integral else None
        self._pending = None

    def reset_integrator(self) -> None:
        """``xi = 0`` and forget the last step's error (a trial start, a vehicle restart or a stale
        state): the integral part of the next command is exactly 0 N m."""
        if self._integ is not None:
            self._integ.reset()
        self._pending = None

    @property
    def integral_torque(self) -> float:
        """``k_I xi`` [N m] the next step adds (0 without integral action)."""
        return self._integ.torque if self._integ is not None else 0.0

    @property
    def integrator(self):
        """The :class:`services.lti.Integrator` (None without integral action or before reset)."""
        return self._integ

    def step(self, x_vr, rho_preview: float, rho_ref: float | None = None) -> float:
        """One sample: ``x_vr`` (6,) measured state [SI], ``rho_preview`` the curvature [1/m]
        ``preview`` s ahead (at the vehicle if the design has no preview) and, when
        ``ref_preview`` differs from ``preview``, ``rho_ref`` the curvature ``ref_preview`` s
        ahead. Returns the bounded torque [N m]. Call :meth:`reset` first. Non-finite
        inputs command zero (then bounded by the slew limit).

        With integral action, the error ``y_L - y_L_ref`` of the previous step is integrated first,
        only if the torque applied then (:meth:`set_last_torque`, else this controller's own bounded
        torque) equals that step's unlimited command; a non-finite state is never integrated."""
        if self._stepper is None:
            raise InputError("SharedController.step called before reset(dt)")
        x = np.asarray(x_vr, dtype=float).ravel()
        if x.size != 6:
            raise InputError(f"x_vr must have 6 entries, got {x.size}")
        rp = float(rho_preview) if math.isfinite(rho_preview) else 0.0
        g_ref, x_ref = self._stepper.step(rp)
        if self._stepper_ref is not None:
            if rho_ref is None:
                raise InputError("SharedController.step: rho_ref is required when ref_preview != preview")
            rr = float(rho_ref) if math.isfinite(rho_ref) else 0.0
            _, x_ref = self._stepper_ref.step(rr)
        finite = bool(np.all(np.isfinite(x)))
        integ = self._integ
        if integ is not None and self._pending is not None:
            integ.advance(self._pending[0], self._pending[1], self._prev)
        cmd = self.alpha_ant * g_ref + float(self.K @ (x - x_ref)) if finite else 0.0
        if integ is not None:
            if finite:
                cmd += integ.torque
            self._pending = (float(x[Y_L] - x_ref[Y_L]), cmd) if finite else None
        self._prev = bound_torque(cmd if math.isfinite(cmd) else 0.0, self._prev, self.cap, self.slew * self._dt)[0]
        self._ff = self.alpha_ant * g_ref
        self._ref = (g_ref, x_ref)
        return self._prev

    def advance(self, rho_preview, rho_ref=None) -> None:
        """Run the generator(s) over curvature samples (N,) [1/m] without computing a torque.

        Same samples as :meth:`step` would take (``rho_ref`` needed when ``ref_preview`` differs
        from ``preview``); the generator state then is the one ``step`` on these samples leaves.
        Used to warm-start a controller swapped in while running. Call :meth:`reset` first.
        """
        if self._stepper is None:
            raise InputError("SharedController.advance called before reset(dt)")
        rp = np.asarray(rho_preview, dtype=float).ravel()
        if rp.size == 0:
            return
        g_ref, x_ref = self._stepper.run(np.where(np.isfinite(rp), rp, 0.0))
        if self._stepper_ref is not None:
            if rho_ref is None:
                raise InputError("SharedController.advance: rho_ref is required when ref_preview != preview")
            rr = np.asarray(rho_ref, dtype=float).ravel()
            if rr.size != rp.size:
                raise InputError(f"SharedController.advance: rho_ref has {rr.size} samples, rho_preview {rp.size}")
            x_ref = self._stepper_ref.run(np.where(np.isfinite(rr), rr, 0.0))[1]
        self._ff = self.alpha_ant * float(g_ref[-1])
        self._ref = (float(g_ref[-1]), x_ref[-1].copy())

    def take_over(self, old: "SharedController", blend_time: float) -> None:
        """Continue the references of ``old`` (the controller this one replaces) without a bump:
        value, slope and second derivative of ``Gamma_ref`` and ``x_ref`` are matched at the last
        sample and the difference decays over ``blend_time`` [s]. Both must have been reset at the
        same ``dt`` and fed the same samples (see :meth:`advance`)."""
        if self._stepper is None or old._stepper is None:
            raise InputError("SharedController.take_over called before reset(dt)")
        self._stepper.blend_from(old._stepper, blend_time)
        if self._stepper_ref is not None:
            self._stepper_ref.blend_from(old._stepper_ref or old._stepper, blend_time)
        if self._integ is not None:   # keep the integral torque k_I xi (bumpless), within the clamp
            t = old.integral_torque
            self._integ.xi = min(max(t, -self.cap), self.cap) / self.k_I
            self._pending = None

    def set_last_torque(self, torque: float) -> None:
        """Set the torque [N m] the slew limit of the next :meth:`step` starts from (bounded by the cap)."""
        t = float(torque) if math.isfinite(torque) else 0.0
        self._prev = min(max(t, -self.cap), self.cap)

    @property
    def last_torque(self) -> float:
        return self._prev

    @property
    def last_feedforward(self) -> float:
        """``alpha_ant Gamma_ref`` [N m] of the last step (unlimited; 0 before the first)."""
        return self._ff

    @property
    def last_reference(self):
        """``(Gamma_ref [N m], x_ref (6,))`` of the last step, or None before the first."""
        return self._ref


__all__ = ["SharedController"]
