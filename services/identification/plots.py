"""Identification figures as PNG (matplotlib, Agg backend, headless).

* :func:`plot_validation`: measured outputs against the model's simulation on the validation
  part (paper Fig. 11-13), FIT in each title;
* :func:`plot_bode`: magnitude and phase with the confidence region from the sandwich
  covariance (Fig. 14-15), optionally with the ETFE overlaid;
* :func:`plot_etfe`: the ETFE alone (Fig. 7).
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
                    path: str | Path, split: float | None = None) -> Path:
    """Measured vs simulated outputs on the validation samples (the model run from t = 0 with its
    estimated initial state, as for the FIT)."""
    plt = _plt()
    split = model.info.get("split", 0.7) if split is None else split
    n_id = int(round(t.size * split)) if split < 1 else 0
    Yh = model.simulate(curvature, model.ic)
    names = [o for o in model.outputs if o in outputs]
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 1.9 * len(names) + 0.6), sharex=True, squeeze=False)
    for ax, o in zip(axes[:, 0], names):
        i = model.index(o)
        ax.plot(t[n_id:], outputs[o][n_id:], color="0.55", lw=0.8, label="data")
        ax.plot(t[n_id:], Yh[n_id:, i], color="C3", lw=1.2, label="OE model")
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
    """Bode diagrams of curvature -> each output with a +-``sd`` standard-deviation region."""
    plt = _plt()
    outputs = list(outputs or model.outputs)
    w = np.geomspace(1e-2, min(1e2, np.pi / model.dt), 400) if omega is None else np.asarray(omega)
    fig, axes = plt.subplots(2, len(outputs), figsize=(3.2 * len(outputs), 5.5), squeeze=False, sharex=True)
    for j, o in enumerate(outputs):
        mag, ph, msd, psd = model.bode(w, o, sd=sd)
        am, ap = axes[0, j], axes[1, j]
        am.semilogx(w, mag, color="C0", lw=1.3, label=f"OE n={model.order}")
        am.fill_between(w, mag - msd, mag + msd, color="C0", alpha=0.25, lw=0, label=f"+-{sd:g} sd")
        ap.semilogx(w, ph, color="C0", lw=1.3)
        ap.fill_between(w, ph - psd, ph + psd, color="C0", alpha=0.25, lw=0)
        if etfe is not None and o in etfe.response:
            G = etfe.response[o]
            am.semilogx(etfe.omega, 20 * np.log10(np.abs(G)), ".", ms=2, color="C1", label="ETFE")
            ph_e = np.degrees(np.unwrap(np.angle(G)))
            ph_e += 360 * np.round((ph[np.argmin(np.abs(w - etfe.omega[0]))] - ph_e[0]) / 360)
            ap.semilogx(etfe.omega, ph_e, ".", ms=2, color="C1")
        am.set_title(o, fontsize=9)
        am.grid(alpha=0.3, which="both")
        ap.grid(alpha=0.3, which="both")
        ap.set_xlabel("omega [rad/s]")
    axes[0, 0].set_ylabel("magnitude [dB]")
    axes[1, 0].set_ylabel("phase [deg]")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path)


def plot_etfe(e: ETFE, path: str | Path, outputs: Sequence[str] | None = None) -> Path:
    """Bode diagram of the ETFE (Hamming lag window ``gamma``) of each output."""
    plt = _plt()
    outputs = list(outputs or e.response)
    fig, axes = plt.subplots(2, len(outputs), figsize=(3.2 * len(outputs), 5.5), squeeze=False, sharex=True)
    for j, o in enumerate(outputs):
        G = e.response[o]
        axes[0, j].semilogx(e.omega, 20 * np.log10(np.abs(G)), color="C1")
        axes[1, j].semilogx(e.omega, np.degrees(np.unwrap(np.angle(G))), color="C1")
        axes[0, j].set_title(o, fontsize=9)
        for a in axes[:, j]:
            a.grid(alpha=0.3, which="both")
        axes[1, j].set_xlabel("omega [rad/s]")
    axes[0, 0].set_ylabel("magnitude [dB]")
    axes[1, 0].set_ylabel("phase [deg]")
    fig.suptitle(f"ETFE, Hamming lag window gamma = {e.gamma}, data decimated by {e.factor} "
                 f"(dt = {e.dt:g} s)", fontsize=10)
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
