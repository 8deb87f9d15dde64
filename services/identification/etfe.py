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
    """Empirical transfer function estimate (see :func:`etfe`).

    Parameters
    ----------
    omega : ndarray, shape (F,)
        Angular frequencies [rad/s], log-spaced.
    response : dict of str to ndarray of complex, each shape (F,)
        Frequency response per output (output SI units per 1/m).
    dt : float
        Decimated sample time [s].
    gamma : int
        Lag window width [samples of the decimated data].
    factor : int
        Decimation factor.
    coherence : dict of str to ndarray, each shape (F,), optional
        Squared coherence per output, in [0, 1].
    input_spectrum : ndarray, shape (F,), optional
        The curvature's smoothed spectrum [(1/m)^2 s].
    """

    omega: np.ndarray
    response: dict[str, np.ndarray]
    dt: float
    gamma: int
    factor: int
    coherence: dict[str, np.ndarray] | None = None
    input_spectrum: np.ndarray | None = None

    def phase_deg(self, output: str, min_coherence: float = 0.3) -> np.ndarray:
        """Unwrapped phase of one output.

        Unwrapped along the frequencies where the squared coherence is at least ``min_coherence``;
        elsewhere (noise, where unwrapping would count spurious turns) the phase is wrapped to
        within 180 deg of the last coherent one.

        Parameters
        ----------
        output : str
            One of the keys of ``response``.
        min_coherence : float, default 0.3
            Squared coherence threshold, in [0, 1].

        Returns
        -------
        ndarray, shape (F,)
            Phase [deg].
        """
        G = self.response[output]
        ph = np.angle(G)
        coh = self.coherence[output] if self.coherence is not None else np.ones(ph.size)
        out = np.empty_like(ph)
        ref = None
        for k in range(ph.size):
            if ref is None:
                out[k] = ph[k]
            else:
                out[k] = ref + (ph[k] - ref + np.pi) % (2 * np.pi) - np.pi
            if coh[k] >= min_coherence or ref is None:
                ref = out[k]
        return np.degrees(out)


def weighted_coherence(e: ETFE, output: str) -> float:
    """Mean squared coherence of one output weighted by the curvature's power.

    Weighted by ``Phi_uu(w) dw`` on the log grid: 1 for a noise-free linear response, about the
    estimate's bias (~ gamma / N) for an output unrelated to the curvature.

    Parameters
    ----------
    e : ETFE
        Estimate with ``coherence`` and ``input_spectrum``.
    output : str
        One of its outputs.

    Returns
    -------
    float
        Weighted squared coherence, in [0, 1].
    """
    P = np.maximum(e.input_spectrum, 0.0) * e.omega
    if not P.sum() > 0:
        return 0.0
    return float(np.sum(P * e.coherence[output]) / P.sum())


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
         target_dt: float = 0.25, n_freq: int = 200, bounds: np.ndarray | None = None) -> ETFE:
    """ETFE and squared coherence of each output against the curvature.

    Parameters
    ----------
    curvature : ndarray, shape (N,)
        Input [1/m], uniformly sampled.
    outputs : dict of str to ndarray, each shape (N,)
        Outputs (SI units).
    dt : float
        Sample time [s].
    gamma : int, default 30
        Lag window width (paper: 30) [samples of the decimated data].
    target_dt : float, default 0.25
        The data are decimated by ``round(target_dt / dt)`` (>= 1) first [s].
    n_freq : int, default 200
        Number of log-spaced frequencies up to the decimated Nyquist frequency.
    bounds : ndarray of int, shape (S + 1,), optional
        Segment start indices then N: covariances are summed over the segments (never across a
        segment boundary).

    Returns
    -------
    ETFE
    """
    from .recording import fir_decimate

    if not (isinstance(gamma, (int, np.integer)) and gamma >= 2):
        raise IdentificationError(f"gamma must be an integer >= 2, got {gamma!r}")
    factor = max(1, int(round(target_dt / dt)))
    u = np.asarray(curvature, float)
    b = np.array([0, u.size]) if bounds is None else np.asarray(bounds, int)
    ys = {k: np.asarray(y, float) for k, y in outputs.items()}

    def dec(x: np.ndarray) -> np.ndarray:
        if factor == 1:
            return x
        if x.size > 10 * factor + 1:
            return fir_decimate(x, factor)
        return _decimate(x, factor) if x.size > 27 * factor else x[::factor]

    segs = []
    for k in range(b.size - 1):
        uk = u[b[k]:b[k + 1]]
        if uk.size // factor < gamma + 1:
            continue
        segs.append((dec(uk), {o: dec(y[b[k]:b[k + 1]]) for o, y in ys.items()}))
    nd = sum(s[0].size for s in segs)
    if nd < 4 * gamma:
        raise IdentificationError(f"too few samples for an ETFE with gamma = {gamma}: {nd} in segments of at least "
                                  f"{gamma + 1} after decimation by {factor} to {dt * factor:g} s "
                                  f"(need >= {4 * gamma}, {4 * gamma * dt * factor:g} s)")
    mu = sum(s[0].sum() for s in segs) / nd
    my = {o: sum(s[1][o].sum() for s in segs) / nd for o in ys}
    if max(np.ptp(s[0]) for s in segs) == 0:
        raise IdentificationError("curvature is constant: no ETFE")
    dtd = dt * factor
    tau = np.arange(-gamma, gamma + 1)
    w = 0.54 + 0.46 * np.cos(np.pi * tau / gamma)
    omega = np.geomspace(2 * np.pi / (nd * dtd) * 2, np.pi / dtd, n_freq)
    E = np.exp(-1j * np.outer(omega, tau * dtd))

    def xc(name_x, name_y):
        tot = np.zeros(2 * gamma + 1)
        for ud, yd in segs:
            x = ud - mu if name_x is None else yd[name_x] - my[name_x]
            y = ud - mu if name_y is None else yd[name_y] - my[name_y]
            tot += _xcov(x, y, gamma) * x.size
        return tot / nd

    Puu = (E @ (w * xc(None, None))).real
    resp, coh = {}, {}
    for k in ys:
        Pyu = E @ (w * xc(None, k))
        Pyy = (E @ (w * xc(k, k))).real
        resp[k] = Pyu / Puu
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.abs(Pyu) ** 2 / (Puu * Pyy)
        coh[k] = np.where((Puu > 0) & (Pyy > 0) & np.isfinite(c), np.clip(c, 0.0, 1.0), 0.0)
    return ETFE(omega=omega, response=resp, dt=dtd, gamma=int(gamma), factor=factor, coherence=coh,
                input_spectrum=Puu)
