"""``ecopilot study report``: one self-contained HTML file (figures inlined as PNG data URIs).

Sections: the catalogue (recordings by status, software versions), the data-quality list (every
file that is not a clean trial, with its reason, and every failed identification), a Table-1-like
table per participant, Bode overlays of all participants per condition with 95 % confidence bands
(the paper's Fig. 14 for a study), the indicators per condition with the within-subject
statistics, and, for a virtual study (``--manifest``), how well the identified models rank the
participants' true driver parameter (Spearman) and the personal design against the one-size
design for the participants farthest from the nominal driver.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import platform
import time
from pathlib import Path

import numpy as np


#: Records script errors, console errors and broken images into ``body[data-check]`` once the page
#: has loaded (read back by the headless-browser test); adds nothing visible.
_SELF_CHECK = """<script>
window.__errs = [];
window.addEventListener('error', function (e) {
  window.__errs.push(String(e.message || (e.target && e.target.tagName) || e.type)); }, true);
(function () { var ce = console.error; console.error = function () {
  window.__errs.push(Array.prototype.join.call(arguments, ' ')); ce.apply(console, arguments); }; })();
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var broken = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).length;
  document.body.setAttribute('data-check', JSON.stringify({images: imgs.length, broken: broken, errors: window.__errs}));
});
</script>"""


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _table(head: list[str], rows: list[list]) -> str:
    def cell(v):
        if v is None:
            return "–"
        if isinstance(v, float):
            return "nan" if not math.isfinite(v) else f"{v:.4g}"
        return html.escape(str(v))

    return ("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>" +
            "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>" for r in rows) + "</table>")


def bode_figure(rows: list[dict], output: str = "driver_torque"):
    """Magnitude of curvature -> ``output`` of every participant's first model per condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..identification.modelfile import load_model

    conds = sorted({(r["practice"], r["sharing"] or 0.0, r["condition"]) for r in rows if r["ident_status"] == "ok"},
                   key=lambda c: (not c[0], c[1]))
    labels = [("practice" if p else c) for p, _s, c in conds]
    uniq = list(dict.fromkeys(labels))
    fig, axes = plt.subplots(1, len(uniq), figsize=(3.6 * len(uniq), 3.2), sharey=True, squeeze=False)
    w = np.logspace(-1.5, 1.5, 120)
    cmap = plt.get_cmap("viridis")
    parts = sorted({r["participant"] for r in rows})
    for ax, lab in zip(axes[0], uniq):
        for k, p in enumerate(parts):
            sel = [r for r in rows if r["participant"] == p and r["ident_status"] == "ok" and
                   (("practice" if r["practice"] else r["condition"]) == lab)]
            if not sel:
                continue
            m = load_model(sel[0]["model_path"])
            mag, _ph, msd, _psd = m.bode(w, output)
            col = cmap(k / max(1, len(parts) - 1))
            ax.semilogx(w, mag, color=col, lw=1, label=p)
            ax.fill_between(w, mag - msd, mag + msd, color=col, alpha=0.15, lw=0)
        ax.set_title(lab)
        ax.set_xlabel("omega [rad/s]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(f"|curvature -> {output}| [dB]")
    axes[0][-1].legend(fontsize=6, ncol=2)
    return fig


def ranking(rows: list[dict], manifest: dict, table: list[dict]) -> dict:
    """Spearman's rho of each identified measure against the participants' true parameter
    (:func:`services.study.analysis.spearman`: exact p for a small n); a measure that cannot be
    tested is under ``not_testable`` with the reason."""
    from .analysis import spearman

    truth = manifest["participants"]
    par = manifest.get("varied_parameter", "K_a")
    ps = [t["participant"] for t in table if t.get("models") and t["participant"] in truth]
    x = [truth[p][par] for p in ps]
    out = {"parameter": par, "participants": ps, "true": x}
    for name, vals in (("dc_gain_lateral_offset", [t["dc_gain"]["lateral_offset"] for t in table if t["participant"] in ps
                                                    and t.get("models")]),
                       ("dominant_pole_real", [t["dominant_pole_real"] for t in table if t["participant"] in ps
                                               and t.get("models")])):
        r = spearman(x, vals)
        if "not_testable" in r:
            out.setdefault("not_testable", {})[name] = r["not_testable"]
        else:
            out[name] = {"values": vals, **r}
    return out


def personal_vs_onesize(con, rows, manifest: dict, study_dir: str, k: int = 2) -> list[dict]:
    from .personal import design_personal
    from .virtual import compare_designs

    truth = manifest["participants"]
    have = {r["participant"] for r in rows if r["practice"] and r["ident_status"] == "ok"}
    far = sorted((p for p in truth if p in have), key=lambda p: -abs(math.log(truth[p]["K_a"] / 3.4)))[:k]
    out = []
    for p in far:
        d = design_personal(con, p, "practice", study_dir)
        entry = {"participant": p, "K_a": truth[p]["K_a"], "accepted": d["accepted"],
                 "input_modulus_margin": d["verification"]["input_modulus_margin"]}
        if d["accepted"]:
            entry.update(compare_designs(truth[p], d["gains_file"]))
        out.append(entry)
    return out


def write_report(db: str | Path, out: str | Path, manifest: str | Path | None = None, compare: bool = True) -> dict:
    import duckdb
    import scipy

    from services import __version__

    from .analysis import INDICATORS, condition_summary, format_p, participant_table, trial_rows
    from .catalog import connect

    t0 = time.perf_counter()
    con = connect(db)
    root = (con.execute("SELECT value FROM catalogue_info WHERE key = 'root'").fetchone() or ["."])[0]
    status = con.execute("SELECT status, count(*) FROM recordings GROUP BY 1 ORDER BY 1").fetchall()
    quality = con.execute("SELECT path, status, participant, condition, trial, reason FROM recordings "
                          "WHERE status <> 'ok' OR reason IS NOT NULL ORDER BY status, path").fetchall()
    versions = con.execute("SELECT coalesce(software_version, '?'), coalesce(host, '?'), count(*) FROM recordings "
                           "WHERE status IN ('ok', 'duplicate') GROUP BY 1, 2 ORDER BY 1").fetchall()
    rows = trial_rows(con)
    failed = [[r["path"], r["ident_status"], r["ident_reason"]] for r in rows
              if r["ident_status"] not in (None, "ok", "joined")]   # joined: a later part, fitted with its first
    not_done = [r["path"] for r in rows if r["ident_status"] is None]
    table = participant_table(rows)
    summary = condition_summary(rows)
    data: dict = {"status": dict(status), "participants": table, "conditions": summary,
                  "identification_failures": failed, "not_identified": len(not_done)}
    figs = []
    if any(r["ident_status"] == "ok" for r in rows):
        figs.append(("Bode magnitude of curvature to driver torque, every participant, per condition "
                     "(shaded: 95 % confidence band of each model)", _png(bode_figure(rows))))
        figs.append(("Bode magnitude of curvature to lateral offset", _png(bode_figure(rows, "lateral_offset"))))
    man = json.loads(Path(manifest).read_text()) if manifest else None
    if man:
        data["ranking"] = ranking(rows, man, table)
        if compare:
            data["personal"] = personal_vs_onesize(con, rows, man, root)
    con.close()
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>ecopilot study report</title><style>"
             "body{font-family:sans-serif;margin:2em;max-width:1300px}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #bbb;padding:2px 6px;font-size:12px}th{background:#eee}img{max-width:100%}"
             "</style>", _SELF_CHECK, "</head><body><h1>Study report</h1>",
             f"<p>catalogue {html.escape(str(db))} of {html.escape(str(root))}; generated "
             f"{time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}</p>",
             "<h2>Recordings</h2>", _table(["status", "files"], [list(s) for s in status]),
             "<h2>Software versions</h2>",
             _table(["recorded with ecopilot", "host", "recordings"], [list(v) for v in versions]),
             _table(["report made with", "version"], [["ecopilot", __version__], ["python", platform.python_version()],
                                                      ["duckdb", duckdb.__version__], ["scipy", scipy.__version__],
                                                      ["numpy", np.__version__]]),
             "<h2>Data quality</h2>",
             _table(["path", "status", "participant", "condition", "trial", "reason"], [list(q) for q in quality])
             if quality else "<p>every file is a clean, stopped trial</p>",
             "<h3>Identification failures</h3>",
             _table(["path", "status", "reason"], failed) if failed else "<p>none</p>",
             f"<p>{len(not_done)} clean recordings not identified yet</p>",
             "<h2>Per participant (practice models; Table 1 of the paper, per participant)</h2>",
             _table(["participant", "models", "orders", "mean FIT %", "FIT torque %", "DC torque [N m^2]",
                     "DC lateral offset [m^2]", "dominant pole real [1/s]"],
                    [[t["participant"], t["models"], t.get("orders"), t.get("mean_fit_percent"),
                      t.get("fit_driver_torque_percent"), (t.get("dc_gain") or {}).get("driver_torque"),
                      (t.get("dc_gain") or {}).get("lateral_offset"), t.get("dominant_pole_real")] for t in table])]
    for cap, src in figs:
        parts.append(f"<figure><img src='{src}' alt='{html.escape(cap)}'><figcaption>{html.escape(cap)}</figcaption></figure>")
    parts.append("<h2>Indicators per condition (mean over participants, 95 % t-interval)</h2>")
    conds = summary["conditions"]
    parts.append(_table(["indicator"] + conds, [[ind] + [
        (lambda d: None if d is None else f"{d['mean']:.4g} [{d['ci95'][0]:.3g}, {d['ci95'][1]:.3g}]")(
            summary["indicators"][ind]["by_condition"].get(c)) for c in conds] for ind in INDICATORS]))
    parts.append("<h3>Within-subject statistics (Friedman across conditions; adjacent levels: Wilcoxon, Holm)</h3>")
    trows = []
    for ind in INDICATORS:
        s = summary["indicators"][ind]
        f = s.get("friedman")
        nt = s.get("not_testable", {})
        if f:
            trows.append([ind, "Friedman", f"chi2 {f['chi2']:.3g}, {format_p(f['p'])}, W {f['kendall_w']:.3g}"
                          f" (n {f['n']})", None])
        elif nt.get("friedman"):
            trows.append([ind, "Friedman", f"not testable ({nt['friedman']})", None])
        for pr in s["pairwise"]:
            trows.append([ind, f"{pr['a']} -> {pr['b']}", f"diff {pr['mean_diff']:.3g} [{pr['ci95_mean_diff'][0]:.3g}, "
                          f"{pr['ci95_mean_diff'][1]:.3g}], {format_p(pr['p_holm'])} (Holm)", pr["rank_biserial"]])
        for pr in nt.get("pairwise", []):
            trows.append([ind, f"{pr['a']} -> {pr['b']}", f"not testable ({pr['not_testable']})", None])
    parts.append(_table(["indicator", "test", "result", "rank-biserial r"], trows))
    if man:
        rk = data["ranking"]
        parts.append(f"<h2>Do the models tell the participants apart? (virtual study, true {rk['parameter']})</h2>")
        parts.append(_table(["measure", "Spearman rho", "p"],
                            [[k, rk[k]["spearman"], f"{format_p(rk[k]['p'])} ({rk[k]['p_method']}, n {rk[k]['n']})"]
                             for k in ("dc_gain_lateral_offset", "dominant_pole_real") if k in rk]
                            + [[k, None, f"not testable ({why})"] for k, why in rk.get("not_testable", {}).items()]))
        if "personal" in data:
            parts.append("<h2>Personal design against the one-size design (farthest participants, sharing 0.5)</h2>")
            pr_rows = []
            for e in data["personal"]:
                for kind in ("one_size", "personal"):
                    if kind in e:
                        v = e[kind]
                        pr_rows.append([e["participant"], e["K_a"], kind, v["T_cont"], v["P_m"], v["P_c"],
                                        v["lateral_error_max_m"], v["lateral_error_mean_m"],
                                        e.get("personal_better") if kind == "personal" else None])
            parts.append(_table(["participant", "true K_a", "design", "T_cont", "P_m", "P_c", "max |y_CG| [m]",
                                 "mean |y_CG| [m]", "personal better"], pr_rows))
    parts.append("</body></html>")
    doc = "\n".join(parts)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(doc)
    return {"bytes": len(doc.encode()), "figures": len(figs), "wall_s": time.perf_counter() - t0, "data": data}
