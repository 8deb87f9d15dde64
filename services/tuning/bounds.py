"""What bounds the sharing level of a matrix cell: the rig's torque cap and the driver's steady offset.

Two figures per cell, both computed, neither searched:

* :func:`pm_ceiling` -- the largest ``P_m = int Gamma_a^2 / int Gamma_d^2`` an assistance bounded
  by the rig's cap can reach, *assuming* the total column torque stays what the driver alone
  applies (the virtual driver lowers its torque one for one with a steady assistance: the DC gain
  from ``Gamma_a`` to ``Gamma_d`` of the driver-vehicle-road model is -1, see
  :func:`steady_gains`). Per sample the assistance takes ``Gamma_a = sign(G) min(cap, |G|)`` of the
  driver alone's torque ``G`` and leaves the driver ``G - Gamma_a``. A cell whose ceiling is below
  the goal's ``P_m_min`` cannot meet the goal at that cap, whatever the design.
* :func:`steady_ycg_per_assist` -- the steady lateral offset of the centre of gravity per N m of
  steady assistance torque, ``-C_ycg A^-1 B_a`` of the driver-vehicle-road model: ``2 l_s v /
  (K_c (K_r v + K_t))`` for the nominal driver (0.40 m per N m at 18 m/s, REFERENCE section 4),
  0 for the integral driver (its integrator on the near-point error removes the steady offset).
  A nominal-driver cell where the assistance carries a steady share of the bend's torque pays for
  it with lateral offset, so ``P_m_min`` and ``mean |y_CG| <= alone`` pull against each other.

:func:`front_bounds` reads the same trade-off off the search's trials of one schedule node.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

__all__ = ["pm_ceiling", "steady_gains", "steady_ycg_per_assist", "front_bounds"]


def pm_ceiling(total_torque, cap: float) -> float:
    """Largest ``P_m`` an assistance bounded by ``cap`` reaches when the column torque stays ``total_torque``.

    Per sample the assistance takes ``min(cap, |G|)`` of the total torque ``G`` (same sign) and the
    driver the rest, so ``P_m = sum min(cap, |G|)^2 / sum (|G| - min(cap, |G|))^2``.

    Parameters
    ----------
    total_torque : array_like, shape (n,)
        Total column torque of the driver-alone run, uniformly sampled [N m] (the driver alone's
        torque, remnant included).
    cap : float
        The assistance's torque bound [N m], > 0.

    Returns
    -------
    float
        The ceiling [-]; ``inf`` when the cap covers every sample (the driver would apply
        nothing), ``nan`` for an empty series.

    Raises
    ------
    ValueError
        ``cap`` not finite and > 0, or a non-finite torque sample.
    """
    c = float(cap)
    if not (math.isfinite(c) and c > 0):
        raise ValueError(f"pm_ceiling: cap must be finite and > 0 N m, got {cap!r}")
    g = np.abs(np.asarray(total_torque, float).ravel())
    if g.size == 0:
        return math.nan
    if not np.all(np.isfinite(g)):
        raise ValueError("pm_ceiling: total_torque has non-finite samples")
    take = np.minimum(g, c)
    rest = float(np.sum((g - take) ** 2))
    return float(np.sum(take ** 2) / rest) if rest > 0 else math.inf


def steady_gains(driver, speed: float, vp=None) -> dict[str, float]:
    """Steady response of the driver-vehicle-road loop to a constant assistance torque.

    Parameters
    ----------
    driver : str or DriverParams
        ``"nominal"``, ``"integral"`` or a :class:`services.driver.params.DriverParams`.
    speed : float
        Longitudinal speed [m/s], > 0.
    vp : VehicleParams, optional
        Vehicle parameters (default LS2N).

    Returns
    -------
    dict
        ``y_CG_per_Nm`` [m/(N m)], ``y_L_per_Nm`` [m/(N m)], ``theta_near_per_Nm`` [rad/(N m)],
        ``driver_torque_per_Nm`` [-] (-1: the driver lowers its torque one for one) and
        ``y_CG_per_curvature`` [m per 1/m], the DC gains ``D - C A^-1 B`` on a straight road.
    """
    from ..driver.model import driver_vehicle_road
    from ..driver.params import INTEGRAL, NOMINAL
    from ..vehicle.params import LS2N

    if isinstance(driver, str):
        if driver not in ("nominal", "integral"):
            raise ValueError(f"steady_gains: unknown driver {driver!r} (nominal, integral)")
        driver = INTEGRAL if driver == "integral" else NOMINAL
    v = float(speed)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"steady_gains: speed must be finite and > 0 m/s, got {speed!r}")
    m = driver_vehicle_road(vp or LS2N, driver, v, "pade")
    G = m.D - m.C @ np.linalg.solve(m.A, m.B)
    ia, ir, irf = m.input_index("assist_torque"), m.input_index("curvature"), m.input_index("far_curvature")
    out = {name: float(G[m.output_index(row), ia]) for name, row in
           (("y_CG_per_Nm", "lateral_offset_cg"), ("y_L_per_Nm", "lateral_offset"),
            ("theta_near_per_Nm", "theta_near"), ("driver_torque_per_Nm", "driver_torque"))}
    out["y_CG_per_curvature"] = float(G[m.output_index("lateral_offset_cg"), ir]
                                      + G[m.output_index("lateral_offset_cg"), irf])
    return out


def steady_ycg_per_assist(driver, speed: float, vp=None) -> float:
    """Steady ``y_CG`` per N m of steady assistance torque (the DC gain of :func:`steady_gains`).

    Parameters
    ----------
    driver : str or DriverParams
        ``"nominal"``, ``"integral"`` or driver parameters.
    speed : float
        Longitudinal speed [m/s], > 0.
    vp : VehicleParams, optional
        Vehicle parameters (default LS2N).

    Returns
    -------
    float
        [m/(N m)]: 0.40 for the nominal driver at 18 m/s, 0 (to rounding) for the integral driver.
    """
    return steady_gains(driver, speed, vp)["y_CG_per_Nm"]


def front_bounds(front: list[Mapping[str, Any]], goal: Mapping[str, float]) -> dict[str, Any]:
    """What one node's search trials show about the trade-off between ``P_m`` and the lane.

    Parameters
    ----------
    front : list of dict
        The node's trials as the result JSON stores them (``nodes[...]["front"]``): each with
        ``P_m`` (mean over the node's search cells), ``mean_ratio`` and ``max_ratio`` (worst over
        them, against the driver alone), ``T_cont`` (worst), ``P_c`` (worst).
    goal : mapping
        The result's ``[goal]`` (``P_m_min``, ``mean_ratio_le``, ``max_ratio_lt``).

    Returns
    -------
    dict
        ``trials``; ``lane_ok`` (trials with max ratio < ``max_ratio_lt`` and mean ratio <=
        ``mean_ratio_le``) and ``P_m_best_lane_ok`` (their largest P_m, None if none);
        ``P_m_ok`` (trials with P_m >= ``P_m_min``) and ``mean_ratio_best_P_m_ok`` (their smallest
        worst mean ratio, None if none); ``P_m_max`` over all trials.
    """
    pts = [p for p in front if p.get("P_m") is not None and p.get("mean_ratio") is not None]
    lane = [p for p in pts if p["max_ratio"] < goal["max_ratio_lt"] and p["mean_ratio"] <= goal["mean_ratio_le"]]
    pmok = [p for p in pts if p["P_m"] >= goal["P_m_min"]]
    return {"trials": len(pts), "lane_ok": len(lane),
            "P_m_best_lane_ok": max((p["P_m"] for p in lane), default=None),
            "P_m_ok": len(pmok),
            "mean_ratio_best_P_m_ok": min((p["mean_ratio"] for p in pmok), default=None),
            "P_m_max": max((p["P_m"] for p in pts), default=None)}
