"""The driver model as a discrete-time stepper (the virtual participant of the runtime).

Inputs are sampled and held (zero-order) over each step, as a service receiving them
over the bus sees them: ``u = [theta_far, theta_near, delta_d, Gamma_s - Gamma_a]``.
With ``delay="exact"`` the visual delay is a delay line of the sampled command (linearly
interpolated for a fractional number of samples), first-order held into the
neuromuscular part; with ``delay="pade"`` the design model's Pade state is used.

The in-process co-simulation (:mod:`services.simulation.core`, scheme ``cosim``) uses the
same matrices, so a distributed lockstep run reproduces it. :class:`FastDriver` is the same
update in Python floats (the driver node's per-step maths); :class:`RemnantGenerator` and
:func:`remnant` are the driver's remnant, sample by sample or in one call.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..lti import affine, c2d_foh, c2d_zoh, delay_line, first_order, state_names, unpack
from .model import driver_matrices
from .params import DriverParams


class DriverStepper:
    """``x[k+1] = Phi x[k] + Gu u[k]``, driver torque ``C_torque @ x[k]`` (no feedthrough).

    Parameters
    ----------
    dp : driver parameters; ``speed`` [m/s]; ``dt`` [s]; ``delay`` ``"pade"`` or ``"exact"``.

    Attributes
    ----------
    Phi : (n, n); Gu : (n, 4); C_torque : (n,); n : state dimension (with the delay line).
    """

    def __init__(self, dp: DriverParams, speed: float, dt: float, delay: str = "exact") -> None:
        if delay not in ("pade", "exact"):
            raise InputError(f"delay must be 'pade' or 'exact', got {delay!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise InputError(f"dt must be > 0, got {dt!r}")
        self.params, self.speed, self.dt, self.delay = dp, float(speed), float(dt), delay
        if delay == "pade":
            dm = driver_matrices(dp, speed, "pade")
            self.Phi, self.Gu = c2d_zoh(dm.A, dm.B, dt)
            self.C_torque = dm.C[0].copy()
        else:
            if dt > dp.tau_p + 1e-12:
                raise InputError(f"dt = {dt} s exceeds tau_p = {dp.tau_p} s: the exact delay needs dt <= tau_p")
            dm = driver_matrices(dp, speed, "split")
            Phi_x, Gx = c2d_zoh(dm.A, dm.B[:, :4], dt)
            _, h0, h1 = c2d_foh(dm.A, dm.B[:, 4:5], dt)
            # the command u_v = C[1] x + D[1] u closes the loop through the delay line
            self.Phi, self.Gu = delay_line(Phi_x, Gx, h0[:, 0], h1[:, 0], dm.C[1], dm.D[1, :4], dp.tau_p, dt)
            self.C_torque = np.zeros(self.Phi.shape[0])
            self.C_torque[: dm.A.shape[0]] = dm.C[0]
        self.n = self.Phi.shape[0]
        self.x = np.zeros(self.n)

    @property
    def torque(self) -> float:
        """Driver torque at the current sample [N m] (before any remnant)."""
        return float(self.C_torque @ self.x)

    def step(self, theta_far: float, theta_near: float, steering_angle: float, aligning_minus_assist: float) -> float:
        """Advance one sample with the inputs held; returns the torque at the new sample [N m]."""
        u = np.array([theta_far, theta_near, steering_angle, aligning_minus_assist], dtype=float)
        self.x = self.Phi @ self.x + self.Gu @ u
        return self.torque

    def reset(self) -> None:
        self.x = np.zeros(self.n)


class FastDriver:
    """The :class:`DriverStepper` update in Python floats (:func:`services.lti.affine`).

    ``step(x, u0, u1, u2, u3) -> x_next`` (tuples of ``n`` floats); ``torque(x) -> float``
    (``C_torque @ x`` [N m]).
    """

    def __init__(self, stepper: DriverStepper) -> None:
        n = stepper.n
        xs = state_names(n)
        pre = [unpack(n)]
        self.n = n
        self.step = affine([(stepper.Phi, xs), (stepper.Gu, ["u0", "u1", "u2", "u3"])],
                           ["x", "u0", "u1", "u2", "u3"], prelude=pre, name="driver_step")
        self.torque = affine([(stepper.C_torque, xs)], ["x"], prelude=pre, scalar=True, name="driver_torque")


class RemnantGenerator:
    """Seeded driver remnant [N m], sample by sample: white noise through a first-order
    low-pass at ``cutoff_hz`` [Hz], stationary from the first sample, rms ``rms`` [N m];
    ``dt`` [s], ``seed`` of :func:`numpy.random.default_rng`.

    :func:`remnant` gives the same sequence in one call.
    """

    def __init__(self, dt: float, rms: float, cutoff_hz: float, seed: int) -> None:
        self.a = math.exp(-2.0 * math.pi * cutoff_hz * dt)
        self.rms = float(rms)
        self.gain = math.sqrt((1.0 + self.a) / (1.0 - self.a)) * (1.0 - self.a)
        self.rng = np.random.default_rng(seed)
        self.y = self.rng.standard_normal()   # stationary start (unit variance)

    def next(self) -> float:
        """The remnant at the current sample [N m], then advance."""
        out = self.rms * self.y
        self.y = self.a * self.y + self.gain * self.rng.standard_normal()
        return out


def remnant(n: int, dt: float, rms: float, cutoff_hz: float, seed: int) -> np.ndarray:
    """``n`` samples (n,) [N m] of :class:`RemnantGenerator` (vectorised; zeros when ``rms`` is 0)."""
    if rms == 0.0:
        return np.zeros(n)
    gen = RemnantGenerator(dt, rms, cutoff_hz, seed)
    w = gen.rng.standard_normal(n - 1) * gen.gain
    y = np.empty(n)
    y[0] = gen.y
    if n > 1:
        y[1:] = first_order(gen.a, w, gen.y)
    return gen.rms * y
