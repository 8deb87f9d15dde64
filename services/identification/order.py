"""Order selection: FIT per order 1..6 and a recommendation from the FIT plateau and
pole-zero cancellation (not AIC alone)."""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from .oe import OEModel, identify


def cancelled_poles(model: OEModel, rel_tol: float = 0.05) -> list[complex]:
    """Poles that a zero cancels in *every* output (the shared denominator does not need them).

    Parameters
    ----------
    model : OEModel
        A fitted model.
    rel_tol : float, default 0.05
        Relative pole-zero distance counted as a cancellation.

    Returns
    -------
    list of complex
        The cancelled poles [1/s].
    """
    out = []
    zeros = {o: model.zpk(o)[0] for o in model.outputs}
    for p in model.poles:
        worst = 0.0
        for o in model.outputs:
            z = zeros[o]
            d = np.min(np.abs(z - p)) / max(abs(p), 1e-12) if z.size else np.inf
            worst = max(worst, d)
        if worst < rel_tol:
            out.append(complex(p))
    return out


def order_report(curvature: np.ndarray, outputs: dict[str, np.ndarray], dt: float,
                 orders: Sequence[int] = range(1, 7), split: float = 0.7, plateau: float = 1.0,
                 rel_tol: float = 0.05, progress: Callable[[str, float], None] | None = None,
                 refused: Sequence[str] = (), **kw) -> dict:
    """Identify every order and recommend one.

    An order is *eligible* when its model passes the model gates of
    :func:`services.identification.quality.model_gates` (FIT > 0 % on every output, poles within
    the Nyquist fraction, every mode decaying within the data). The recommendation is the
    smallest eligible order whose mean validation FIT is within ``plateau`` percentage points of
    the best eligible order's and whose poles are not cancelled by zeros in every output. There
    is none (``recommended`` None, the reason says why) when no order is eligible or when the data
    were refused. The report lists FIT per output, the mean, cancelled poles, the failed gates
    and wall time per order.

    Parameters
    ----------
    curvature : ndarray, shape (N,)
        Road curvature [1/m], uniformly sampled.
    outputs : dict of str to ndarray, each shape (N,)
        Outputs (SI units).
    dt : float
        Sample time [s].
    orders : sequence of int, default range(1, 7)
        Orders to identify, each 1..6.
    split : float, default 0.7
        Identification fraction, in (0, 1].
    plateau : float, default 1.0
        FIT plateau [percentage points].
    rel_tol : float, default 0.05
        Pole-zero cancellation tolerance (relative).
    progress : callable, optional
        ``progress(stage, fraction)``.
    refused : sequence of str, default ()
        Reasons of the failed data gates (no recommendation then).
    **kw
        Further :func:`services.identification.oe.identify` arguments.

    Returns
    -------
    dict
        ``orders`` (list of per-order dicts), ``recommended``, ``reason``, ``models`` (order ->
        OEModel, not JSON).
    """
    from .quality import failed, model_gates

    rows, models = [], {}
    orders = list(orders)
    for j, n in enumerate(orders):
        t0 = time.perf_counter()
        m = identify(curvature, outputs, dt, order=n, split=split, covariance=False, **kw)
        models[n] = m
        canc = cancelled_poles(m, rel_tol)
        bad = failed(model_gates(m, pole_sd=False))
        rows.append({"order": n, "fit_percent": dict(m.fit), "mean_fit": float(np.nanmean(list(m.fit.values()))),
                     "min_fit": float(np.nanmin(list(m.fit.values()))),
                     "poles": [[p.real, p.imag] for p in m.poles], "cancelled_poles": [[p.real, p.imag] for p in canc],
                     "eligible": not bad, "gates_failed": [g.as_dict() for g in bad],
                     "wall_s": time.perf_counter() - t0})
        if progress:
            progress("orders", (j + 1) / len(orders))
    best = max(r["mean_fit"] for r in rows)
    ok = [r for r in rows if r["eligible"]]
    rec, reason = None, ""
    if refused:
        reason = "no recommendation: the data were refused (" + "; ".join(refused) + ")"
    elif not ok:
        reason = "no recommendation: no order passes the model gates (" + "; ".join(
            f"order {r['order']}: {r['gates_failed'][0]['reason']}" for r in rows) + ")"
    else:
        best_ok = max(r["mean_fit"] for r in ok)
        for r in ok:
            if r["mean_fit"] >= best_ok - plateau and not r["cancelled_poles"]:
                rec = r["order"]
                reason = (f"smallest eligible order with mean FIT {r['mean_fit']:.1f} % within {plateau} points of "
                          f"the best eligible ({best_ok:.1f} %) and no pole cancelled by a zero in every output")
                break
        if rec is None:
            r = max(ok, key=lambda r: r["mean_fit"])
            rec, reason = r["order"], "every eligible order on the plateau has a cancelled pole; best mean FIT taken"
    return {"orders": rows, "recommended": rec, "reason": reason, "best_mean_fit": best, "models": models}
