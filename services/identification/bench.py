"""Identification benchmark: a known 2nd-order SIMO system, AR(2) coloured noise at 15 dB SNR.

``bench_identification(minutes=10)`` returns wall time and pole/zero/gain errors of
:func:`services.identification.oe.identify`, and the same for SIPPY's OE (``sippy-unipi``,
bench extra) on the same data when it is installed. ``scaling()`` times 1, 10, 60 minutes.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.signal import lfilter

from .dataset import OUTPUT_NAMES
from .oe import identify

#: True system: the paper's Table 1 simulator-female denominator, (s + 0.78)(s + 4.71).
TRUE_DEN = np.polymul([1.0, 0.78], [1.0, 4.71])
#: True numerators per output (gain, zero): torque and steering angle from Table 1.
TRUE_NUM = {
    "driver_torque": (1463.7, -0.64), "slip_angle": (0.5, -2.0), "yaw_rate": (3.0, -3.3),
    "heading_error": (-1.2, 1.5), "lateral_offset": (5.0, -6.0), "steering_angle": (302.5, -0.64),
    "steering_rate": (20.0, -1.0),
}


def synthetic_case(minutes: float = 10.0, dt: float = 0.01, snr_db: float = 15.0, seed: int = 0,
                   ar: tuple[float, float] = (1.5, -0.7)):
    """Curvature (random piecewise-linear, segments 1-4 s, |rho| <= 0.03 1/m, 30 % straights),
    noise-free outputs by exact FOH simulation, and AR(2) noise ``e[k] = ar1 e[k-1] + ar2 e[k-2] + w``
    scaled per output to ``snr_db`` (signal std over noise std).

    Returns ``(t, curvature, outputs_noisy, outputs_true)``.
    """
    from .oe import OEModel, coeffs_from_numerators, sections_from_denominator

    rng = np.random.default_rng(seed)
    N = int(round(minutes * 60.0 / dt))
    t = np.arange(N) * dt
    knots_t, knots_k = [0.0], [0.0]
    while knots_t[-1] < t[-1]:
        knots_t.append(knots_t[-1] + rng.uniform(1.0, 4.0))
        knots_k.append(0.0 if rng.random() < 0.3 else rng.uniform(-0.03, 0.03))
    u = np.interp(t, knots_t, knots_k)
    secs = sections_from_denominator(TRUE_DEN)
    nums = np.array([[k, -k * z] for k, z in TRUE_NUM.values()])
    truth = OEModel(outputs=OUTPUT_NAMES, sections=secs, coeffs=coeffs_from_numerators(secs, nums), dt=dt)
    Y = truth.simulate(u)
    noisy = {}
    clean = {}
    for i, o in enumerate(OUTPUT_NAMES):
        e = lfilter([1.0], [1.0, -ar[0], -ar[1]], rng.standard_normal(N + 2000))[2000:]
        e *= np.std(Y[:, i]) * 10 ** (-snr_db / 20.0) / np.std(e)
        noisy[o] = Y[:, i] + e
        clean[o] = Y[:, i]
    return t, u, noisy, clean


def _rel_err(est: np.ndarray, true: np.ndarray) -> float:
    est = np.sort_complex(np.asarray(est, complex))
    true = np.sort_complex(np.asarray(true, complex))
    if est.size != true.size:
        return float("inf")
    return float(np.max(np.abs(est - true) / np.abs(true)) * 100.0)


def errors(model) -> dict:
    """Max relative error [%] of the poles, of every zero and of every gain against the truth."""
    poles = _rel_err(model.poles, np.roots(TRUE_DEN))
    zeros, gains = 0.0, 0.0
    for o, (k, z) in TRUE_NUM.items():
        ze, _, ke = model.zpk(o)
        zeros = max(zeros, _rel_err(ze, [z]))
        gains = max(gains, abs(ke - k) / abs(k) * 100.0)
    return {"pole_error_percent": poles, "zero_error_percent": zeros, "gain_error_percent": gains}


def _sippy(u: np.ndarray, Y: np.ndarray, dt: float, n_id: int) -> dict:
    """SIPPY's discrete OE (nb = nf = 2, nk = 1) per output, poles mapped to s by log(z)/dt."""
    try:
        from sippy_unipi import system_identification  # type: ignore
    except ImportError:
        try:
            from sippy import system_identification  # type: ignore
        except ImportError as exc:
            return {"available": False, "reason": f"sippy-unipi not importable ({exc})"}
    t0 = time.perf_counter()
    poles = []
    try:
        for i in range(Y.shape[1]):
            sys_id = system_identification(Y[:n_id, i], u[:n_id], "OE", OE_orders=[2, 2, 1], tsample=dt)
            den = np.asarray(sys_id.G.den[0][0] if hasattr(sys_id.G, "den") else sys_id.F, float).ravel()
            zr = np.roots(den).astype(complex)
            zr = zr[np.abs(zr) > 1e-9]          # z = 0 roots come from the input delay, not poles
            poles.append(np.log(zr) / dt)
    except Exception as exc:  # report, never crash the benchmark
        return {"available": True, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}
    wall = time.perf_counter() - t0
    true = np.roots(TRUE_DEN)
    errs = [_rel_err(p, true) for p in poles]
    return {"available": True, "wall_s": wall, "pole_error_percent": float(np.max(errs)),
            "pole_error_percent_per_output": dict(zip(OUTPUT_NAMES, map(float, errs))),
            "poles_driver_torque": [[complex(p).real, complex(p).imag] for p in poles[0]]}


def bench_identification(minutes: float = 10.0, seed: int = 0, sippy: bool = True, order: int = 2) -> dict:
    """Benchmark on :func:`synthetic_case`: wall time [s] and errors [%] (poles, zeros, gains),
    FIT per output, and SIPPY's OE on the same data when installed (``sippy=True``)."""
    dt = 0.01
    t, u, noisy, _ = synthetic_case(minutes, dt, seed=seed)
    t0 = time.perf_counter()
    m = identify(u, noisy, dt, order=order, seed=seed)
    wall = time.perf_counter() - t0
    out = {"minutes": minutes, "samples": int(t.size), "order": order, "wall_s": wall, **errors(m),
           "poles": [[p.real, p.imag] for p in m.poles], "fit_percent": m.fit,
           "pole_sd": m.pole_sd().tolist(), "nw_lag": m.info.get("nw_lag")}
    if sippy:
        Y = np.column_stack([noisy[o] for o in OUTPUT_NAMES])
        s = _sippy(u, Y, dt, int(round(0.7 * u.size)))
        out["sippy"] = s
        if "wall_s" in s and "pole_error_percent" in s:
            out["sippy_time_ratio"] = s["wall_s"] / wall
            out["sippy_error_ratio"] = s["pole_error_percent"] / max(out["pole_error_percent"], 1e-12)
    return out


def scaling(minutes=(1, 10, 60), seed: int = 0) -> list[dict]:
    """Wall time against data length (ecopilot only)."""
    return [{k: v for k, v in bench_identification(mi, seed, sippy=False).items()
             if k in ("minutes", "samples", "wall_s", "pole_error_percent", "zero_error_percent")} for mi in minutes]


def covariance_check(runs: int = 20, minutes: float = 10.0) -> dict:
    """Monte Carlo spread of the poles against the mean sandwich and naive standard deviations."""
    P, S, Nv = [], [], []
    for r in range(runs):
        t, u, noisy, _ = synthetic_case(minutes, seed=1000 + r)
        m = identify(u, noisy, 0.01, order=2, seed=r)
        P.append(np.sort(m.poles.real))
        S.append(np.sqrt(np.diag(m.cov)[:2]))
        Nv.append(np.sqrt(np.diag(m.cov_naive)[:2]))
        a = m.denominator[1:]
        P[-1] = np.concatenate([P[-1], a])
    P = np.array(P)
    return {"runs": runs, "mc_sd_a": P[:, 2:].std(axis=0, ddof=1).tolist(),
            "sandwich_sd_a": np.mean(S, axis=0).tolist(), "naive_sd_a": np.mean(Nv, axis=0).tolist(),
            "mc_sd_poles": P[:, :2].std(axis=0, ddof=1).tolist()}


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    print(json.dumps(bench_identification(float(sys.argv[1]) if len(sys.argv) > 1 else 10.0), indent=1))
