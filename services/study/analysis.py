"""Per-participant and per-condition results of the catalogue (after ``study identify``).

* :func:`trial_rows`: one row per identified trial (recording, model, indicators);
* :func:`participant_table`: a Table-1-like row per participant from their practice models
  (order, poles, DC gains, FIT), averaged over their practice trials;
* :func:`condition_summary`: per condition and indicator the mean, SD and 95 % t-interval over
  participants (repetitions averaged first), and the within-subject statistics across the sharing
  levels: Friedman's test with Kendall's W, pairwise Wilcoxon signed-rank tests of adjacent levels
  (Holm-corrected) with the matched-pairs rank-biserial correlation and a bootstrap 95 % interval of
  the mean paired difference (``scipy.stats``: friedmanchisquare, wilcoxon, bootstrap);
* :func:`export_long`: long-format tables (CSV and Parquet, written by DuckDB) for R or pandas
  mixed models.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import InputError

#: Sharing indicators: defined only while the assistance acts (not summarised for conditions without it).
SHARING = ("T_co", "T_res", "T_cont", "P_m", "P_c")
INDICATORS = ("T_co", "T_res", "T_cont", "P_m", "P_c", "lateral_error_max_m", "lateral_error_mean_m", "SDLP_m",
              "steering_reversal_rate_per_min", "driver_torque_peak_Nm")


def latest_orders(con) -> str | None:
    r = con.execute("SELECT orders FROM identifications GROUP BY orders ORDER BY max(identified_at) DESC "
                    "LIMIT 1").fetchone()
    return r[0] if r else None


def trial_rows(con) -> list[dict]:
    key = latest_orders(con)
    cur = con.execute(
        "SELECT r.path, r.sha256, r.participant, r.condition, r.trial, r.practice, r.sharing, r.assistance, "
        "r.condition_settings, i.status AS ident_status, i.reason AS ident_reason, i.order_used, i.mean_fit, "
        "i.fit_json, i.poles_json, i.dc_gains_json, i.model_path, i.quality_json FROM recordings r "
        "LEFT JOIN identifications i ON i.sha256 = r.sha256 AND i.orders = ? WHERE r.status = 'ok' "
        "ORDER BY r.participant, r.trial", [key])
    names = [d[0] for d in cur.description]
    rows = [dict(zip(names, r)) for r in cur.fetchall()]
    ind: dict[str, dict] = {}
    for sha, k, v in con.execute("SELECT sha256, indicator, value FROM indicators").fetchall():
        ind.setdefault(sha, {})[k] = v
    for r in rows:
        r["indicators"] = ind.get(r["sha256"], {})
        for k in ("fit_json", "poles_json", "dc_gains_json", "quality_json"):
            r[k[:-5]] = json.loads(r.pop(k)) if r.get(k) else None
    return rows


def participant_table(rows: list[dict]) -> list[dict]:
    """Per participant, from the accepted models of their practice trials."""
    out = []
    for p in sorted({r["participant"] for r in rows if r["participant"]}):
        ms = [r for r in rows if r["participant"] == p and r["practice"] and r["ident_status"] == "ok"]
        if not ms:
            out.append({"participant": p, "models": 0})
            continue
        dc = {o: float(np.mean([m["dc_gains"][o] for m in ms])) for o in ms[0]["dc_gains"]}
        poles = [complex(*x) for x in ms[0]["poles"]]
        dom = [float(np.mean([max(complex(*x).real for x in m["poles"]) for m in ms]))]
        out.append({"participant": p, "models": len(ms), "orders": sorted({m["order_used"] for m in ms}),
                    "mean_fit_percent": float(np.mean([m["mean_fit"] for m in ms])),
                    "fit_driver_torque_percent": float(np.mean([m["fit"]["driver_torque"] for m in ms])),
                    "dc_gain": dc, "dominant_pole_real": dom[0],
                    "poles_first_model": [[z.real, z.imag] for z in poles]})
    return out


def format_p(p) -> str:
    """A p-value as the report prints it: ``p < 1e-3`` below 1e-3 (never ``p 0``: a p-value is never
    exactly zero, an asymptotic one only underflows), else two significant digits (``p 0.083``);
    ``p n/a`` when undefined."""
    if p is None or not math.isfinite(p):
        return "p n/a"
    return "p < 1e-3" if p < 1e-3 else f"p {p:.2g}"


class _Quiet:
    """Run scipy.stats calls with their warnings caught (never shown to the user), kept as text."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def __call__(self, fn, *args, **kw):
        import warnings

        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            out = fn(*args, **kw)
        self.messages += [str(w.message).split("\n")[0] for w in got]
        return out


#: exact permutation p-values up to this many participants (n! orderings: 40320 at 8)
EXACT_SPEARMAN_MAX_N = 8


def spearman(x, y) -> dict:
    """Spearman's rank correlation of ``x`` and ``y`` (each shape (n,)) with a p-value that holds for a
    small n: exact over the n! pairings up to :data:`EXACT_SPEARMAN_MAX_N` participants, else scipy's
    t approximation.

    Returns
    -------
    dict
        ``n``, ``spearman`` (rho), ``p`` (two-sided), ``p_method``; or ``n``, ``spearman`` None and
        ``not_testable`` (the reason: fewer than 3 pairs, a constant input).
    """
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    n = int(x.size)
    if n < 3:
        return {"n": n, "spearman": None, "p": None, "not_testable": f"n = {n} < 3 pairs"}
    for name, v in (("the true values", x), ("the model values", y)):
        if np.all(v == v[0]):
            return {"n": n, "spearman": None, "p": None, "not_testable": f"{name} are all equal: no ranks"}
    q = _Quiet()
    rho = float(q(stats.spearmanr, x, y).statistic)
    if n <= EXACT_SPEARMAN_MAX_N:
        res = q(stats.permutation_test, (y,), lambda yy: stats.spearmanr(x, yy).statistic,
                permutation_type="pairings", n_resamples=np.inf, alternative="two-sided")
        p, how = float(res.pvalue), f"exact, over the {math.factorial(n)} pairings"
    else:
        p, how = float(q(stats.spearmanr, x, y).pvalue), "t approximation"
    return {"n": n, "spearman": rho, "p": p, "p_method": how}


def _holm(ps: list[float]) -> list[float]:
    order = np.argsort(ps)
    m = len(ps)
    adj = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * ps[i]))
        adj[i] = running
    return adj


def condition_summary(rows: list[dict], indicators=INDICATORS, seed: int = 0) -> dict:
    """Descriptive and within-subject statistics per indicator (see the module doc)."""
    from scipy import stats

    data = [r for r in rows if not r["practice"] and r["condition"]]
    conds = sorted({(r["sharing"] if r["sharing"] is not None else 0.0, r["condition"]) for r in data})
    names = [c for _s, c in conds]
    parts = sorted({r["participant"] for r in data})
    out: dict = {"conditions": names, "participants": len(parts), "indicators": {}}
    for ind in indicators:
        M = np.full((len(parts), len(names)), np.nan)
        for i, p in enumerate(parts):
            for j, c in enumerate(names):
                v = [r["indicators"].get(ind) for r in data if r["participant"] == p and r["condition"] == c
                     and (r["assistance"] is not False or ind not in SHARING)]
                v = [x for x in v if x is not None and math.isfinite(x)]
                if v:
                    M[i, j] = float(np.mean(v))
        desc = {}
        for j, c in enumerate(names):
            x = M[:, j][np.isfinite(M[:, j])]
            if x.size:
                sd = float(np.std(x, ddof=1)) if x.size > 1 else float("nan")
                half = float(stats.t.ppf(0.975, x.size - 1) * sd / math.sqrt(x.size)) if x.size > 1 else float("nan")
                desc[c] = {"n": int(x.size), "mean": float(np.mean(x)), "sd": sd, "ci95": [float(np.mean(x)) - half,
                                                                                          float(np.mean(x)) + half]}
        res: dict = {"by_condition": desc}
        # within-subject tests over the conditions where the indicator is defined for every participant;
        # degenerate data are "not testable" with the reason, scipy's warnings never reach the user
        q = _Quiet()
        untestable: dict = {}
        cols = [j for j in range(len(names)) if np.isfinite(M[:, j]).sum() >= 3]
        full = M[:, cols]
        full = full[np.all(np.isfinite(full), axis=1)]
        if len(cols) < 3 or full.shape[0] < 3:
            if len(names) >= 3:
                untestable["friedman"] = (f"{full.shape[0]} participant(s) with {len(cols)} condition(s) where it "
                                          "is defined (needs 3 and 3)")
        elif np.all(np.ptp(full, axis=1) == 0):
            untestable["friedman"] = "every participant's values are equal across the conditions: no ranks"
        else:
            chi2, p = q(stats.friedmanchisquare, *[full[:, k] for k in range(full.shape[1])])
            n, k = full.shape
            if not (math.isfinite(chi2) and math.isfinite(p)):
                untestable["friedman"] = "; ".join(q.messages) or "the statistic is undefined"
            else:
                res["friedman"] = {"conditions": [names[j] for j in cols], "n": int(n), "chi2": float(chi2),
                                   "p": float(p), "kendall_w": float(chi2 / (n * (k - 1))) if n and k > 1 else None}
        pairs, skipped = [], []
        for a, b in zip(cols, cols[1:]):
            ok = np.isfinite(M[:, a]) & np.isfinite(M[:, b])
            if ok.sum() < 3:
                skipped.append({"a": names[a], "b": names[b], "not_testable": f"n = {int(ok.sum())} < 3 pairs"})
                continue
            d = M[ok, b] - M[ok, a]
            if np.allclose(d, 0):
                skipped.append({"a": names[a], "b": names[b], "not_testable": "every paired difference is 0"})
                continue
            w = q(stats.wilcoxon, M[ok, b], M[ok, a])
            r_ = stats.rankdata(np.abs(d))
            rbc = float((r_[d > 0].sum() - r_[d < 0].sum()) / r_.sum())
            if np.all(d == d[0]):   # one value: the bootstrap has nothing to resample
                lo = hi = float(d[0])
            else:
                bs = q(stats.bootstrap, (d,), np.mean, confidence_level=0.95, n_resamples=2000, method="percentile",
                       random_state=np.random.default_rng(seed))
                lo, hi = float(bs.confidence_interval.low), float(bs.confidence_interval.high)
            pairs.append({"a": names[a], "b": names[b], "n": int(ok.sum()), "mean_diff": float(np.mean(d)),
                          "ci95_mean_diff": [lo, hi],
                          "wilcoxon_W": float(w.statistic), "p": float(w.pvalue), "rank_biserial": rbc})
        if skipped:
            untestable["pairwise"] = skipped
        if q.messages:
            res["notes"] = sorted(set(q.messages))
        res["not_testable"] = untestable
        for pr, adj in zip(pairs, _holm([pr["p"] for pr in pairs])):
            pr["p_holm"] = adj
        res["pairwise"] = pairs
        out["indicators"][ind] = res
    return out


def export_long(db: str | Path, out: str | Path) -> list[Path]:
    """``indicators_long`` and ``models_long`` as CSV and Parquet in ``out``; returns the files."""
    from .catalog import connect

    con = connect(db)
    key = latest_orders(con)
    if key is None:
        con.close()
        raise InputError(f"--db {db}: nothing identified yet (run `ecopilot study identify`)")
    o = Path(out)
    o.mkdir(parents=True, exist_ok=True)
    con.execute("CREATE OR REPLACE TEMP VIEW indicators_long AS SELECT r.participant, r.condition, r.trial, "
                "r.practice, r.sharing, r.assistance, r.path, x.indicator, x.value FROM indicators x JOIN recordings r "
                "USING (sha256) WHERE r.status = 'ok' ORDER BY 1, 3, 8")
    rows = []
    for path, part, cond, trial, practice, sharing, dcj, fitj, order, poles in con.execute(
            "SELECT r.path, r.participant, r.condition, r.trial, r.practice, r.sharing, i.dc_gains_json, i.fit_json, "
            "i.order_used, i.poles_json FROM identifications i JOIN recordings r USING (sha256) "
            "WHERE i.status = 'ok' AND i.orders = ?", [key]).fetchall():
        dc, fit, pl = json.loads(dcj), json.loads(fitj), json.loads(poles)
        dom = max(p[0] for p in pl)
        for out_name in dc:
            rows.append((part, cond, trial, practice, sharing, path, order, out_name, dc[out_name], fit[out_name], dom))
    con.execute("CREATE OR REPLACE TEMP TABLE models_long (participant VARCHAR, condition VARCHAR, trial INTEGER, "
                "practice BOOLEAN, sharing DOUBLE, path VARCHAR, model_order INTEGER, output VARCHAR, "
                "dc_gain DOUBLE, fit_percent DOUBLE, dominant_pole_real DOUBLE)")
    if rows:
        con.executemany("INSERT INTO models_long VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
    files = []
    for name in ("indicators_long", "models_long"):
        for fmt, opt in (("csv", "(HEADER, DELIMITER ',')"), ("parquet", "(FORMAT PARQUET)")):
            f = o / f"{name}.{fmt}"
            con.execute(f"COPY (SELECT * FROM {name}) TO '{str(f).replace(chr(39), chr(39) * 2)}' {opt}")
            files.append(f)
    con.close()
    return files
