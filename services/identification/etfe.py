"""Empirical transfer function estimate with a Hamming lag window (paper Fig. 7).

Blackman-Tukey: ``G(w) = Phi_yu(w) / Phi_uu(w)`` with ``Phi_xy(w) = sum_|tau|<=gamma w(tau) R_xy(tau)
e^(-i w tau dt)`` and the Hamming lag window ``w(tau) = 0.54 + 0.46 cos(pi tau / gamma)``.
With the paper's ``gamma = 30`` the frequency resolution is about ``2 pi / (gamma dt)``, so the
data are first decimated (zero-phase FIR anti-alias filter) to a few Hz: at 100 Hz a window of
30 lags spans 0.3 s and cannot resolve poles near 1 rad/s (REFERENCE section 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import decimate

from .oe import IdentificationError


@dataclass
class ETFE:
    """``omega`` (F,) [rad/s]; ``response`` name -> (F,) complex; ``dt`` decimated sample time [s];
    ``gamma`` lag window width [samples of the decimated data]; ``factor`` decimation factor."""

    omega: np.ndarray
    response: dict[str, np.ndarray]
    dt: float
    gamma: int
    factor: int


def _decimate(x: np.ndarray, factor: int) -> np.ndarray:
    """Zero-phase FIR anti-alias filter (``20 factor + 1`` taps) and downsampling."""
    return decimate(x, factor, ftype="fir", zero_phase=True) if factor > 1 else x


def _xcov(x: np.ndarray, y: np.ndarray, maxlag: int) -> np.ndarray:
    """``R_yx(tau) = (1/N) sum_t y(t + tau) x(t)`` for tau = -maxlag..maxlag."""
    N = x.size
    nfft = 1 << int(math.ceil(math.log2(2 * N)))
    c = np.fft.irfft(np.fft.rfft(y, nfft) * np.conj(np.fft.rfft(x, nfft)), nfft) / N
    return np.concatenate([c[-maxlag:], c[:maxlag + 1]])


def etfe(curvature: np.ndarray, outputs: dict[str, np.ndarray], dt: float, gamma: int = 30,
         target_dt: float = 0.25, n_freq: int = 200) -> ETFE:
    """ETFE of each output against the curvature.

    Parameters
    ----------
    curvature : (N,) input [1/m]; outputs : name -> (N,).
    dt : sample time [s]. gamma : lag window width (paper: 30).
    target_dt : the data are decimated by ``round(target_dt / dt)`` (>= 1) first.
    n_freq : number of log-spaced frequencies up to the decimated Nyquist frequency.
    """
    if not (isinstance(gamma, (int, np.integer)) and gamma >= 2):
        raise IdentificationError(f"gamma must be an integer >= 2, got {gamma!r}")
    factor = max(1, int(round(target_dt / dt)))
    u = np.asarray(curvature, float)
    ud = _decimate(u - u.mean(), factor) if factor > 1 else u - u.mean()
    if ud.size < 4 * gamma:
        raise IdentificationError(f"too few samples for an ETFE with gamma = {gamma}: {ud.size} after "
                                  f"decimation by {factor} (need >= {4 * gamma})")
    if np.std(ud) == 0:
        raise IdentificationError("curvature is constant: no ETFE")
    dtd = dt * factor
    tau = np.arange(-gamma, gamma + 1)
    w = 0.54 + 0.46 * np.cos(np.pi * tau / gamma)
    omega = np.geomspace(2 * np.pi / (ud.size * dtd) * 2, np.pi / dtd, n_freq)
    E = np.exp(-1j * np.outer(omega, tau * dtd))
    Ruu = _xcov(ud, ud, gamma)
    Puu = E @ (w * Ruu)
    resp = {}
    for k, y in outputs.items():
        y = np.asarray(y, float)
        yd = _decimate(y - y.mean(), factor) if factor > 1 else y - y.mean()
        Ryu = _xcov(ud, yd, gamma)
        resp[k] = (E @ (w * Ryu)) / Puu
    return ETFE(omega=omega, response=resp, dt=dtd, gamma=int(gamma), factor=factor)
