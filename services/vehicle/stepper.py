"""The vehicle-road model as a discrete-time stepper (the vehicle service's core).

Column torque (driver + assistance, as received each step) is zero-order held; wind and
curvature, known in advance from the scenario, are first-order held. The in-process
co-simulation (:mod:`services.simulation.core`, scheme ``cosim``) uses the same matrices.
"""

from __future__ import annotations

import numpy as np

from ..simulation.discrete import c2d_foh, c2d_zoh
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
