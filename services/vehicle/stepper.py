"""The vehicle-road model as a discrete-time stepper (the vehicle service's core).

Column torque (driver + assistance, as received each step) is zero-order held; wind and
curvature, known in advance from the scenario, are first-order held. The in-process
co-simulation (:mod:`services.simulation.core`, scheme ``cosim``) uses the same matrices;
:class:`FastVehicle` is the same update in Python floats (the vehicle node's per-step maths).
"""

from __future__ import annotations

import numpy as np

from ..lti import affine, c2d_foh, c2d_zoh, state_names, unpack
from .model import STATES, vehicle_road_matrices
from .params import VehicleParams


class VehicleStepper:
    """``x[k+1] = Phi x[k] + Gt T[k] + G0 [F_w, rho][k] + G1 [F_w, rho][k+1]``.

    Parameters
    ----------
    vp : vehicle parameters; ``speed`` [m/s]; ``dt`` [s].

    Attributes
    ----------
    x : (6,) state ``[beta, r, psi_L, y_L, delta_d, delta_d_dot]``.
    Phi : (6, 6); Gt : (6,); G0, G1 : (6, 2).
    """

    def __init__(self, vp: VehicleParams, speed: float, dt: float) -> None:
        self.m = vehicle_road_matrices(vp, speed)
        self.params, self.speed, self.dt = vp, float(speed), float(dt)
        self.Phi, Gt = c2d_zoh(self.m.A, self.m.B_t[:, None], dt)
        self.Gt = Gt[:, 0]
        _, self.G0, self.G1 = c2d_foh(self.m.A, np.column_stack([self.m.B_w, self.m.B_rho]), dt)
        self.x = np.zeros(6)

    def step(self, column_torque: float, wind: float, curvature: float, wind_next: float, curvature_next: float) -> np.ndarray:
        """Advance one sample; returns the new state (6,)."""
        self.x = (self.Phi @ self.x + self.Gt * column_torque
                  + self.G0 @ np.array([wind, curvature]) + self.G1 @ np.array([wind_next, curvature_next]))
        return self.x

    def outputs(self, wind: float = 0.0) -> dict[str, float]:
        """Named states and derived outputs at the current sample (SI units)."""
        x = self.x
        out = {name: float(v) for name, v in zip(STATES, x)}
        out["aligning_torque"] = float(self.m.C_gs @ x)
        out["lateral_offset_cg"] = float(self.m.C_ycg @ x)
        out["lateral_acceleration"] = float(self.m.C_ay @ x + self.m.D_ay_w * wind)
        out["theta_near"] = float(x[2] + x[3] / self.params.l_s)
        return out

    def reset(self) -> None:
        self.x = np.zeros(6)


class FastVehicle:
    """The :class:`VehicleStepper` update and outputs in Python floats (:func:`services.lti.affine`).

    ``step(x, torque, wind, rho, wind_next, rho_next) -> x_next`` (tuples of 6 floats);
    ``step_forced(x, torque, f)`` with ``f`` from :meth:`forcing` (precomputed per step);
    ``outputs(x, wind) -> (aligning_torque, lateral_offset_cg, lateral_acceleration)``.
    """

    def __init__(self, stepper: VehicleStepper) -> None:
        xs = state_names(6)
        pre = [unpack(6)]
        self.step = affine([(stepper.Phi, xs), (stepper.Gt[:, None], ["T"]), (stepper.G0, ["w", "r"]),
                            (stepper.G1, ["wn", "rn"])], ["x", "T", "w", "r", "wn", "rn"], prelude=pre,
                           name="vehicle_step")
        fs = state_names(6, "f")
        self.step_forced = affine([(stepper.Phi, xs), (stepper.Gt[:, None], ["T"]), (np.eye(6), fs)],
                                  ["x", "T", "f"], prelude=pre + [unpack(6, "f", "f")], name="vehicle_step_forced")
        self.G0, self.G1 = np.asarray(stepper.G0, dtype=float), np.asarray(stepper.G1, dtype=float)
        m = stepper.m
        C = np.vstack([m.C_gs, m.C_ycg, m.C_ay])
        D = np.array([[0.0], [0.0], [float(m.D_ay_w)]])
        self.outputs = affine([(C, xs), (D, ["w"])], ["x", "w"], prelude=pre, name="vehicle_outputs")

    def forcing(self, wind: float | np.ndarray, rho: np.ndarray) -> list[tuple]:
        """Known forcing ``G0 [w, rho][k] + G1 [w, rho][k+1]`` for each step.

        ``wind`` [N] scalar or (N + 1,), ``rho`` (N + 1,) [1/m]; returns N tuples of 6 floats.
        """
        u = np.column_stack([np.broadcast_to(np.asarray(wind, dtype=float), rho.shape), rho])
        F = u[:-1] @ self.G0.T + u[1:] @ self.G1.T
        return [tuple(r) for r in F.tolist()]
