"""Identification figures as PNG (matplotlib, Agg backend, headless).

* :func:`plot_validation`: measured outputs against the model's simulation on the validation
  part (paper Fig. 11-13), FIT in each title;
* :func:`plot_bode`: magnitude and phase with the confidence region from the sandwich
  covariance (Fig. 14-15), optionally with the ETFE overlaid;
* :func:`plot_etfe`: the ETFE alone (Fig. 7): magnitude, phase unwrapped along the coherent
  frequencies, and the squared coherence with the curvature;
* :func:`plot_residuals`: residual autocorrelation (whiteness) and input-residual
  cross-correlation with their 99 % bounds (:func:`residual_tests`);
* :func:`plot_polezero`: poles with 2-sd bars and each output's zeros.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .dataset import OUTPUT_UNITS
from .etfe import ETFE
from .oe import OEModel


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_validation(model: OEModel, t: np.ndarray, curvature: np.ndarray, outputs: dict[str, np.ndarray],
                    path: str | Path, split: float | None = None, inputs: dict | None = None) -> Path:
    """Measured vs simulated outputs on the validation samples (the model run from t = 0 with its
    estimated initial state, as for the FIT; ``inputs``: the further inputs of a MISO model)."""
    plt = _plt()
    split = model.info.get("split", 0.7) if split is None else split
    n_id = int(round(t.size * split)) if split < 1 else 0
    Yh = model.simulate(curvature, model.ic, model.info.get("segments"), inputs=inputs)
    names = [o for o in model.outputs if o in outputs]
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 1.9 * len(names) + 0.6), sharex=True, squeeze=False)
    b = np.asarray(model.info.get("segments") or [0, t.size])
    for ax, o in zip(axes[:, 0], names):
        i = model.index(o)
        for k in range(b.size - 1):          # one line per segment: no line across a gap
            lo, hi = max(b[k], n_id), b[k + 1]
            if hi <= lo:
                continue
            ax.plot(t[lo:hi], outputs[o][lo:hi], color="0.55", lw=0.8, label="data" if k == b.size - 2 else None)
            ax.plot(t[lo:hi], Yh[lo:hi, i], color="C3", lw=1.2, label="OE model" if k == b.size - 2 else None)
        ax.set_ylabel(f"{o}\n[{OUTPUT_UNITS.get(o, '')}]", fontsize=8)
        fit = model.fit.get(o)
        ax.set_title(f"{o}: FIT {fit:.1f} %" if fit is not None else o, fontsize=9, loc="left")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"Validation ({model.info.get('fit_on', 'validation')} data), order {model.order}", fontsize=10)
    return _save(fig, path)


def plot_bode(model: OEModel, path: str | Path, outputs: Sequence[str] | None = None,
              omega: np.ndarray | None = None, sd: float = 1.96, etfe: ETFE | None = None) -> Path:
    """Bode diagrams of curvature -> each output with a +-``sd`` standard-deviation band (filled and
    outlined; its largest half-width is in the legend, so a band thinner than the line is still
    reported), the ETFE overlaid with its phase unwrapped along the coherent frequencies and
    brought to the model's branch."""
    plt = _plt()
    outputs = list(outputs or model.outputs)
    w = np.geomspace(1e-2, min(1e2, np.pi / model.dt), 400) if omega is None else np.asarray(omega)
    fig, axes = plt.subplots(2, len(outputs), figsize=(3.4 * len(outputs), 5.8), squeeze=False, sharex=True)
    for j, o in enumerate(outputs):
        mag, ph, msd, psd = model.bode(w, o, sd=sd)
        am, ap = axes[0, j], axes[1, j]
        am.fill_between(w, mag - msd, mag + msd, color="C0", alpha=0.3, lw=0,
                        label=f"+-{sd:g} sd (max {np.max(msd):.2g} dB)")
        for sgn in (-1, 1):
            am.semilogx(w, mag + sgn * msd, color="C0", lw=0.6, ls="--")
            ap.semilogx(w, ph + sgn * psd, color="C0", lw=0.6, ls="--")
        am.semilogx(w, mag, color="k", lw=1.0, label=f"OE n={model.order}")
        ap.fill_between(w, ph - psd, ph + psd, color="C0", alpha=0.3, lw=0,
                        label=f"max {np.max(psd):.2g} deg")
        ap.semilogx(w, ph, color="k", lw=1.0)
        if etfe is not None and o in etfe.response:
            G = etfe.response[o]
            coh = etfe.coherence[o] if etfe.coherence is not None else np.ones(G.size)
            good = coh >= 0.3
            ph_e = etfe.phase_deg(o)
            ph_m = np.interp(np.log(etfe.omega), np.log(w), ph)
            k0 = int(np.argmax(good)) if good.any() else 0
            ph_e += 360 * np.round((ph_m[k0] - ph_e[k0]) / 360)
            am.semilogx(etfe.omega[good], 20 * np.log10(np.abs(G[good])), ".", ms=2.5, color="C1", label="ETFE")
            am.semilogx(etfe.omega[~good], 20 * np.log10(np.abs(G[~good])), ".", ms=2, color="0.75",
                        label="ETFE, coherence < 0.3")
            ap.semilogx(etfe.omega[good], ph_e[good], ".", ms=2.5, color="C1")
            ap.semilogx(etfe.omega[~good], ph_e[~good], ".", ms=2, color="0.75")
        am.set_title(o, fontsize=9)
        am.grid(alpha=0.3, which="both")
        ap.grid(alpha=0.3, which="both")
        ap.set_xlabel("omega [rad/s]")
        ap.legend(fontsize=6, loc="lower left")
    axes[0, 0].set_ylabel("magnitude [dB]")
    axes[1, 0].set_ylabel("phase [deg]")
    axes[0, 0].legend(fontsize=6)
    return _save(fig, path)


def plot_etfe(e: ETFE, path: str | Path, outputs: Sequence[str] | None = None) -> Path:
    """The ETFE (Hamming lag window ``gamma``) of each output: magnitude, phase unwrapped along
    the frequencies with squared coherence >= 0.3 (grey elsewhere), and the squared coherence."""
    plt = _plt()
    outputs = list(outputs or e.response)
    fig, axes = plt.subplots(3, len(outputs), figsize=(3.2 * len(outputs), 7.5), squeeze=False, sharex=True)
    for j, o in enumerate(outputs):
        G = e.response[o]
        coh = e.coherence[o] if e.coherence is not None else np.ones(G.size)
        good = coh >= 0.3
        ph = e.phase_deg(o)
        axes[0, j].semilogx(e.omega, 20 * np.log10(np.abs(G)), color="C1", lw=1.0)
        axes[1, j].semilogx(e.omega[good], ph[good], ".", ms=3, color="C1")
        axes[1, j].semilogx(e.omega[~good], ph[~good], ".", ms=2, color="0.7")
        axes[2, j].semilogx(e.omega, coh, color="C2")
        axes[2, j].axhline(0.5, color="C3", lw=0.7, ls="--")
        axes[2, j].set_ylim(0, 1.02)
        axes[0, j].set_title(o, fontsize=9)
        for a in axes[:, j]:
            a.grid(alpha=0.3, which="both")
        axes[2, j].set_xlabel("omega [rad/s]")
    axes[0, 0].set_ylabel("magnitude [dB]")
    axes[1, 0].set_ylabel("phase [deg]")
    axes[2, 0].set_ylabel("squared coherence")
    fig.suptitle(f"ETFE, Hamming lag window gamma = {e.gamma}, data decimated by {e.factor} "
                 f"(dt = {e.dt:g} s)", fontsize=10)
    return _save(fig, path)


def _acf(x: np.ndarray, y: np.ndarray, maxlag: int) -> np.ndarray:
    """Normalised cross-correlation ``rho_yx(tau)``, tau = -maxlag..maxlag."""
    from .etfe import _xcov

    x = x - x.mean()
    y = y - y.mean()
    d = np.sqrt(np.mean(x * x) * np.mean(y * y))
    return _xcov(x, y, maxlag) / d if d > 0 else np.zeros(2 * maxlag + 1)


def _prewhiten(u: np.ndarray, e: np.ndarray, p: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """``u`` filtered by its AR(p) whitening filter (least squares) and ``e`` aligned with it.
    With a white ``u_w`` the cross-correlation of ``u_w`` and any independent ``e``, however
    coloured, has variance 1/N (Bartlett), so the bound is ``level/sqrt(N)``; ``e`` is not filtered
    (filtering it by the high-pass whitening filter of a smooth curvature would bury the model
    error under the amplified noise)."""
    from scipy.signal import lfilter

    uc = u - u.mean()
    if uc.size <= 3 * p:
        return uc, e - e.mean()
    X = np.column_stack([uc[p - k - 1: uc.size - k - 1] for k in range(p)])
    a = np.linalg.lstsq(X, uc[p:], rcond=None)[0]
    A = np.concatenate([[1.0], -a])
    return lfilter(A, [1.0], uc)[p:], (e - e.mean())[p:]


def _residuals(model: OEModel, curvature: np.ndarray, outputs: dict[str, np.ndarray], inputs: dict | None = None):
    Yh = model.simulate(curvature, model.ic, model.info.get("segments"), inputs=inputs)
    N = curvature.size
    n_id = int(model.info.get("identification_samples", N))
    lo = n_id if n_id < N else 0
    u = np.asarray(curvature, float)[lo:]
    E = {o: np.asarray(outputs[o], float)[lo:] - Yh[lo:, model.index(o)] for o in model.outputs}
    return u, E, ("validation" if lo else "identification")


def residual_tests(model: OEModel, curvature: np.ndarray, outputs: dict[str, np.ndarray],
                   max_lag_s: float = 5.0, level: float = 2.58, inputs: dict | None = None) -> dict:
    """Residual tests on the validation part (identification part if no split), lags up to
    ``max_lag_s``; ``level`` 2.58 is the 99 % two-sided normal quantile.

    * whiteness: share of the residual autocorrelation lags 1..L outside ``+-level/sqrt(N)``.
      An output-error model does not model the noise: coloured residuals are expected and
      reported, not a failure.
    * input-residual independence: cross-correlation of the curvature prewhitened by its AR(10)
      filter and the residuals (then ``+-level/sqrt(N)`` is the right bound whatever the
      residuals' colour); share of the lags
      -L..L outside and the largest ratio to the bound. Above 5 % out, the model leaves
      curvature dynamics unexplained. With a track's few bend entries the test has little power:
      a diagnostic, not a gate.

    ``inputs`` are the further inputs of a MISO model (needed to simulate it); the test is on the
    curvature only (an assistance torque is a feedback of the state: its correlation with the
    residuals is that of a closed loop, not a defect of the model).
    """
    u, E, on = _residuals(model, curvature, outputs, inputs)
    L = int(min(max_lag_s / model.dt, max(u.size // 4, 1)))
    out = {"max_lag_s": L * model.dt, "level": level, "on": on, "outputs": {}}
    for o, e in E.items():
        ree = _acf(e, e, L)
        uw, ew = _prewhiten(u, e)
        rue = _acf(uw, ew, L)
        bw = level / np.sqrt(u.size)
        bx = level / np.sqrt(uw.size)
        cross = float(np.mean(np.abs(rue) > bx))
        out["outputs"][o] = {"whiteness_outside": float(np.mean(np.abs(ree[L + 1:]) > bw)),
                             "whiteness_bound": float(bw), "cross_outside": cross, "cross_bound": float(bx),
                             "cross_max_over_bound": float(np.max(np.abs(rue)) / bx), "independent": cross <= 0.05}
    return out


def plot_residuals(model: OEModel, curvature: np.ndarray, outputs: dict[str, np.ndarray], path: str | Path,
                   max_lag_s: float = 5.0, level: float = 2.58, inputs: dict | None = None) -> Path:
    """Residual autocorrelation and input-residual cross-correlation per output with the bounds
    of :func:`residual_tests`."""
    plt = _plt()
    rt = residual_tests(model, curvature, outputs, max_lag_s, level, inputs=inputs)
    u, E, _ = _residuals(model, curvature, outputs, inputs)
    L = int(round(rt["max_lag_s"] / model.dt))
    lags = np.arange(-L, L + 1) * model.dt
    names = list(model.outputs)
    fig, axes = plt.subplots(2, len(names), figsize=(3.2 * len(names), 5.2), squeeze=False, sharex="row")
    for j, o in enumerate(names):
        e = E[o]
        r = rt["outputs"][o]
        a0, a1 = axes[0, j], axes[1, j]
        a0.plot(lags[L:], _acf(e, e, L)[L:], color="C0", lw=0.9)
        a0.axhspan(-r["whiteness_bound"], r["whiteness_bound"], color="C2", alpha=0.25)
        a0.set_title(f"{o}\nwhiteness: {100 * r['whiteness_outside']:.0f} % lags out", fontsize=8)
        uw, ew = _prewhiten(u, e)
        a1.plot(lags, _acf(uw, ew, L), color="C3", lw=0.9)
        a1.axhspan(-r["cross_bound"], r["cross_bound"], color="C2", alpha=0.25)
        a1.set_title(f"curvature-residual (prewhitened): {100 * r['cross_outside']:.0f} % out", fontsize=8)
        a0.grid(alpha=0.3)
        a1.grid(alpha=0.3)
        a1.set_xlabel("lag [s]")
    axes[0, 0].set_ylabel("residual autocorrelation")
    axes[1, 0].set_ylabel("cross-correlation")
    fig.suptitle(f"Residual tests on {rt['on']} data, {level:g}-sigma (99 %) bounds", fontsize=10)
    return _save(fig, path)


def plot_polezero(model: OEModel, path: str | Path, sd: float = 2.0) -> Path:
    """Pole-zero map: poles (x) with +-``sd`` standard-deviation bars, zeros (o) of each output,
    half the Nyquist frequency marked (the model gate)."""
    from .quality import NYQUIST_FRACTION

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 5))
    p = model.poles
    psd = model.pole_sd()
    ax.errorbar(p.real, p.imag, xerr=sd * psd[:, 0], yerr=sd * psd[:, 1], fmt="x", color="k", ms=9, mew=2,
                capsize=3, label=f"poles +-{sd:g} sd")
    for j, o in enumerate(model.outputs):
        z = model.zpk(o)[0]
        if z.size:
            ax.plot(z.real, z.imag, "o", mfc="none", color=f"C{j % 10}", ms=6, label=f"zeros {o}")
    lim = NYQUIST_FRACTION * np.pi / model.dt
    ax.axvline(-lim, color="C3", ls="--", lw=0.8, label=f"-{NYQUIST_FRACTION:g} x Nyquist")
    ax.axvline(0, color="0.5", lw=0.6)
    ax.axhline(0, color="0.5", lw=0.6)
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("Re [rad/s] (symlog)")
    ax.set_ylabel("Im [rad/s]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6, loc="best")
    ax.set_title(f"Pole-zero map, order {model.order}", fontsize=10)
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    """Lay out, write the PNG (parent folder created) and free the figure."""
    plt = _plt()

    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
