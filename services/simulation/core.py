"""In-process closed loop: vehicle-road + driver + assistance, deterministic and fast.

Two discretisation schemes, both exact for their hold assumptions:

``"monolithic"`` (default)
    the whole driver-vehicle-road model is discretised at once; curvature, wind and
    driver remnant are first-order held, the assistance torque zero-order held.
``"cosim"``
    vehicle and driver are discretised separately and exchange samples every step
    (the driver's inputs and the column torques zero-order held), exactly as the
    distributed services do over the bus; a lockstep distributed run reproduces it.

Two forms of the driver's visual delay: ``"pade"`` (the design model's first-order
Pade) and ``"exact"`` (a delay line of the sampled command, linearly interpolated
for a fractional number of samples, first-order held into the neuromuscular part).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..driver.model import driver_vehicle_road
from ..driver.params import NOMINAL, DriverParams
from ..driver.stepper import DriverStepper, remnant
from ..errors import InputError
from ..lti import Limits, c2d_foh, c2d_zoh, delay_line
from ..road.tracks import Track
from ..vehicle.model import STATES, vehicle_road_matrices
from ..vehicle.params import LS2N, VehicleParams
from ..vehicle.stepper import VehicleStepper
from .discrete import run_loop
from ..laws import AssistanceLaw, LawContext, NoAssist
from .signals import SIGNAL_UNITS  # noqa: F401  (re-exported: the units of SimResult.signals)

SCHEMES = ("monolithic", "cosim")
DELAYS = ("pade", "exact")

@dataclass(frozen=True)
class Scenario:
    """One simulated run.

    Attributes
    ----------
    track : the road.
    speed : constant longitudinal speed [m/s] (> 0).
    dt : sample time [s] (0 < dt <= 0.05).
    duration : simulated time [s]; ``None`` drives the track once (length / speed).
    vehicle, driver : parameter sets.
    assist : the assistance law (default none).
    delay : ``"pade"`` or ``"exact"`` driver delay; ``scheme`` ``"monolithic"`` or ``"cosim"``.
    torque_cap : assistance torque bound [N m]; ``torque_slew`` its rate bound [N m/s].
    wind : side wind [N] as a constant or a callable of the time array.
    remnant_rms : driver remnant, N m rms of white noise through a first-order low-pass
        at ``remnant_cutoff_hz``, seeded by ``seed`` (0 disables).
    """

    track: Track
    speed: float = 18.0
    dt: float = 0.01
    duration: float | None = None
    vehicle: VehicleParams = LS2N
    driver: DriverParams = NOMINAL
    assist: AssistanceLaw = field(default_factory=NoAssist)
    delay: str = "pade"
    scheme: str = "monolithic"
    torque_cap: float = 10.0
    torque_slew: float = 100.0
    wind: float | Callable[[np.ndarray], np.ndarray] = 0.0
    remnant_rms: float = 0.0
    remnant_cutoff_hz: float = 1.0
    seed: int = 0

    def validate(self) -> None:
        def num(name: str, value: Any, lo: float, hi: float = math.inf, lo_open: bool = True) -> None:
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise InputError(f"{name} must be a number, got {value!r}") from None
            ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
            if not ok:
                rel = ">" if lo_open else ">="
                bound = f"{rel} {lo}" + (f" and <= {hi}" if math.isfinite(hi) else "")
                raise InputError(f"{name} must be finite, {bound}; got {value!r}")

        num("speed", self.speed, 0.0)
        num("dt", self.dt, 0.0, 0.05)
        if self.duration is not None:
            num("duration", self.duration, 0.0)
        if not (float(self.torque_cap) > 0):
            raise InputError(f"torque_cap must be > 0, got {self.torque_cap!r}")
        if not (float(self.torque_slew) > 0):
            raise InputError(f"torque_slew must be > 0, got {self.torque_slew!r}")
        num("remnant_rms", self.remnant_rms, 0.0, lo_open=False)
        num("remnant_cutoff_hz", self.remnant_cutoff_hz, 0.0)
        if self.delay not in DELAYS:
            raise InputError(f"delay must be one of {', '.join(DELAYS)}, got {self.delay!r}")
        if self.scheme not in SCHEMES:
            raise InputError(f"scheme must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        if self.delay == "exact" and self.dt > self.driver.tau_p + 1e-12:
            raise InputError(f"dt = {self.dt} s exceeds the driver delay tau_p = {self.driver.tau_p} s; "
                             "the exact delay needs dt <= tau_p (or use delay 'pade')")

    @property
    def steps(self) -> int:
        duration = self.duration if self.duration is not None else self.track.length / float(self.speed)
        return max(int(round(duration / self.dt)), 1)


@dataclass
class SimResult:
    """Named time series of one run (each an (N,) array, units in :data:`SIGNAL_UNITS`)."""

    signals: dict[str, np.ndarray]
    scenario: Scenario
    wall_s: float
    linear_fraction: float

    @property
    def t(self) -> np.ndarray:
        return self.signals["t"]

    @property
    def steps(self) -> int:
        return int(self.t.size)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]

    def indicators(self, deadband: float = 0.0) -> dict[str, float]:
        """Sharing and lane-keeping indicators of the run (see :mod:`services.metrics.indicators`)."""
        from ..metrics.indicators import run_indicators

        return run_indicators(self.signals, self.scenario.dt, deadband=deadband)


@dataclass(frozen=True)
class _Loop:
    """A scheme written as the closed loop of :func:`services.simulation.discrete.run_loop`."""

    Phi: np.ndarray
    B_a: np.ndarray
    G0: np.ndarray  # (n, m) on known inputs u[k]
    G1: np.ndarray  # (n, m) on known inputs u[k+1]
    iv: np.ndarray  # indices of the six vehicle states in X
    igd: int        # index of the driver torque state in X


KNOWN = ("wind_force", "curvature", "far_curvature", "driver_remnant")


def _monolithic(sc: Scenario) -> _Loop:
    dvr = driver_vehicle_road(sc.vehicle, sc.driver, sc.speed, "pade" if sc.delay == "pade" else "split")
    n = dvr.A.shape[0]
    iA = dvr.input_index("assist_torque")
    known = [dvr.input_index(k) for k in KNOWN]
    Phi_c, Ga = c2d_zoh(dvr.A, dvr.B[:, [iA]], sc.dt)
    if sc.delay == "pade":
        Phi, G0, G1 = c2d_foh(dvr.A, dvr.B[:, known], sc.dt)
        return _Loop(Phi=Phi, B_a=Ga[:, 0], G0=G0, G1=G1, iv=np.arange(6),
                     igd=dvr.states.index("driver_torque_state"))
    # exact delay: close the split model through a delay line of its command u_v
    idel = dvr.input_index("delayed_command")
    Phi_x, H0, H1 = c2d_foh(dvr.A, dvr.B[:, known + [idel]], sc.dt)
    ic = dvr.output_index("command")
    Phi, G0 = delay_line(Phi_x, H0[:, :-1], H0[:, -1], H1[:, -1], dvr.C[ic], dvr.D[ic, known],
                         sc.driver.tau_p, sc.dt)
    G1 = np.zeros_like(G0)
    G1[:n] = H1[:, :-1]
    B_a = np.zeros(Phi.shape[0])
    B_a[:n] = Ga[:, 0]
    return _Loop(Phi=Phi, B_a=B_a, G0=G0, G1=G1, iv=np.arange(6), igd=dvr.states.index("driver_torque_state"))


def _cosim(sc: Scenario) -> _Loop:
    """Vehicle and driver discretised separately, coupled by samples (see module doc)."""
    vp, dp, v, dt = sc.vehicle, sc.driver, sc.speed, sc.dt
    veh = VehicleStepper(vp, v, dt)
    vm = veh.m
    Phi_v, Gt, Gv0, Gv1 = veh.Phi, veh.Gt[:, None], veh.G0, veh.G1
    drv = DriverStepper(dp, v, dt, delay=sc.delay)
    nd = drv.n
    N = 6 + nd
    Phi = np.zeros((N, N))
    G0 = np.zeros((N, len(KNOWN)))
    G1 = np.zeros((N, len(KNOWN)))
    B_a = np.zeros(N)
    Phi[:6, :6] = Phi_v
    G0[:6, 0:2] = Gv0
    G1[:6, 0:2] = Gv1
    # column torque = Gd (driver output row) + remnant + a
    Phi[:6, 6:] += np.outer(Gt[:, 0], drv.C_torque)
    G0[:6, 3] += Gt[:, 0]
    B_a[:6] += Gt[:, 0]
    # driver inputs u_d = [theta_far, theta_near, delta_d, Gamma_s - a] (ZOH)
    th_near = np.array([0, 0, 1.0, 1.0 / vp.l_s, 0, 0])
    Px = np.vstack([np.zeros(6), th_near, np.eye(6)[4], vm.C_gs])
    Pk = np.zeros((4, len(KNOWN)))
    Pk[0, 2] = dp.D_far
    Pa = np.array([0.0, 0.0, 0.0, -1.0])
    Phi[6:, 6:] = drv.Phi
    Phi[6:, :6] = drv.Gu @ Px
    G0[6:] = drv.Gu @ Pk
    B_a[6:] = drv.Gu @ Pa
    igd = 6 + int(np.flatnonzero(drv.C_torque)[0])
    return _Loop(Phi=Phi, B_a=B_a, G0=G0, G1=G1, iv=np.arange(6), igd=igd)


def build_loop(sc: Scenario) -> _Loop:
    return _monolithic(sc) if sc.scheme == "monolithic" else _cosim(sc)


def known_inputs(sc: Scenario, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time (n+1,), path distance (n+1,) and the known inputs (n+1, 4) in :data:`KNOWN` order."""
    t = np.arange(n + 1) * sc.dt
    s = sc.speed * t
    rho = sc.track.curvature_at(s)
    rho_far = sc.track.curvature_at(s + sc.speed * sc.driver.preview_time) if sc.driver.preview_time else rho
    if callable(sc.wind):
        wind = np.broadcast_to(np.asarray(sc.wind(t), dtype=float), t.shape).copy()
        if not np.all(np.isfinite(wind)):
            raise InputError("wind: the wind function returned non-finite values")
    else:
        wind = np.full(t.shape, float(sc.wind))
    rem = remnant(n + 1, sc.dt, float(sc.remnant_rms), float(sc.remnant_cutoff_hz), int(sc.seed))
    return t, s, np.column_stack([wind, rho, rho_far, rem])


def simulate(sc: Scenario, force_steps: bool = False) -> SimResult:
    """Run a scenario; returns every signal sampled at ``t = k dt``, ``k = 0..N-1``."""
    sc.validate()
    t0 = time.perf_counter()
    n = sc.steps
    loop = build_loop(sc)
    t, s, U = known_inputs(sc, n)
    ctx = LawContext(t=t[:n], s=s[:n], curvature=U[:n, 1], track=sc.track, speed=float(sc.speed),
                     dt=float(sc.dt), vehicle=sc.vehicle, driver=sc.driver)
    law = sc.assist.affine(ctx)
    K = np.zeros(loop.Phi.shape[0])
    K[loop.iv] = np.asarray(law.K, dtype=float).reshape(6)
    g = np.asarray(law.g, dtype=float).reshape(n)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(g))):
        raise InputError(f"assist: law {sc.assist.name!r} produced non-finite gains or feedforward")
    W = U[:n] @ loop.G0.T + U[1:] @ loop.G1.T
    integral = None
    if law.integral is not None:
        ip = law.integral
        ref = np.asarray(ip.ref, dtype=float).reshape(n)
        if not (math.isfinite(float(ip.k_I)) and np.all(np.isfinite(ref))):
            raise InputError(f"assist: law {sc.assist.name!r} produced a non-finite integral gain or reference")
        c_row = np.zeros(loop.Phi.shape[0])
        c_row[loop.iv[int(ip.state)]] = 1.0
        integral = (float(ip.k_I), c_row, ref)
    res = run_loop(loop.Phi, loop.B_a, W, K, g, np.zeros(loop.Phi.shape[0]),
                   Limits(float(sc.torque_cap), float(sc.torque_slew)), sc.dt, force_steps=force_steps,
                   integral=integral)
    sig = _signals(sc, loop, res, t[:n], s[:n], U[:n], law)
    return SimResult(signals=sig, scenario=sc, wall_s=time.perf_counter() - t0,
                     linear_fraction=res.linear_fraction)


def _signals(sc, loop, res, t, s, U, law) -> dict[str, np.ndarray]:
    vm = vehicle_road_matrices(sc.vehicle, sc.speed)
    xv = res.X[:, loop.iv]
    sig: dict[str, np.ndarray] = {"t": t, "s": s, "curvature": U[:, 1], "far_curvature": U[:, 2],
                                  "wind_force": U[:, 0]}
    for i, name in enumerate(STATES):
        sig[name] = xv[:, i]
    sig["driver_remnant"] = U[:, 3]
    sig["driver_torque"] = res.X[:, loop.igd] + U[:, 3]
    sig["assist_torque"] = res.a
    sig["assist_command"] = res.command
    sig["assist_limited"] = res.limited.astype(float)
    ff = law.parts.get("feedforward_torque", np.zeros(t.size))
    sig["feedforward_torque"] = np.asarray(ff, dtype=float)
    sig["feedback_torque"] = res.a - sig["feedforward_torque"]
    for name, arr in law.parts.items():
        if name != "feedforward_torque":
            sig[name] = np.asarray(arr, dtype=float)
    if law.integral is not None:
        sig["integral_torque"] = float(law.integral.k_I) * res.X[:, -1]
    sig["aligning_torque"] = xv @ vm.C_gs
    sig["lateral_offset_cg"] = xv @ vm.C_ycg
    sig["lateral_acceleration"] = xv @ vm.C_ay + vm.D_ay_w * U[:, 0]
    sig["theta_near"] = xv[:, 2] + xv[:, 3] / sc.vehicle.l_s
    sig["theta_far"] = sc.driver.D_far * U[:, 2]
    return sig
