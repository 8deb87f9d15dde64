"""Order selection: FIT per order 1..6 and a recommendation from the FIT plateau and
pole-zero cancellation (not AIC alone)."""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from .oe import OEModel, identify


def cancelled_poles(model: OEModel, rel_tol: float = 0.05) -> list[complex]:
    """Poles that a zero cancels (within ``rel_tol`` relative distance) in *every* output:
    the shared denominator does not need them."""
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
                 **kw) -> dict:
    """Identify every order and recommend one.

    The recommendation is the smallest order whose mean validation FIT is within ``plateau``
    percentage points of the best order's and whose poles are not cancelled by zeros in every
    output; the report lists FIT per output, the mean, cancelled poles and wall time per order.

    Returns
    -------
    dict with ``orders`` (list of per-order dicts), ``recommended``, ``reason``, ``models``
    (order -> OEModel, not JSON).
    """
    rows, models = [], {}
    orders = list(orders)
    for j, n in enumerate(orders):
        t0 = time.perf_counter()
        m = identify(curvature, outputs, dt, order=n, split=split, covariance=False, **kw)
        models[n] = m
        canc = cancelled_poles(m, rel_tol)
        rows.append({"order": n, "fit_percent": dict(m.fit), "mean_fit": float(np.nanmean(list(m.fit.values()))),
                     "min_fit": float(np.nanmin(list(m.fit.values()))),
                     "poles": [[p.real, p.imag] for p in m.poles], "cancelled_poles": [[p.real, p.imag] for p in canc],
                     "wall_s": time.perf_counter() - t0})
        if progress:
            progress("orders", (j + 1) / len(orders))
    best = max(r["mean_fit"] for r in rows)
    rec, reason = None, ""
    for r in rows:
        if r["mean_fit"] >= best - plateau and not r["cancelled_poles"]:
            rec = r["order"]
            reason = (f"smallest order with mean FIT {r['mean_fit']:.1f} % within {plateau} points of the best "
                      f"({best:.1f} %) and no pole cancelled by a zero in every output")
            break
    if rec is None:
        r = max(rows, key=lambda r: r["mean_fit"])
        rec, reason = r["order"], "every order on the plateau has a cancelled pole; best mean FIT taken"
    return {"orders": rows, "recommended": rec, "reason": reason, "best_mean_fit": best, "models": models}
