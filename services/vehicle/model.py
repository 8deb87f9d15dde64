"""Vehicle-road model (paper eq. 1, REFERENCE section 1).

State ``x_vr = [beta, r, psi_L, y_L, delta_d, delta_d_dot]``; inputs the
total column torque ``Gamma_a + Gamma_d`` [N m], the side wind ``F_w`` [N]
and the road curvature ``rho`` [1/m]. Left is positive throughout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .params import LS2N, VehicleParams, check_speed

if TYPE_CHECKING:   # python-control, imported where a StateSpace is built (1 s of import)
    import control

#: State names, in order (SI units: rad, rad/s, rad, m, rad, rad/s).
STATES = ("slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle", "steering_rate")
#: Input names, in order.
INPUTS = ("column_torque", "wind_force", "curvature")
#: Output names: the six states, then the derived outputs.
OUTPUTS = STATES + ("aligning_torque", "lateral_offset_cg", "lateral_acceleration")
#: Units of every state, input and output by name.
UNITS = {
    "slip_angle": "rad", "yaw_rate": "rad/s", "heading_error": "rad", "lateral_offset": "m",
    "steering_angle": "rad", "steering_rate": "rad/s", "column_torque": "N m", "wind_force": "N",
    "curvature": "1/m", "aligning_torque": "N m", "lateral_offset_cg": "m",
    "lateral_acceleration": "m/s^2",
}


@dataclass(frozen=True)
class VehicleRoadMatrices:
    """Matrices of the vehicle-road model at one speed.

    ``x' = A x + B_t T + B_w F_w + B_rho rho`` with ``T`` the column torque [N m], ``F_w`` the
    side wind [N] and ``rho`` the road curvature [1/m]; the state is :data:`STATES` (SI units).

    Parameters
    ----------
    A : ndarray, shape (6, 6)
        State matrix [1/s and mixed SI units of :data:`STATES`].
    B_t : ndarray, shape (6,)
        Input column of the column torque [per N m].
    B_w : ndarray, shape (6,)
        Input column of the side wind [per N].
    B_rho : ndarray, shape (6,)
        Input column of the road curvature [per 1/m].
    C_gs : ndarray, shape (6,)
        Output row of the self-aligning torque Gamma_s [N m].
    C_ycg : ndarray, shape (6,)
        Output row of the lateral offset of the centre of gravity y_CG [m].
    C_ay : ndarray, shape (6,)
        Output row of the lateral acceleration ``v (beta' + r)`` [m/s^2].
    D_ay_w : float
        Feedthrough of the side wind to the lateral acceleration [m/s^2 per N].
    D_ay_rho : float
        Feedthrough of the curvature to the lateral acceleration [m/s^2 per 1/m].
    speed : float
        Longitudinal speed the matrices hold at [m/s].
    """

    A: np.ndarray
    B_t: np.ndarray
    B_w: np.ndarray
    B_rho: np.ndarray
    C_gs: np.ndarray
    C_ycg: np.ndarray
    C_ay: np.ndarray
    D_ay_w: float
    D_ay_rho: float
    speed: float


def vehicle_road_matrices(p: VehicleParams = LS2N, speed: float = 18.0) -> VehicleRoadMatrices:
    """The vehicle-road matrices (paper eq. 1) at one longitudinal speed.

    Parameters
    ----------
    p : VehicleParams, default LS2N
        Vehicle parameters (SI units).
    speed : float, default 18.0
        Longitudinal speed [m/s], > 0.

    Returns
    -------
    VehicleRoadMatrices
    """
    v = check_speed(speed)
    cf, cr = p.c_f, p.c_r
    a11 = -2.0 * (cf + cr) / (p.M * v)
    a12 = -1.0 + 2.0 * (p.l_r * cr - p.l_f * cf) / (p.M * v * v)
    a21 = 2.0 * (p.l_r * cr - p.l_f * cf) / p.I_z
    a22 = -2.0 * (p.l_r**2 * cr + p.l_f**2 * cf) / (p.I_z * v)
    b1 = 2.0 * cf / (p.M * v)
    b2 = 2.0 * cf * p.l_f / p.I_z
    T_sb = 2.0 * p.K_m * cf * p.eta_t / p.R_s
    T_sr = T_sb * p.l_f / v

    A = np.zeros((6, 6))
    A[0, :] = [a11, a12, 0.0, 0.0, b1 / p.R_s, 0.0]
    A[1, :] = [a21, a22, 0.0, 0.0, b2 / p.R_s, 0.0]
    A[2, :] = [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    A[3, :] = [v, p.l_s, v, 0.0, 0.0, 0.0]
    A[4, :] = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    # Gamma_s = T_sb (delta_d / R_s - beta) - T_sr r
    C_gs = np.array([-T_sb, -T_sr, 0.0, 0.0, T_sb / p.R_s, 0.0])
    A[5, :] = (-C_gs - np.array([0, 0, 0, 0, 0, p.B_s])) / p.I_s

    B_t = np.array([0, 0, 0, 0, 0, 1.0 / p.I_s])
    B_w = np.array([1.0 / (p.M * v), p.l_w / p.I_z, 0, 0, 0, 0])
    B_rho = np.array([0, 0, -v, -p.l_s * v, 0, 0])
    C_ycg = np.array([0, 0, -p.l_s, 1.0, 0, 0])
    # a_y = v (beta' + r)
    C_ay = v * (A[0, :] + np.array([0, 1.0, 0, 0, 0, 0]))
    return VehicleRoadMatrices(
        A=A, B_t=B_t, B_w=B_w, B_rho=B_rho, C_gs=C_gs, C_ycg=C_ycg, C_ay=C_ay,
        D_ay_w=v * B_w[0], D_ay_rho=0.0, speed=v,
    )


def vehicle_road_ss(p: VehicleParams = LS2N, speed: float = 18.0) -> control.StateSpace:
    """The vehicle-road model as a named python-control state-space system.

    Parameters
    ----------
    p : VehicleParams, default LS2N
        Vehicle parameters (SI units).
    speed : float, default 18.0
        Longitudinal speed [m/s], > 0.

    Returns
    -------
    control.StateSpace
        Continuous time; 3 inputs :data:`INPUTS` ([N m], [N], [1/m]), 6 states :data:`STATES`,
        9 outputs :data:`OUTPUTS` (units in :data:`UNITS`).
    """
    m = vehicle_road_matrices(p, speed)
    B = np.column_stack([m.B_t, m.B_w, m.B_rho])
    C = np.vstack([np.eye(6), m.C_gs, m.C_ycg, m.C_ay])
    D = np.zeros((9, 3))
    D[8, 1] = m.D_ay_w
    import control

    return control.ss(m.A, B, C, D, inputs=list(INPUTS), outputs=list(OUTPUTS),
                      states=list(STATES), name="vehicle_road")
