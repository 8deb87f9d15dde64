"""Quality gates: when the data or a fitted model do not support a confident answer, say why.

Data gates (before any fit; a failed ``refuse`` gate stops ``ecopilot identify`` unless
``--force``, and there is never an order recommendation then):

* ``duration``: identification data of at least :data:`MIN_IDENT_S` seconds. The slowest
  closed-loop mode of a driver-vehicle-road loop is about -0.36 rad/s (REFERENCE: DVR eigenvalue
  -0.359, time constant 2.8 s); separating it from the initial conditions takes ~10 of them.
* ``excitation``: curvature standard deviation of at least :data:`MIN_CURVATURE_STD` 1/m over
  the identification data (a bend of R = 2 km at 18 m/s is 0.16 m/s^2 of lateral acceleration,
  below what drivers steer for).
* ``constant``: no output constant over the identification data (nothing to identify).
* ``coherence``: squared coherence of ``driver_torque`` with the curvature, weighted by the
  curvature's power (:func:`services.identification.etfe.weighted_coherence`), at least
  :data:`MIN_COHERENCE`; below, most of the torque is not a linear response to the road.
  Unrelated data score about the estimate's bias (a 0.2 Hz sine 0.15, coloured noise 0.04 on
  70 s); the virtual driver scores 0.95 with 0.2 or 1 N m of remnant. The other outputs only
  warn, below :data:`MIN_COHERENCE_OTHER`: with the curvature's power at very low frequencies
  and zeros near 0.2 rad/s, the lag-window estimate is biased low for some of them (lateral
  offset and steering rate of the noise-free loop score 0.42 and 0.46).

Model gates (after a fit; a failure is a warning on the model and makes its order ineligible
for a recommendation):

* ``nyquist``: every pole within :data:`NYQUIST_FRACTION` of the Nyquist frequency ``pi/dt``;
  a faster pole's response lies within about one sample, so the data cannot place it (it stands
  in for a direct term the model structure excludes).
* ``decay``: every mode decays within the data: ``|Re p| T >= `` :data:`MIN_DECAY` with ``T`` the
  longest identification segment (exp(-3) = 5 %); an undamped pole pair is otherwise fitted by
  the initial conditions alone (a sine unrelated to the road gets FIT 86 % this way).
* ``pole_sd``: relative pole standard deviations of at least :data:`MIN_REL_POLE_SD`; with
  ``N`` samples at a signal-to-noise ratio ``r`` the attainable one is ~``1/(r sqrt(N))`` >= 1e-5
  for any recording, so a smaller one means noise-free or degenerate data (warning only).
* ``fit``: FIT > 0 % on every output (a model worse than the output's mean is no model of it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

MIN_IDENT_S = 30.0
MIN_CURVATURE_STD = 5e-4
MIN_COHERENCE = 0.5
MIN_COHERENCE_OTHER = 0.25
NYQUIST_FRACTION = 0.5
MIN_DECAY = 3.0
MIN_REL_POLE_SD = 1e-6


@dataclass
class Gate:
    """One quality check of the data or of a model.

    Parameters
    ----------
    name : str
        Check name.
    level : {"refuse", "warn", "ok"}
        Outcome.
    reason : str
        Why, in words.
    value : float, optional
        The measured value (unit of the check).
    threshold : float, optional
        The threshold it was compared to.
    output : str, optional
        The output it concerns, if one.
    """

    name: str
    level: str
    reason: str
    value: float | None = None
    threshold: float | None = None
    output: str | None = None

    def as_dict(self) -> dict:
        """JSON-ready form without the None fields.

        Returns
        -------
        dict
        """
        return {k: v for k, v in asdict(self).items() if v is not None}


def _id_part(bounds: np.ndarray, n_id: int) -> list[tuple[int, int]]:
    out = []
    for k in range(bounds.size - 1):
        a, e = int(bounds[k]), int(min(bounds[k + 1], n_id))
        if e > a:
            out.append((a, e))
    return out


def data_gates(curvature: np.ndarray, outputs: dict[str, np.ndarray], dt: float,
               bounds: np.ndarray | None = None, split: float = 0.7, gamma: int = 30,
               primary: str = "driver_torque") -> tuple[list[Gate], object | None]:
    """Data gates on the identification part of the data.

    Parameters
    ----------
    curvature : ndarray, shape (N,)
        Road curvature [1/m].
    outputs : dict of str to ndarray, each shape (N,)
        Outputs (SI units).
    dt : float
        Sample time [s].
    bounds : ndarray of int, shape (S + 1,), optional
        Segment start indices then N.
    split : float, default 0.7
        Identification fraction of the samples, in (0, 1].
    gamma : int, default 30
        ETFE lag window width [samples].
    primary : str, default "driver_torque"
        Output held to the stricter coherence threshold (too low refuses; others only warn).

    Returns
    -------
    gates : list of Gate
    etfe : ETFE or None
        The estimate used for the coherence (None if not computed).
    """
    from .etfe import etfe, weighted_coherence
    from .oe import IdentificationError

    u = np.asarray(curvature, float)
    N = u.size
    b = np.array([0, N]) if bounds is None else np.asarray(bounds, int)
    n_id = int(round(N * split))
    parts = _id_part(b, n_id)
    gates: list[Gate] = []
    T = n_id * dt
    gates.append(Gate("duration", "refuse" if T < MIN_IDENT_S else "ok",
                      f"identification data last {T:.1f} s, need >= {MIN_IDENT_S:g} s to separate the "
                      "slowest driver-loop mode (~2.8 s time constant) from the initial conditions",
                      T, MIN_IDENT_S))
    uid = np.concatenate([u[a:e] for a, e in parts])
    sd = float(np.std(uid))
    if sd < MIN_CURVATURE_STD:
        gates.append(Gate("excitation", "refuse", f"too little curvature excitation: std {sd:.3g} 1/m < "
                          f"{MIN_CURVATURE_STD:g} 1/m (a straight road does not excite the driver)",
                          sd, MIN_CURVATURE_STD))
    else:
        gates.append(Gate("excitation", "ok", f"curvature std {sd:.3g} 1/m", sd, MIN_CURVATURE_STD))
    for k, v in outputs.items():
        vid = np.concatenate([np.asarray(v, float)[a:e] for a, e in parts])
        if np.ptp(vid) == 0:
            gates.append(Gate("constant", "refuse", f"output {k} is constant ({vid[0]!r}) over the identification "
                              "data: nothing to identify (leave it out with --outputs)", 0.0, None, k))
    e = None
    try:
        e = etfe(u[:n_id], {k: np.asarray(v, float)[:n_id] for k, v in outputs.items()}, dt, gamma=gamma,
                 bounds=np.concatenate([[a for a, _ in parts], [n_id]]))
    except IdentificationError as exc:
        gates.append(Gate("coherence", "refuse", f"coherence cannot be estimated: {exc}"))
        return gates, None
    for k in outputs:
        c = weighted_coherence(e, k)
        thr = MIN_COHERENCE if k == primary else MIN_COHERENCE_OTHER
        lvl = "ok" if c >= thr else ("refuse" if k == primary else "warn")
        gates.append(Gate("coherence", lvl, f"{k}: squared coherence with the curvature {c:.2f} "
                          f"({'>=' if c >= thr else '<'} {thr:g}"
                          + ("" if c >= thr else ": most of it is not a linear response to the road")
                          + ")", c, thr, k))
    return gates, e


def model_gates(model, pole_sd: bool = True) -> list[Gate]:
    """Model gates of one fitted model (see the module doc).

    Parameters
    ----------
    model : OEModel
        A fitted :class:`~services.identification.oe.OEModel`.
    pole_sd : bool, default True
        Also check the poles' standard deviations.

    Returns
    -------
    list of Gate
    """
    gates: list[Gate] = []
    p = model.poles
    nyq = math.pi / model.dt
    lim = NYQUIST_FRACTION * nyq
    fast = [z for z in p if abs(z) > lim]
    gates.append(Gate("nyquist", "warn" if fast else "ok",
                      (f"pole(s) {', '.join(_c(z) for z in fast)} rad/s beyond {NYQUIST_FRACTION:g} x Nyquist "
                       f"({lim:.4g} rad/s at dt = {model.dt:g} s): not resolvable at this sampling")
                      if fast else f"every pole within {NYQUIST_FRACTION:g} x Nyquist ({lim:.4g} rad/s)",
                      float(max(abs(p))), lim))
    b = np.asarray(model.info.get("segments") or [0, model.info.get("samples", 0)], int)
    n_id = int(model.info.get("identification_samples", b[-1]))
    parts = _id_part(b, n_id)
    T = max((e - a) for a, e in parts) * model.dt if parts else 0.0
    slow = [z for z in p if abs(z.real) * T < MIN_DECAY]
    gates.append(Gate("decay", "warn" if slow else "ok",
                      (f"mode(s) {', '.join(_c(z) for z in slow)} rad/s do not decay within the longest "
                       f"identification segment ({T:.1f} s, |Re p| T < {MIN_DECAY:g}): the initial conditions, "
                       "not the curvature, explain them") if slow else
                      f"every mode decays within {T:.1f} s (|Re p| T >= {MIN_DECAY:g})",
                      float(min(abs(z.real) for z in p) * T), MIN_DECAY))
    if pole_sd and model.cov is not None:
        sd = model.pole_sd()
        rel = np.hypot(sd[:, 0], sd[:, 1]) / np.maximum(np.abs(p), 1e-300)
        tiny = float(np.min(rel))
        gates.append(Gate("pole_sd", "warn" if tiny < MIN_REL_POLE_SD else "ok",
                          (f"pole standard deviation implausibly small ({tiny:.2g} relative < {MIN_REL_POLE_SD:g}): "
                           "noise-free or degenerate data, the confidence is not to be trusted")
                          if tiny < MIN_REL_POLE_SD else f"smallest relative pole sd {tiny:.2g}",
                          tiny, MIN_REL_POLE_SD))
    bad = {k: v for k, v in model.fit.items() if not (v is not None and v > 0)}
    gates.append(Gate("fit", "warn" if bad else "ok",
                      ("FIT <= 0 % (worse than the mean) on " + ", ".join(f"{k} {v:.4g} %" for k, v in bad.items()))
                      if bad else "FIT > 0 % on every output",
                      float(min(model.fit.values())) if model.fit else None, 0.0))
    return gates


def failed(gates: list[Gate], level: str | None = None) -> list[Gate]:
    """Gates that did not pass.

    Parameters
    ----------
    gates : list of Gate
        Checked gates.
    level : {"refuse", "warn"}, optional
        Only those of this level (default: every level but ``ok``).

    Returns
    -------
    list of Gate
    """
    return [g for g in gates if g.level != "ok" and (level is None or g.level == level)]


def _c(z: complex) -> str:
    z = complex(z)
    return f"{z.real:.4g}" if abs(z.imag) < 1e-9 * max(1.0, abs(z)) else f"{z.real:.4g}{z.imag:+.4g}j"
