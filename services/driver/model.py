"""Cybernetic driver model and the driver-vehicle-road (DVR) assembly.

Perception ("T1" in the paper's Fig. 1)::

    theta_near = psi_L + y_L / l_s
    theta_far  = D_far * rho_far          (rho_far: curvature at the vehicle, or previewed)

Driver (REFERENCE section 2)::

    delta_sw = e^{-tau_p s} [ K_a theta_far - (K_c/v) ((T_L s + 1)/(T_I s + 1) + K_i/s) theta_near ]
    Gamma_d  = 1/(T_N s + 1) [ K_r v delta_sw + K_t (delta_sw - delta_d) - (Gamma_s - Gamma_a) ]

Two forms of the delay:

``"pade"``
    first-order Pade, state ``x2``: ``x2' = (2/tau_p)(u_v - x2)``, ``delta_sw = 2 x2 - u_v``.
    Used for synthesis and as the simulator default.
``"split"``
    no delay inside the model: the un-delayed command ``u_v`` is an output and the
    delayed ``delta_sw`` an input, so a discrete simulation closes the loop through an
    exact delay line (:mod:`services.simulate`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..vehicle.model import STATES as VEHICLE_STATES
from ..vehicle.model import vehicle_road_matrices
from ..vehicle.params import LS2N, ParameterError, VehicleParams, check_speed
from .params import NOMINAL, DriverParams

if TYPE_CHECKING:   # python-control, imported where a StateSpace is built (1 s of import)
    import control

DRIVER_INPUTS = ("theta_far", "theta_near", "steering_angle", "aligning_minus_assist")
DELAYS = ("pade", "split")

#: Inputs of the DVR model, in order. ``far_curvature`` feeds theta_far (equal to
#: ``curvature`` in design models); ``driver_remnant`` adds to the driver torque;
#: ``delayed_command`` exists only in the ``"split"`` form.
DVR_INPUTS = ("assist_torque", "wind_force", "curvature", "far_curvature", "driver_remnant")
#: Outputs of the DVR model, in order (``command`` only in the ``"split"`` form).
DVR_OUTPUTS = VEHICLE_STATES + (
    "driver_torque", "aligning_torque", "lateral_offset_cg", "lateral_acceleration",
    "theta_near", "theta_far",
)


@dataclass(frozen=True)
class DriverMatrices:
    """Driver state space ``x_d' = A x_d + B u``, ``[Gamma_d, u_v, delta_sw] = C x_d + D u``.

    Inputs ``u = [theta_far, theta_near, delta_d, Gamma_s - Gamma_a]`` ([rad], [rad], [rad],
    [N m]) plus, in the split form, ``delta_sw`` [rad] (the delayed command) as a fifth input;
    ``n`` states (3 or 4 with the integral, one fewer in the split form), ``m`` inputs (4 or 5).

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix [1/s].
    B : ndarray, shape (n, m)
        Input matrix.
    C : ndarray, shape (3, n)
        Output matrix of ``[driver_torque [N m], command [rad], steering_command [rad]]``.
    D : ndarray, shape (3, m)
        Feedthrough matrix.
    states, inputs : tuple of str
        Names of the n states and the m inputs.
    outputs : tuple of str, default ("driver_torque", "command", "steering_command")
        Names of the 3 outputs.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...] = ("driver_torque", "command", "steering_command")


def driver_matrices(dp: DriverParams = NOMINAL, speed: float = 18.0, delay: str = "pade") -> DriverMatrices:
    """The driver model matrices at one speed (see the module doc).

    Parameters
    ----------
    dp : DriverParams, default NOMINAL
        Driver parameters (SI units: gains, time constants [s], delay tau_p [s]).
    speed : float, default 18.0
        Longitudinal speed [m/s], > 0.
    delay : {"pade", "split"}, default "pade"
        Form of the driver's delay (see the module doc).

    Returns
    -------
    DriverMatrices

    Raises
    ------
    ParameterError
        If ``delay`` is unknown or ``speed`` is not > 0.
    """
    v = check_speed(speed)
    if delay not in DELAYS:
        raise ParameterError(f"delay must be one of {DELAYS}, got {delay!r}")
    states = ["x1"] + (["x_int"] if dp.integral else []) + (["x2"] if delay == "pade" else []) + ["driver_torque_state"]
    inputs = list(DRIVER_INPUTS) + (["steering_command"] if delay == "split" else [])
    n, m = len(states), len(inputs)
    ix = {s: i for i, s in enumerate(states)}
    kc = dp.K_c / v
    # u_v = K_a th_far - kc [ (T_L/T_I) th_near + (1 - T_L/T_I) x1 + K_i x_int ]
    uv_x = np.zeros(n)
    uv_u = np.zeros(m)
    uv_x[ix["x1"]] = -kc * (1.0 - dp.T_L / dp.T_I)
    if dp.integral:
        uv_x[ix["x_int"]] = -kc * dp.K_i
    uv_u[0] = dp.K_a
    uv_u[1] = -kc * dp.T_L / dp.T_I
    # delta_sw
    if delay == "pade":
        dsw_x = -uv_x.copy()
        dsw_x[ix["x2"]] += 2.0
        dsw_u = -uv_u.copy()
    else:
        dsw_x = np.zeros(n)
        dsw_u = np.zeros(m)
        dsw_u[4] = 1.0
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    A[ix["x1"], ix["x1"]] = -1.0 / dp.T_I
    B[ix["x1"], 1] = 1.0 / dp.T_I
    if dp.integral:
        B[ix["x_int"], 1] = 1.0
    if delay == "pade":
        k = 2.0 / dp.tau_p
        A[ix["x2"], :] = k * uv_x
        A[ix["x2"], ix["x2"]] -= k
        B[ix["x2"], :] = k * uv_u
    g = ix["driver_torque_state"]
    kk = dp.K_r * v + dp.K_t
    A[g, :] = kk * dsw_x / dp.T_N
    A[g, g] -= 1.0 / dp.T_N
    B[g, :] = kk * dsw_u / dp.T_N
    B[g, 2] -= dp.K_t / dp.T_N
    B[g, 3] -= 1.0 / dp.T_N
    C = np.zeros((3, n))
    D = np.zeros((3, m))
    C[0, g] = 1.0
    C[1], D[1] = uv_x, uv_u
    C[2], D[2] = dsw_x, dsw_u
    return DriverMatrices(A=A, B=B, C=C, D=D, states=tuple(states), inputs=tuple(inputs))


def driver_ss(dp: DriverParams = NOMINAL, speed: float = 18.0, delay: str = "pade") -> control.StateSpace:
    """The driver alone as a named python-control state-space system.

    Parameters
    ----------
    dp : DriverParams, default NOMINAL
        Driver parameters (SI units: gains, time constants [s], delay tau_p [s]).
    speed : float, default 18.0
        Longitudinal speed [m/s], > 0.
    delay : {"pade", "split"}, default "pade"
        Form of the driver's delay (see the module doc).

    Returns
    -------
    control.StateSpace
        Continuous time; outputs ``driver_torque`` [N m], ``command`` and ``steering_command`` [rad].
    """
    m = driver_matrices(dp, speed, delay)
    import control

    return control.ss(m.A, m.B, m.C, m.D, inputs=list(m.inputs), outputs=list(m.outputs),
                      states=list(m.states), name="driver")


@dataclass(frozen=True)
class DVRModel:
    """Continuous driver-vehicle-road model ``x' = A x + B u``, ``y = C x + D u``.

    ``states``/``inputs``/``outputs`` name every row and column (see :data:`DVR_INPUTS` and
    :data:`DVR_OUTPUTS`; units of the vehicle names in :data:`services.vehicle.model.UNITS`); the
    first 6 states are the vehicle-road state ``x_vr``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix (n = 6 vehicle + driver states, 9 with the nominal Pade driver).
    B : ndarray, shape (n, m)
        Input matrix (m = 5, 6 in the split form).
    C : ndarray, shape (p, n)
        Output matrix (p = 12, 13 in the split form).
    D : ndarray, shape (p, m)
        Feedthrough matrix.
    states, inputs, outputs : tuple of str
        Names of the n states, m inputs and p outputs.
    speed : float
        Longitudinal speed [m/s].
    delay : {"pade", "split"}
        Form of the driver's delay.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    speed: float
    delay: str

    def ss(self) -> control.StateSpace:
        """As a named python-control system.

        Returns
        -------
        control.StateSpace
            Continuous time, named ``dvr``.
        """
        import control

        return control.ss(self.A, self.B, self.C, self.D, inputs=list(self.inputs),
                          outputs=list(self.outputs), states=list(self.states), name="dvr")

    def output_index(self, name: str) -> int:
        """Row of an output.

        Parameters
        ----------
        name : str
            One of ``outputs``.

        Returns
        -------
        int
        """
        return self.outputs.index(name)

    def input_index(self, name: str) -> int:
        """Column of an input.

        Parameters
        ----------
        name : str
            One of ``inputs``.

        Returns
        -------
        int
        """
        return self.inputs.index(name)


def driver_vehicle_road(
    vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL, speed: float = 18.0, delay: str = "pade"
) -> DVRModel:
    """Assemble the driver-vehicle-road model (9 states with the nominal Pade driver).

    Parameters
    ----------
    vp : VehicleParams, default LS2N
        Vehicle parameters (SI units).
    dp : DriverParams, default NOMINAL
        Driver parameters (SI units: gains, time constants [s], delay tau_p [s]).
    speed : float, default 18.0
        Longitudinal speed [m/s], > 0.
    delay : {"pade", "split"}, default "pade"
        Form of the driver's delay (see the module doc).

    Returns
    -------
    DVRModel
    """
    vm = vehicle_road_matrices(vp, speed)
    dm = driver_matrices(dp, speed, delay)
    nv, nd = 6, len(dm.states)
    inputs = list(DVR_INPUTS) + (["delayed_command"] if delay == "split" else [])
    outputs = list(DVR_OUTPUTS) + (["command"] if delay == "split" else [])
    m = len(inputs)
    iA, iW, iR, iF, iN = range(5)
    # perception rows: theta_far = D_far * rho_far ; theta_near = psi_L + y_L / l_s
    th_near_x = np.array([0, 0, 1.0, 1.0 / vp.l_s, 0, 0])
    # driver input vector u_d = Px x_vr + Pu u  (4 or 5 entries)
    md = len(dm.inputs)
    Px = np.zeros((md, nv))
    Pu = np.zeros((md, m))
    Pu[0, iF] = dp.D_far
    Px[1] = th_near_x
    Px[2, 4] = 1.0
    Px[3] = vm.C_gs
    Pu[3, iA] = -1.0
    if delay == "split":
        Pu[4, m - 1] = 1.0
    # driver torque total = Gd_state + remnant
    gd_x = np.concatenate([np.zeros(nv), dm.C[0]])
    n = nv + nd
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    A[:nv, :nv] = vm.A
    A[:nv, :] += np.outer(vm.B_t, gd_x)          # column torque includes Gamma_d
    B[:nv, iA] += vm.B_t
    B[:nv, iN] += vm.B_t
    B[:nv, iW] += vm.B_w
    B[:nv, iR] += vm.B_rho
    A[nv:, :nv] = dm.B @ Px
    A[nv:, nv:] = dm.A
    B[nv:, :] = dm.B @ Pu
    rows_C, rows_D = [], []
    for i in range(nv):
        rows_C.append(np.eye(n)[i]); rows_D.append(np.zeros(m))
    d_torque = np.zeros(m); d_torque[iN] = 1.0
    rows_C.append(gd_x); rows_D.append(d_torque)
    rows_C.append(np.concatenate([vm.C_gs, np.zeros(nd)])); rows_D.append(np.zeros(m))
    rows_C.append(np.concatenate([vm.C_ycg, np.zeros(nd)])); rows_D.append(np.zeros(m))
    # a_y = v (beta' + r): beta' row of the full A and B
    ay_c = speed * (A[0] + np.eye(n)[1])
    ay_d = speed * B[0]
    rows_C.append(ay_c); rows_D.append(ay_d)
    rows_C.append(np.concatenate([th_near_x, np.zeros(nd)])); rows_D.append(np.zeros(m))
    d_far = np.zeros(m); d_far[iF] = dp.D_far
    rows_C.append(np.zeros(n)); rows_D.append(d_far)
    if delay == "split":
        cmd_x = np.concatenate([dm.D[1] @ Px, dm.C[1]])
        cmd_u = dm.D[1] @ Pu
        rows_C.append(cmd_x); rows_D.append(cmd_u)
    C = np.vstack(rows_C)
    D = np.vstack(rows_D)
    states = tuple(VEHICLE_STATES) + dm.states
    return DVRModel(A=A, B=B, C=C, D=D, states=states, inputs=tuple(inputs), outputs=tuple(outputs),
                    speed=float(speed), delay=delay)


def dvr_design_ss(vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL, speed: float = 18.0) -> control.StateSpace:
    """The Pade DVR model for synthesis.

    Parameters
    ----------
    vp : VehicleParams, default LS2N
        Vehicle parameters (SI units).
    dp : DriverParams, default NOMINAL
        Driver parameters.
    speed : float, default 18.0
        Longitudinal speed [m/s], > 0.

    Returns
    -------
    control.StateSpace
        Inputs ``[assist_torque [N m], curvature [1/m], wind_force [N]]`` (theta_far from the
        curvature at the vehicle, no remnant), all :data:`DVR_OUTPUTS`.
    """
    import control

    m, B, D = dvr_design_matrices(vp, dp, speed)
    return control.ss(m.A, B, m.C, D, inputs=["assist_torque", "curvature", "wind_force"],
                      outputs=list(m.outputs), states=list(m.states), name="dvr_design")


def dvr_design_matrices(vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL, speed: float = 18.0):
    """The arrays of :func:`dvr_design_ss` without python-control.

    Parameters
    ----------
    vp : VehicleParams, default LS2N
        Vehicle parameters (SI units).
    dp : DriverParams, default NOMINAL
        Driver parameters.
    speed : float, default 18.0
        Longitudinal speed [m/s], > 0.

    Returns
    -------
    m : the :func:`driver_vehicle_road` model (``"pade"``): ``m.A``, ``m.C``, ``m.outputs``, ``m.states``
    B : ndarray, shape (n, 3)
        From ``[assist_torque, curvature, wind_force]`` (the far point's curvature folded into
        the curvature column).
    D : ndarray, shape (len(m.outputs), 3)
    """
    m = driver_vehicle_road(vp, dp, speed, "pade")
    B = m.B[:, [0, 2, 1]].copy()
    B[:, 1] += m.B[:, 3]
    D = m.D[:, [0, 2, 1]].copy()
    D[:, 1] += m.D[:, 3]
    return m, B, D
