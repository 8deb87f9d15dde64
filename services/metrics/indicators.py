"""Sharing and lane-keeping indicators (paper section 5.2, REFERENCE section 5).

Torques are sampled uniformly; time ratios are fractions of samples.

- consistency ``T_co``: ``Gamma_a * Gamma_d > 0``;
- resistance ``T_res``: opposite signs and ``|Gamma_a| <= |Gamma_d|``;
- contradiction ``T_cont``: opposite signs and ``|Gamma_a| > |Gamma_d|``;
- ``P_m = int Gamma_a^2 / int Gamma_d^2``;
- ``P_c = int Gamma_a Gamma_d / sqrt(int Gamma_a^2 int Gamma_d^2)``;
- lateral error of the centre of gravity: max ``|y_CG|``, mean ``|y_CG|``, std ``y_CG``;
- SDLP (SAE J2944: standard deviation of lateral position), steering reversal rate
  (J2944: zero-phase 2nd-order Butterworth, reversals larger than a gap), peak torques.

A dead-band (``deadband`` [N m]) optionally ignores samples where both torques are
below it in magnitude (the decaying tails on straights that dominate T_cont in a
noise-free run); the ratios are then over the remaining samples. Samples where a
torque is exactly zero count in none of T_co/T_res/T_cont, so the three need not sum to 1.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from ..errors import InputError


def _arr(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        raise InputError(f"{name} is empty")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise InputError(f"{name} has a non-finite value at sample {bad[0]}: {a[bad[0]]!r}")
    return a


def sharing_indicators(assist_torque, driver_torque, deadband: float = 0.0) -> dict[str, float]:
    """T_co, T_res, T_cont, P_m, P_c of two equally long torque series.

    Parameters
    ----------
    assist_torque : array_like, shape (N,)
        Assistance torque Gamma_a [N m], finite.
    driver_torque : array_like, shape (N,)
        Driver torque Gamma_d [N m], finite, as many samples as ``assist_torque``.
    deadband : float, default 0.0
        Dead-band [N m], >= 0: samples where both |torques| are below it are ignored for the
        three time ratios (not for P_m, P_c).

    Returns
    -------
    dict
        ``T_co``, ``T_res``, ``T_cont`` (fractions of the counted samples, NaN if none), ``P_m``,
        ``P_c`` (dimensionless, NaN when a torque is identically zero) and ``samples_counted``.

    Raises
    ------
    InputError
        If a series is empty, non-finite or the lengths differ, or ``deadband`` is invalid.
    """
    ga = _arr("assist_torque", assist_torque)
    gd = _arr("driver_torque", driver_torque)
    if ga.size != gd.size:
        raise InputError(f"assist_torque has {ga.size} samples, driver_torque {gd.size}")
    if not (deadband >= 0 and math.isfinite(deadband)):
        raise InputError(f"deadband must be >= 0, got {deadband!r}")
    keep = ~((np.abs(ga) < deadband) & (np.abs(gd) < deadband)) if deadband > 0 else np.ones(ga.size, bool)
    n = int(keep.sum())
    prod = ga * gd
    opp = prod < 0
    if n:
        t_co = float(np.count_nonzero((prod > 0) & keep)) / n
        t_res = float(np.count_nonzero(opp & (np.abs(ga) <= np.abs(gd)) & keep)) / n
        t_cont = float(np.count_nonzero(opp & (np.abs(ga) > np.abs(gd)) & keep)) / n
    else:
        t_co = t_res = t_cont = float("nan")
    ea = float(np.dot(ga, ga))
    ed = float(np.dot(gd, gd))
    p_m = ea / ed if ed > 0 else float("nan")
    p_c = float(np.dot(ga, gd)) / math.sqrt(ea * ed) if ea > 0 and ed > 0 else float("nan")
    return {"T_co": t_co, "T_res": t_res, "T_cont": t_cont, "P_m": p_m, "P_c": p_c,
            "samples_counted": n}


def lateral_error(y_cg) -> dict[str, float]:
    """Lateral error indicators of the centre of gravity.

    Parameters
    ----------
    y_cg : array_like, shape (N,)
        Lateral offset of the centre of gravity from the lane centre [m], finite.

    Returns
    -------
    dict
        ``lateral_error_max_m`` (max |y_CG|), ``lateral_error_mean_m`` (mean |y_CG|),
        ``lateral_error_std_m`` (std y_CG) and ``sdlp_m`` (std with ddof 1, SAE J2944) [m].
    """
    y = _arr("lateral_offset_cg", y_cg)
    return {
        "lateral_error_max_m": float(np.max(np.abs(y))),
        "lateral_error_mean_m": float(np.mean(np.abs(y))),
        "lateral_error_std_m": float(np.std(y)),
        "sdlp_m": float(np.std(y, ddof=1)) if y.size > 1 else 0.0,
    }


def steering_reversal_rate(steering_angle, dt: float, cutoff_hz: float = 0.6, gap_rad: float = math.radians(3.0)) -> float:
    """Steering reversals per minute (SAE J2944).

    The steering-wheel angle is low-passed by a 2nd-order Butterworth run forwards and
    backwards at ``cutoff_hz`` (0.6 Hz with a 3 deg gap, or 2 Hz with 0.1 deg); stationary
    points of the filtered signal are found, and a reversal is counted each time the angle
    moves by at least ``gap_rad`` from the last retained extremum in the opposite direction.

    Parameters
    ----------
    steering_angle : array_like, shape (N,)
        Steering-wheel angle [rad], uniformly sampled, finite.
    dt : float
        Sample time [s], > 0.
    cutoff_hz : float, default 0.6
        Low-pass cut-off [Hz], below the Nyquist frequency ``0.5 / dt``.
    gap_rad : float, default 3 deg
        Smallest counted reversal [rad].

    Returns
    -------
    float
        Reversals per minute [1/min] (0 for a run without stationary points).
    """
    x = _arr("steering_angle", steering_angle)
    if not (dt > 0):
        raise InputError(f"dt must be > 0, got {dt!r}")
    duration_min = x.size * dt / 60.0
    fs = 1.0 / dt
    if cutoff_hz >= fs / 2:
        raise InputError(f"cutoff_hz {cutoff_hz} must be below the Nyquist frequency {fs / 2}")
    from scipy.signal import butter, filtfilt   # here: scipy.signal takes 1 s to import

    b, a = butter(2, cutoff_hz / (fs / 2))
    xf = filtfilt(b, a, x) if x.size > 3 * max(len(a), len(b)) else x
    d = np.diff(xf)
    # stationary points: sign changes of the derivative (plus both ends)
    sgn = np.sign(d)
    nz = np.flatnonzero(sgn != 0)
    if nz.size < 2:
        return 0.0
    sgn = sgn[nz]
    turn = nz[1:][sgn[1:] != sgn[:-1]]
    pts = xf[np.concatenate([[0], turn, [xf.size - 1]])]
    reversals = 0
    ref = pts[0]
    direction = 0
    for p in pts[1:]:
        if direction >= 0 and p <= ref - gap_rad:
            if direction > 0:
                reversals += 1
            direction, ref = -1, p
        elif direction <= 0 and p >= ref + gap_rad:
            if direction < 0:
                reversals += 1
            direction, ref = 1, p
        elif (direction > 0 and p > ref) or (direction < 0 and p < ref):
            ref = p
    return reversals / duration_min if duration_min > 0 else 0.0


def _segmented_reversal_rate(steering_angle: np.ndarray, dt: float, bounds, **kw) -> float:
    """:func:`steering_reversal_rate` of a run in segments: each segment filtered on its own (never
    across a hole), the reversals summed over the segments' total duration [1/min]."""
    if bounds is None or len(bounds) <= 2:
        return steering_reversal_rate(steering_angle, dt, **kw)
    count = minutes = 0.0
    for a, b in zip(bounds[:-1], bounds[1:]):
        seg = steering_angle[int(a):int(b)]
        if seg.size < 2:
            continue
        m = seg.size * dt / 60.0
        count += steering_reversal_rate(seg, dt, **kw) * m
        minutes += m
    return count / minutes if minutes > 0 else 0.0


def run_indicators(signals: Mapping[str, np.ndarray], dt: float, deadband: float = 0.0,
                   bounds=None) -> dict[str, float]:
    """Every indicator of a run from its named signals.

    Parameters
    ----------
    signals : mapping of str to ndarray, each shape (N,)
        ``assist_torque`` [N m], ``driver_torque`` [N m], ``lateral_offset_cg`` [m] and
        ``steering_angle`` [rad], sampled every ``dt``.
    dt : float
        Sample time [s], > 0.
    deadband : float, default 0.0
        Dead-band of the ``*_deadband`` time ratios [N m]; 0 means 0.05 N m (T_cont is
        reported both raw and with the dead-band).
    bounds : array_like of int, shape (S + 1,), optional
        Segment start indices then N (the parts of one trial joined, a hole between them): the
        time ratios and lateral error take every sample; the steering reversal rate filters
        each segment on its own. Default: one segment.

    Returns
    -------
    dict
        :func:`lateral_error` and :func:`sharing_indicators` keys, ``deadband_Nm``,
        ``T_co_deadband``, ``T_res_deadband``, ``T_cont_deadband``, ``driver_torque_peak_Nm``,
        ``assist_torque_peak_Nm`` [N m], ``steering_reversal_rate_per_min`` (0.6 Hz, 3 deg) and
        ``steering_reversal_rate_fine_per_min`` (2 Hz, 0.1 deg) [1/min].
    """
    ga, gd = signals["assist_torque"], signals["driver_torque"]
    out: dict[str, float] = {}
    out.update(lateral_error(signals["lateral_offset_cg"]))
    out.update({k: v for k, v in sharing_indicators(ga, gd).items() if k != "samples_counted"})
    db = deadband if deadband > 0 else 0.05
    shared_db = sharing_indicators(ga, gd, deadband=db)
    out["deadband_Nm"] = db
    out["T_co_deadband"] = shared_db["T_co"]
    out["T_res_deadband"] = shared_db["T_res"]
    out["T_cont_deadband"] = shared_db["T_cont"]
    out["driver_torque_peak_Nm"] = float(np.max(np.abs(gd)))
    out["assist_torque_peak_Nm"] = float(np.max(np.abs(ga)))
    sa = _arr("steering_angle", signals["steering_angle"])
    out["steering_reversal_rate_per_min"] = _segmented_reversal_rate(sa, dt, bounds)
    out["steering_reversal_rate_fine_per_min"] = _segmented_reversal_rate(
        sa, dt, bounds, cutoff_hz=min(2.0, 0.45 / dt), gap_rad=math.radians(0.1))
    return out
