"""Render the README blocks from the committed result JSON (``docs/results/*.json``).

A block in a Markdown file is::

    <!-- results:NAME -->
    ...generated text, never edited by hand...
    <!-- /results -->

:data:`BLOCKS` maps ``NAME`` to the parts it reads (see :mod:`services.results.parts`) and the
function that writes its text. :func:`render_all` rewrites every block of :data:`DOC_GLOBS`;
``check=True`` writes nothing and lists the blocks whose text differs from what the JSON gives.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Callable

from ..errors import InputError
from .parts import REPO, load

#: Markdown files that may hold blocks (relative to the repository root).
DOC_GLOBS = ("README.md", "services/*/README.md", "docs/*.md", "deploy/*/README.md")

#: markers stand alone on their line (a marker quoted in prose or indented code is not one)
BLOCK_RE = re.compile(r"^<!-- results:([A-Za-z0-9_]+) -->\n(.*?)^<!-- /results -->$", re.S | re.M)
OPEN_RE = re.compile(r"^<!-- results:([A-Za-z0-9_]+) -->$", re.M)
CLOSE_RE = re.compile(r"^<!-- /results -->$", re.M)


# --------------------------------------------------------------------------- formatting helpers

def f(v, fmt: str = ".3f") -> str:
    """``v`` formatted, or an empty string when it is undefined (None, NaN)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return format(v, fmt)


def span(values, fmt: str = ".3f", unit: str = "") -> str:
    """``a-b`` over ``values`` (``a`` alone when they print the same)."""
    lo, hi = format(min(values), fmt), format(max(values), fmt)
    sep = " to " if lo.startswith("-") or hi.startswith("-") or fmt.startswith("+") else "-"
    return (lo if lo == hi else f"{lo}{sep}{hi}") + unit


def _table(head: list[str], rows: list[list[str]], align: str = "---:") -> str:
    lines = ["| " + " | ".join(head) + " |", "|---|" + (align + "|") * (len(head) - 1)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _row(data: dict, label: str, where: str = "rows") -> dict:
    for r in data[where]:
        if r["label"] == label:
            return r
    raise InputError(f"docs/results/assistance_compare.json: no {where} entry labelled {label!r}")


# --------------------------------------------------------------------------- simulate and identify

SIM_COLS = (("lateral_error_max_m", "max \\|y_CG\\| [m]", ".4f"), ("lateral_error_mean_m", "mean \\|y_CG\\| [m]", ".4f"),
            ("lateral_error_std_m", "std y_CG [m]", ".4f"), ("driver_torque_peak_Nm", "peak Gamma_d [N m]", ".2f"))


def sim_driver_alone(d: dict) -> str:
    s = d["simulate"]
    rows = [[r["label"]] + [f(r["indicators"].get(k), fmt) for k, _, fmt in SIM_COLS] for r in s["livic_driver_alone"]]
    text = _table(["form"] + [h for _, h, _ in SIM_COLS], rows, "---")
    by = {r["label"]: r["indicators"] for r in s["livic_driver_alone"]}
    if {"Pade, monolithic", "exact delay, monolithic"} <= set(by):
        diff = max(abs(by["Pade, monolithic"][k] - by["exact delay, monolithic"][k]) for k, _, _ in SIM_COLS[:3])
        text += f"\n\nExact delay against Pade (monolithic): the lateral error figures differ by at most {diff:.1e} m."
    return text


OUTPUTS = (("driver_torque", "Gamma_d"), ("slip_angle", "beta"), ("yaw_rate", "r"), ("heading_error", "psi_L"),
           ("lateral_offset", "y_L"), ("steering_angle", "delta_d"), ("steering_rate", "delta_d_dot"))


def ident_orders(d: dict) -> str:
    o = d["ident_orders"]
    rows = [[str(r["order"])] + [f(r["fit_percent"].get(k), ".1f") for k, _ in OUTPUTS] for r in o["rows"]]
    return _table(["order"] + [h for _, h in OUTPUTS], rows, "---:")


def ident_second(d: dict) -> str:
    s = d["ident_second"]
    rows = [[str(r["order"]), f"`{r['driver_torque']}`", f(r["fit_percent"]["driver_torque"], ".1f"),
             f"`{r['steering_angle']}`", f(r["fit_percent"]["steering_angle"], ".1f")] for r in s["rows"]]
    rows.append(["paper, Table 1", f"`{s['paper']['driver_torque']}`", "", f"`{s['paper']['steering_angle']}`", ""])
    text = _table(["order", "Gamma_d / rho", "FIT %", "delta_d / rho", "FIT %"], rows, "---")
    both = [r for r in s["rows"] if min(r["fit_percent"]["driver_torque"], r["fit_percent"]["steering_angle"]) >= 90]
    if both:
        r = both[0]
        text += (f"\n\nFIT >= 90 % on both outputs first at order {r['order']} with this virtual driver "
                 f"({r['fit_percent']['driver_torque']:.1f} % and {r['fit_percent']['steering_angle']:.1f} %).")
    else:
        text += "\n\nNo order tried reaches FIT >= 90 % on both outputs with this virtual driver."
    return text


def ident_assisted(d: dict) -> str:
    a = d["ident_assisted"]
    ref = ", ".join(_pole(p) for p in a["reference_poles"])
    rows = [[f"{100 * r['sharing']:.0f} %", f(r["assist_peak_nm"], ".2f"), f(r["fit_curvature_only"], ".1f"),
             f(r["fit_with_assist"], ".1f"), ", ".join(f(e, ".1f") for e in r["pole_errors_pct"])] for r in a["runs"]]
    return (_table(["sharing", "peak assistance N m", "FIT % curvature only", "FIT % with assist_torque",
                    "poles off the driver alone's, %"], rows)
            + "\n\n" + f"The lab loop in lockstep (`services.labsim.twin`: labsim's participant {a['participant']} on the "
              f"{a['track']} at {a['speed']:g} m/s, the assistance core under the plan condition, the adapter's "
              f"supervisor), {a['duration_s']:g} s per run, order {a['order']}, FIT on the driver torque "
              f"(validation part); the driver alone's poles: {ref} rad/s."
            + _windows_text(a) + f" `{a['command']}`, {a['generated_utc'][:10]}.\n")


def _windows_text(a: dict) -> str:
    w = a.get("windows_driver_alone") or []
    if not w:
        return ""
    fits = [x["fit_driver_torque"] for x in w]
    low = [x for x in w if x["fit_driver_torque"] < 85.0]
    return (f" Where a trial starts matters: the driver alone's FIT on {a['duration_s']:g} s windows starting every "
            f"15 s from the scenario's start ranges {min(fits):.1f}-{max(fits):.1f} % (from the start "
            f"{w[0]['fit_driver_torque']:.1f} %); {len(low)} of {len(w)} windows are below 85 % (their last 30 % on a "
            f"gentle stretch: starts " + ", ".join(f"{x['start_s']:g}" for x in low) + " s).")


def _pole(p) -> str:
    re_, im = (p[0], p[1]) if isinstance(p, (list, tuple)) else (p, 0.0)
    return f"{re_:.3g}" if abs(im) < 1e-12 else f"{re_:.3g}{im:+.3g}j"


def _load_text(data: dict) -> str:
    load = data.get("load_average_before")
    return f", load average {load[0]:.1f} at the start" if load else ""


def ident_bench(d: dict) -> str:
    b, ib = d["bench"], d["ident_bench"]
    seeds = ib["seeds"]
    cov = ib["covariance"]
    ratio = [s / m - 1 for s, m in zip(cov["sandwich_sd_a"], cov["mc_sd_a"])]
    naive = [1 - n / m for n, m in zip(cov["naive_sd_a"], cov["mc_sd_a"])]
    text = (f"10 min of data at 100 Hz identified in {span([s['wall_s'] for s in seeds], '.2f')} s with pole errors "
            f"{span([s['pole_error_percent'] for s in seeds], '.2f')} % over seeds 0-2 "
            f"(`docs/results/ident_bench.json`{_load_text(ib)}). In the latest bench run "
            f"(`docs/results/bench.json`): {f(b.get('ident_wall_s_600s_100hz'), '.2f')} s, poles within "
            f"{f(b.get('ident_pole_error_pct'), '.2f')} %")
    if b.get("sippy_wall_s") is not None:
        text += (f"; SIPPY's discrete OE on the same data took {b['sippy_wall_s']:.0f} s, its worst output's poles "
                 f"off by {f(b.get('sippy_pole_error_pct'), '.0f')} %")
    else:
        text += f"; SIPPY did not run ({b.get('notes', {}).get('bench_ident') or b.get('sippy_note')})"
    text += (f". Covariance over {cov['runs']} Monte Carlo runs: the sandwich standard deviation of the denominator "
             f"coefficients came within {span([100 * x for x in ratio], '+.0f')} % of the Monte Carlo spread, "
             f"the naive one {span([100 * x for x in naive], '.0f')} % too small. Wall time against data length: "
             + ", ".join(f"{s['minutes']:g} min {s['wall_s']:.1f} s" for s in ib["scaling"]) + ".")
    return text


# --------------------------------------------------------------------------- assistance

ASSIST_COLS = (("lateral_error_max_m", "max\\|y_CG\\| m"), ("lateral_error_mean_m", "mean\\|y_CG\\| m"),
               ("lateral_error_std_m", "std y_CG m"), ("T_co", "T_co"), ("T_res", "T_res"), ("T_cont", "T_cont"),
               ("T_cont_deadband", "T_cont db"), ("P_m", "P_m"), ("P_c", "P_c"), ("input_modulus_margin", "Mm_i"),
               ("driver_torque_peak_Nm", "peak Gd N m"), ("driver_torque_hf_rms_Nm", "Gd >0.7 Hz rms N m"))


def _assist_table(rows: list[dict], ncols: int) -> str:
    cols = ASSIST_COLS[:ncols]
    body = []
    for r in rows:
        if "error" in r:
            body.append([r["label"], f"failed: {r['error']}"] + [""] * (ncols - 1))
        else:
            body.append([r["label"]] + [f(r.get(k)) for k, _ in cols])
    return _table(["run"] + [h for _, h in cols], body)


def assistance_table_short(d: dict) -> str:
    return _assist_table(d["assistance"]["rows"], 10)


def assistance_table(d: dict) -> str:
    return _assist_table(d["assistance"]["rows"], len(ASSIST_COLS))


def assistance_ablations(d: dict) -> str:
    return _assist_table(d["assistance"]["ablations"], len(ASSIST_COLS))


SEED_KEYS = (("lateral_error_max_m", "max", " m"), ("lateral_error_mean_m", "mean", " m"), ("T_cont", "T_cont", ""),
             ("P_m", "P_m", ""), ("P_c", "P_c", ""))


def _seed_ranges(r: dict) -> str:
    o = r["over_seeds"]
    return ", ".join(f"{name} {span([o[k]['min'], o[k]['max']], '.3f', unit)}" for k, name, unit in SEED_KEYS if k in o)


def assistance_seeds(d: dict) -> str:
    a = d["assistance"]
    lines = [f"- {r['label']}: {_seed_ranges(r)}" for r in a["rows"] if "over_seeds" in r]
    return "Over remnant seeds 1-5 (`over_seeds` in the JSON) the tuned rows stay within:\n\n" + "\n".join(lines)


#: (goal, row label, {key: (low, high)}); the bounds are the quality goals (inputs, not measurements)
GOALS = (
    ("beat the prototypes' front, nominal driver, remnant 0.2", "shared, tuned (nominal)",
     {"P_m": (0.15, None), "P_c": (0.57, None), "T_cont": (None, 0.11), "lateral_error_mean_m": (None, 0.27),
      "lateral_error_max_m": (None, 1.7), "input_modulus_margin": (0.5, None)}),
    ("paper's regime, integral driver, identified generator", "shared, tuned, identified generator (integral)",
     {"P_m": (0.15, 0.30), "T_cont": (None, 0.11), "P_c": (0.57, None), "lateral_error_mean_m": (None, 0.22),
      "lateral_error_max_m": (None, 1.39), "input_modulus_margin": (0.5, None)}),
    ("same with the exact generator (perfect-identification limit)", "shared, tuned, exact generator (integral)",
     {"P_m": (0.15, 0.30), "T_cont": (None, 0.11), "P_c": (0.57, None), "lateral_error_mean_m": (None, 0.22),
      "lateral_error_max_m": (None, 1.39), "input_modulus_margin": (0.5, None)}),
)
SHORT = {"P_m": "P_m", "P_c": "P_c", "T_cont": "T_cont", "lateral_error_mean_m": "mean", "lateral_error_max_m": "max",
         "input_modulus_margin": "Mm_i"}


def _inside(v: float, lo, hi, tol: float = 1e-6) -> bool:
    return (lo is None or v >= lo - tol) and (hi is None or v <= hi + tol)


def assistance_quality(d: dict) -> str:
    rows = []
    for goal, label, bounds in GOALS:
        r = _row(d["assistance"], label)
        target = ", ".join((f"{lo} ≤ {SHORT[k]} ≤ {hi}" if lo is not None and hi is not None else
                            f"{SHORT[k]} ≥ {lo}" if lo is not None else f"{SHORT[k]} ≤ {hi}")
                           for k, (lo, hi) in bounds.items())
        ok = all(_inside(r[k], *b) for k, b in bounds.items())
        values = ", ".join(f"{SHORT[k]} {r[k]:.3f}" for k in bounds)
        seeds = r.get("over_seeds", {})
        out = [f"{SHORT[k]} {s['min']:.3f}-{s['max']:.3f}" for k, s in seeds.items() if k in bounds
               and not (_inside(s["min"], *bounds[k]) and _inside(s["max"], *bounds[k]))]
        seed_text = ("" if not seeds else "; all five seeds inside" if not out else
                     "; outside on other seeds: " + ", ".join(out))
        rows.append([goal, target, ("**yes**" if ok else "**no**") + f" on seed 1: {values}{seed_text}"])
    return _table(["goal", "target", "reached"], rows, "---")


def _ab(d: dict, label: str) -> dict:
    return _row(d["assistance"], label, "ablations")


def assistance_caveats(d: dict) -> str:
    a = d["assistance"]
    R = lambda lbl: _row(a, lbl)  # noqa: E731
    nt, na = R("shared, tuned (nominal)"), R("driver alone (nominal)")
    ie, ii, ia = (R("shared, tuned, exact generator (integral)"), R("shared, tuned, identified generator (integral)"),
                  R("driver alone (integral)"))
    pn, pi = R("shared, paper recipe (nominal)"), R("shared, paper recipe (integral)")
    tuned = [nt, ie, ii]
    return (f"Nominal driver: tuned mean |y_CG| {nt['lateral_error_mean_m']:.3f} m against "
            f"{na['lateral_error_mean_m']:.3f} m for the driver alone. Integral driver: tuned means "
            f"{span([ie['lateral_error_mean_m'], ii['lateral_error_mean_m']])} m against "
            f"{ia['lateral_error_mean_m']:.3f} m, max |y_CG| {span([ie['lateral_error_max_m'], ii['lateral_error_max_m']], '.2f')} m "
            f"against {ia['lateral_error_max_m']:.2f} m, and the peak driver torque "
            f"{span([ie['driver_torque_peak_Nm'], ii['driver_torque_peak_Nm']], '.0f')} N m against "
            f"{ia['driver_torque_peak_Nm']:.0f} N m. The paper's own recipe on these drivers: P_m "
            f"{pn['P_m']:.3f} (nominal) / {pi['P_m']:.3f} (integral). Input modulus margin of the tuned designs: "
            f"Mm_i {span([t['input_modulus_margin'] for t in tuned])} (the paper: 0.505).")


def assistance_levers(d: dict) -> str:
    a = d["assistance"]
    R = lambda lbl: _row(a, lbl)  # noqa: E731
    A = lambda lbl: _ab(d, lbl)  # noqa: E731
    nt, ie, ii = (R("shared, tuned (nominal)"), R("shared, tuned, exact generator (integral)"),
                  R("shared, tuned, identified generator (integral)"))
    na, ia = R("driver alone (nominal)"), R("driver alone (integral)")
    pw = A("nominal tuned, paper weights c2/c4/c_da")
    npv, ipv, iipv = A("nominal tuned, no preview"), A("integral tuned, no preview"), A("integral identified, order 4, no preview")
    two = [A(lbl) for lbl in ("nominal tuned, two horizons (feedforward 0.7 s, references 0.5 s)",
                              "integral tuned, two horizons (feedforward 1.0 s, references 0.5 s)",
                              "integral identified, two horizons (feedforward 1.0 s, references 0.6 s)")]
    inplant = A("nominal tuned, preview inside the H2 plant (Pade)")
    o2, o3 = A("integral identified, order 2 generator"), A("integral identified, order 3 generator")
    white = A("nominal tuned, white curvature (no 0.2 Hz shaping)")
    nf = [A("nominal tuned, no damping floor"), A("integral tuned, no damping floor"), A("integral identified, no damping floor")]
    cons = [A("nominal tuned, consistent references"), A("integral tuned, consistent references"),
            A("integral identified, order 4, consistent references")]
    mx = "lateral_error_max_m"
    return "\n".join([
        f"1. **Sharing weights that let the feedforward act.** With the paper's c4 = 10, c_da = -10 the H2 optimum "
        f"mostly cancels `alpha_ant Gamma_ref` (P_m {R('shared, paper recipe (nominal)')['P_m']:.3f} paper recipe; "
        f"{pw['P_m']:.3f} and P_c {pw['P_c']:.2f} in the nominal preset with those weights put back). c4 = 20-30 with "
        f"c_da = -8 (c2 = 20-100) keeps the assistance; the margin bound then becomes active.",
        f"2. **Preview at run time.** The generator reads the curvature 0.4-0.7 s ahead; K is designed without preview "
        f"(`preview_in_design = false`). This cuts the bend-entry transients that set max |y_CG| (nominal "
        f"{npv[mx]:.2f} → {nt[mx]:.2f} m, integral {ipv[mx]:.2f} → {ie[mx]:.2f} m, identified {iipv[mx]:.2f} → "
        f"{ii[mx]:.2f} m). One horizon for feedforward and references matters: two horizons (the first presets) give "
        f"similar indicators but a ~1 Hz torque oscillation (driver torque above 0.7 Hz: "
        f"{span([t['driver_torque_hf_rms_Nm'] for t in two], '.2f')} N m rms against "
        f"{span([na['driver_torque_hf_rms_Nm'], ia['driver_torque_hf_rms_Nm']], '.2f')} for the drivers alone, peak "
        f"{span([t['driver_torque_peak_Nm'] for t in two], '.0f')} N m); with one horizon it is "
        f"{span([t['driver_torque_hf_rms_Nm'] for t in (nt, ie, ii)], '.2f')} N m rms, peak "
        f"{span([t['driver_torque_peak_Nm'] for t in (nt, ie, ii)], '.0f')} N m. Modelling the preview inside the H2 "
        f"plant with Pade delays (`preview_in_design = true`) gives max {inplant[mx]:.2f}, mean "
        f"{inplant['lateral_error_mean_m']:.3f} on the nominal driver but P_m {inplant['P_m']:.3f}.",
        f"3. **A richer identified generator.** Order 4 is the preset; order 2 gives T_cont {o2['T_cont']:.3f} and P_m "
        f"{o2['P_m']:.2f}; order 3 gives max {o3[mx]:.2f}, mean {o3['lateral_error_mean_m']:.3f}, T_cont "
        f"{o3['T_cont']:.3f}, P_m {o3['P_m']:.2f} (the generator's FIT per order: the README's identification table).",
        f"4. **Curvature shaping** (0.2 Hz low-pass on the curvature channel of the H2 plant): nominal P_m "
        f"{white['P_m']:.3f} → {nt['P_m']:.3f}, max |y_CG| {white[mx]:.3f} → {nt[mx]:.3f} m.",
        f"5. **A damping floor** (`zeta_min = 0.35` on the closed-loop DVR poles): max |y_CG| without → with it "
        f"{nf[0][mx]:.3f} → {nt[mx]:.3f} m (nominal), {nf[1][mx]:.3f} → {ie[mx]:.3f} m (integral, exact), "
        f"{nf[2][mx]:.3f} → {ii[mx]:.3f} m (identified); T_cont without it {nf[0]['T_cont']:.3f} / "
        f"{nf[1]['T_cont']:.3f} / {nf[2]['T_cont']:.3f}. It is kept as a robustness margin of the model.",
        f"6. **Consistent references** (`psi_L_ref = -beta_ref`, `y_L_ref = -l_s beta_ref`, `delta_d_dot_ref = d/dt "
        f"delta_d_ref`): they ask the vehicle to hold y_CG = 0, which this driver does not do: T_cont "
        f"{span([c['T_cont'] for c in cons], '.2f')}, P_c {span([c['P_c'] for c in cons], '.2f')}. They are kept as "
        f"an option (`--consistent`).",
    ])


def readme_levers(d: dict) -> str:
    a, s = d["assistance"], d["simulate"]
    R = lambda lbl: _row(a, lbl)  # noqa: E731
    o2 = _ab(d, "integral identified, order 2 generator")
    cons = [_ab(d, lbl) for lbl in ("nominal tuned, consistent references", "integral tuned, consistent references",
                                     "integral identified, order 4, consistent references")]
    nt, ii = R("shared, tuned (nominal)"), R("shared, tuned, identified generator (integral)")
    circ = s["circuit_remnant_seed1"]
    text = (f"Measured levers (one at a time, details in the assistance README): with the paper's c4 = 10 the H2 "
            f"optimum cancels most of `alpha_ant Gamma_ref` (P_m {R('shared, paper recipe (nominal)')['P_m']:.3f}); "
            f"an order 2 identified generator gives T_cont {o2['T_cont']:.2f}, P_m {o2['P_m']:.2f}; consistent "
            f"references give T_cont {span([c['T_cont'] for c in cons], '.2f')}.")
    if "over_seeds" in nt and "over_seeds" in ii:
        text += (f" Over remnant seeds 1-5: nominal tuned mean {span([nt['over_seeds']['lateral_error_mean_m'][k] for k in ('min', 'max')])} m, "
                 f"max {span([nt['over_seeds']['lateral_error_max_m'][k] for k in ('min', 'max')])} m, T_cont "
                 f"{span([nt['over_seeds']['T_cont'][k] for k in ('min', 'max')])} (the prototypes' best front, "
                 f"quoted: mean 0.29 m, max 1.87 m, T_cont 0.146); integral identified T_cont "
                 f"{span([ii['over_seeds']['T_cont'][k] for k in ('min', 'max')])}.")
    text += (f" On the built-in circuit (`ecopilot simulate --track circuit --assist shared_tuned --remnant 0.2 "
             f"--seed 1`) the nominal preset gives mean |y_CG| {circ['shared_tuned']['lateral_error_mean_m']:.3f} m "
             f"against {circ['none']['lateral_error_mean_m']:.3f} m for the driver alone.")
    return text


# --------------------------------------------------------------------------- demo and bench

def demo_summary(d: dict) -> str:
    s = d["demo"]
    w = s["wall_s"]
    ind, ref = s["indicators"], s.get("in_process") or {}
    text = (f"Measured (`{s['command']}`, `docs/results/demo_summary.json`, {s['generated_utc'][:10]}): "
            f"{s['steps']} steps ({s['mode']}, law {s['law']}), {w['total']:.1f} s wall ({w['startup']:.1f} s start-up), "
            f"{s['messages']} messages recorded, {s['sequence_gaps_total']} gaps, {s['missing_steps']} missing steps, "
            f"{sum(s['restarts'].values())} restarts")
    if ref.get("max_abs_difference"):
        text += f", equal to the co-simulation to {max(ref['max_abs_difference'].values()):.1e}"
    if ref.get("driver_alone"):
        al = ref["driver_alone"]
        text += (f"; mean |y_CG| {ind['lateral_error_mean_m']:.3f} m against "
                 f"{al['lateral_error_mean_m']:.3f} m for the driver alone")
        if ind.get("lateral_error_max_m") is not None and al.get("lateral_error_max_m") is not None:
            text += f", max {ind['lateral_error_max_m']:.3f} m against {al['lateral_error_max_m']:.3f} m"
    return text + "."


def tuning_summary(d: dict) -> str:
    """The committed ``ecopilot tune`` run (docs/results/tuning/result.json): per law and driver the
    cells meeting the whole goal and the lane, the binding constraints, the integral action, the
    demo cell and the wall time."""
    from collections import Counter

    r = d["tuning"]
    cells = r["cells"]
    laws = list(cells[0]["laws"])
    drivers = list(dict.fromkeys(c["driver"] for c in cells))
    rows = []
    for law in laws:
        for drv in drivers:
            sub = [c for c in cells if c["driver"] == drv]
            parts = []
            for held in (False, True):
                s2 = [c for c in sub if c["heldout"] == held]
                lane = sum(1 for c in s2 if c["laws"][law]["lateral_error_max_m"] < c["alone"]["lateral_error_max_m"]
                           and c["laws"][law]["lateral_error_mean_m"] <= c["alone"]["lateral_error_mean_m"])
                parts.append(f"{lane}/{len(s2)}")
            met = sum(1 for c in sub if c["laws"][law]["meets_goal"])
            cnt = Counter(b for c in sub for b in c["laws"][law]["binding"])
            rows.append([law, drv, " / ".join(parts), f"{met}/{len(sub)}",
                         ", ".join(f"{k} {n}" for k, n in cnt.most_common()) or "none"])
    text = _table(["law", "driver", "lane ok (search / held out)", "goal met", "binding (cells)"], rows, "---")
    notes = r.get("integral_action") or {}
    if notes:
        text += "\n\n" + "\n".join(f"- integral action, {k}: {v}" for k, v in notes.items())
    demo = [c for c in cells if c["driver"] == "nominal" and c["track"] == "circuit" and c["speed"] == 18.0]
    if demo:
        c = demo[0]
        a = c["alone"]
        text += (f"\n\nDemo cell (circuit, 18 m/s, nominal driver, {r['spec']['matrix']['torque_cap']:g} N m cap, remnant "
                 f"{r['spec']['matrix']['remnant']:g}, seeds {', '.join(str(s) for s in r['spec']['matrix']['report_seeds'])}): "
                 f"driver alone max {a['lateral_error_max_m']:.3f} / mean {a['lateral_error_mean_m']:.3f} m; "
                 + "; ".join(f"`{n}` {x['lateral_error_max_m']:.3f} / {x['lateral_error_mean_m']:.3f} m, P_m "
                             f"{x['P_m']:.3f}, T_cont {x['T_cont']:.3f}, P_c {x['P_c']:.2f}"
                             for n, x in c["laws"].items()) + ".")
    g = r["spec"]["goal"]
    fast = [c for c in cells if c["speed"] >= 24.0]
    if fast and "tuned" in laws:
        est = [c["alone"].get("P_m_cap_estimate") for c in fast if c["alone"].get("P_m_cap_estimate") is not None]
        pm = [c["laws"]["tuned"]["P_m"] for c in fast]
        if est:
            text += (f"\n\nAt >= 24 m/s even an assistance that took over min(|Gamma_d|, cap) of the driver alone's torque "
                     f"at every sample would reach P_m {span(est, '.2f')} (`P_m_cap_estimate`); `tuned` gets {span(pm, '.2f')}.")
    for drv in drivers:
        slow = [c for c in cells if c["driver"] == drv and c["speed"] <= 18.0 and "tuned" in c["laws"]]
        if slow:
            text += (f" {drv.capitalize()} driver at <= 18 m/s: `tuned` P_m {span([c['laws']['tuned']['P_m'] for c in slow], '.2f')}.")
    for key, n in r.get("nodes", {}).items():
        pts = [p for p in n.get("front", []) if p["P_m"] >= g["P_m_min"]]
        if pts and n["speed"] <= 18.0:
            text += (f" Trials of {key} m/s with P_m >= {g['P_m_min']:g}: {len(pts)} of {len(n['front'])}, worst mean ratio "
                     f">= {min(p['mean_ratio'] for p in pts):.2f}, T_cont >= {min(p['T_cont'] for p in pts):.3f}, "
                     f"P_c <= {max(p['P_c'] for p in pts):.2f}.")
    text += (f"\n\nWall time: {r['wall_s']:.0f} s in all ({r['search_wall_s']:.0f} s search, "
             f"{r['spec']['search']['trials']} trials per node, jobs = {r['spec']['search']['jobs']}).")
    return text


def _tuning_bounds(r: dict) -> str:
    """services/tuning/README.md: what binds per speed band (:func:`services.tuning.report.bounds_markdown`)."""
    from ..tuning.report import bounds_markdown

    if not r.get("cells") or "bounds" not in r["cells"][0]:
        raise InputError("docs/results/tuning/result.json has no per-cell bounds; run `ecopilot tune --report "
                         "docs/results/tuning/result.json --refresh --json docs/results/tuning/result.json`")
    return bounds_markdown(r)


def _b(b: dict, key: str, fmt: str = ".3g", unit: str = "") -> str:
    v = b.get(key)
    if v is None:
        return "null (" + str(b.get("notes", {}).get(key, "not run")) + ")"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return format(v, fmt) + unit


def bench_machine(d: dict) -> str:
    b = d["bench"]
    m = b.get("machine", {})
    return (f"Latest {'quick' if b.get('quick') else 'full'} run (`docs/results/bench.json`, {b['generated_utc'][:10]}, "
            f"revision {b.get('revision')}): {m.get('cpus')} cores ({m.get('cpu')}, "
            f"{(m.get('mem_total_kb') or 0) / 2**20:.0f} GiB, Python {m.get('python')}), shared with other work"
            f"{_load_text(b)}, {b['bench_wall_s']:.0f} s in all.")


#: fault-injection figures of docs/safety.md: bench key -> (what it measures, unit)
SAFETY_FIGURES = (
    ("fault_assist_kill_fade_ms", "assistance SIGKILL -> torque 0 at the simulator", " ms"),
    ("fault_assist_stop_fade_ms", "assistance SIGSTOP -> torque 0 at the simulator", " ms"),
    ("fault_adapter_stop_torque_ms", "wheel adapter SIGSTOP at the cap -> device torque 0", " ms"),
    ("fault_adapter_hup_torque_ms", "SIGHUP inside an effect upload -> device torque 0, effect erased", " ms"),
    ("fault_assist_restart_fade_ms", "assistance SIGKILL before its restart -> torque 0", " ms"),
    ("fault_assist_restart_resume_ms", "restarted assistance: first new command -> torque again", " ms"),
    ("fault_assist_restart_ramp_ms", "restarted assistance: ramp from zero to the request", " ms"),
    ("fault_sim_restart_resync_ms", "restarted simulator (seq back to 1) -> resynchronised", " ms"),
    ("fault_sim_restart_resume_ms", "restarted simulator -> torque again", " ms"),
    ("fault_false_rejections", "BAD_MESSAGE events in a clean 10 s real-time run", ""),
    ("fault_recorder_kill_lost_ms", "recorder SIGKILL -> data lost before the kill", " ms"),
    ("fault_torque_bounded", "torque within cap and slew in every kill/stop trial", ""),
    ("fault_restart_torque_bounded", "torque within cap and slew in every restart trial", ""),
    ("fault_adapter_ok", "adapter trials: bounded, zero while stopped, clean exit, effect erased", ""),
)


def safety_faults(d: dict) -> str:
    b = d["bench_faults"]
    rows = [[f"`{k}`", what, _b(b, k, ".1f" if unit else ".0f", unit)] for k, what, unit in SAFETY_FIGURES]
    head = (f"Worst of the trials of `ecopilot bench --only bench_faults` (`docs/results/bench_faults.json`, "
            f"{b['generated_utc'][:10]}, revision {b.get('revision')}{_load_text(b)}):\n\n")
    return head + _table(["bench key", "what", "measured"], rows, align="---")


def lab_bench(d: dict) -> str:
    """deploy/lab/README.md: the three-host namespace lab and the 1 kHz soak (``bench_lab.json``)."""
    b = d["bench_lab"]
    per = b.get("soak_per_minute") or []

    def worst(key: str) -> float | None:
        v = [m[key] for m in per if m.get(key) is not None]
        return max(v) if v else None

    p50 = [m["rtt_p50_ms"] for m in per if m.get("rtt_p50_ms") is not None]
    rows = [
        ["`multihost_partition_zero_torque_ms`", "control PC cut off -> torque at the simulator 0",
         _b(b, "multihost_partition_zero_torque_ms", ".1f", " ms")],
        ["`multihost_heal_reengage_ms`", "heal -> torque again (then the ramp)", _b(b, "multihost_heal_reengage_ms", ".0f", " ms")],
        ["`multihost_reengage_max_rate_nm_s`", "steepest rise after the heal (ramp: "
         + _b(b, "multihost_ramp_rate_nm_s", ".2f", " N m/s") + ")", _b(b, "multihost_reengage_max_rate_nm_s", ".2f", " N m/s")],
        ["`multihost_rtt_p99_ms`", "adapter's loop round trip p99 under 5 +- 2 ms, 1 % loss, emulated "
         + _b(b, "multihost_emulated_rtt_ms", ".0f", " ms") + " subtracted", _b(b, "multihost_rtt_p99_ms", ".1f", " ms")],
        ["`multihost_switch_frames_dropped`", "frames the 1 % loss dropped", _b(b, "multihost_switch_frames_dropped", ".0f", "")],
        ["`multihost_impaired_missing` / `_marked`", "messages missing in the recording under loss / counted and marked",
         _b(b, "multihost_impaired_missing", ".0f", "") + " / " + _b(b, "multihost_impaired_marked", ".0f", "")],
        ["`multihost_recording_gap_markers`", "gap markers of the recording PC's partition"
         + (f" of {b['multihost_recording_partition_s']:g} s" if b.get("multihost_recording_partition_s") else "")
         + " (longest silence "
         + _b(b, "multihost_recording_gap_max_silent_s", ".2f", " s") + ")", _b(b, "multihost_recording_gap_markers", ".0f", "")],
        ["`soak_rss_growth_pct`", f"resident memory growth of every process, minute 1 to {b.get('soak_minutes', 0):g}",
         _b(b, "soak_rss_growth_pct", ".2f", " %")],
        ["`soak_lost`", "messages lost in the soak's recording (recorder's own count: "
         + _b(b, "soak_recorder_gaps", ".0f", "") + ")", _b(b, "soak_lost", ".0f", "")],
        ["`soak_late_commands`", f"simulator steps whose torque was older than 2 periods, of "
         + _b(b, "soak_steps", ".0f", ""), _b(b, "soak_late_commands", ".0f", "")],
        ["loop round trip per minute", "median of the minutes' p50 / worst minute's p99",
         (f"{sorted(p50)[len(p50) // 2]:.2f}" if p50 else "n/a") + " / " + _b(b, "soak_rtt_p99_ms_worst_minute", ".2f", " ms")],
        ["load average during the soak", "largest 1-minute load sampled (2 shared cores)",
         (f"{worst('load_1min'):.1f}" if worst("load_1min") is not None else "not recorded")],
    ]
    failed = "".join(f"\n\nThe part `{k}` of this run failed: {v}" for k, v in (b.get("notes") or {}).items()
                     if k in ("bench_multihost", "bench_soak"))
    head = (f"`{b['command']}` (`docs/results/bench_lab.json`, {b['generated_utc'][:10]}, revision "
            f"{b.get('revision')}{_load_text(b)}; the soak at {b.get('soak_rate_hz', 0):g} Hz for "
            f"{b.get('soak_minutes', 0):g} min):\n\n")
    return head + _table(["bench key", "what", "measured"], rows, align="---") + failed


def bench_table(d: dict) -> str:
    b = d["bench"]
    rt = d.get("bench_rt")
    rows = [
        [f"simulator, {Path(str(b.get('sim_track', ''))).name or '?'}, dt 10 ms (`sim_realtime_factor_dt10ms`)", _b(b, "sim_realtime_factor_dt10ms", ".0f", "x real time"),
         "plain loop over the same discretisation " + _b(b, "sim_step_loop_realtime_factor_dt10ms", ".0f", "x"), ">= 1000x"],
        ["simulator, dt 1 ms (`sim_realtime_factor_dt1ms`)", _b(b, "sim_realtime_factor_dt1ms", ".0f", "x"),
         "plain loop " + _b(b, "sim_step_loop_realtime_factor_dt1ms", ".0f", "x"), ""],
        ["identification, 600 s at 100 Hz, 7 outputs, 15 dB AR(2) noise (`ident_wall_s_600s_100hz`)",
         _b(b, "ident_wall_s_600s_100hz", ".2f", " s") + ", poles within " + _b(b, "ident_pole_error_pct", ".2f", " %")
         + " (zeros " + _b(b, "ident_zero_error_pct", ".1f", " %") + ")",
         f"SIPPY OE on {_b(b, 'sippy_data_minutes', 'g', ' min')} of the same data: " + _b(b, "sippy_wall_s", ".0f", " s")
         + ", worst output's poles off by " + _b(b, "sippy_pole_error_pct", ".0f", " %"), "<= 2 s, 2 %"],
        ["synthesis, 10 starts (`design_wall_s_10_starts`)", _b(b, "design_wall_s_10_starts", ".2f", " s") + ", H2 gap "
         + _b(b, "design_h2_gap_pct", ".1f", " %") + " to the best of " + _b(b, "design_reference_starts", "d") + " starts, Mm_i "
         + _b(b, "design_mm_i", ".3f"), _b(b, "design_reference_starts", "d") + " starts " + _b(b, "design_reference_wall_s", ".1f", " s"),
         "<= 15 s, 1 %"],
        ["1 kHz loop across processes, default scheduling (`loop_rtt_*`)", "p50 " + _b(b, "loop_rtt_p50_ms", ".2f") + ", p99 "
         + _b(b, "loop_rtt_p99_ms", ".2f") + ", max " + _b(b, "loop_rtt_max_ms", ".1f") + " ms, " + _b(b, "loop_lost", "d")
         + " lost, " + _b(b, "loop_late_commands", "d") + " late commands",
         "raw ping-pong p50 " + _b(b, "zenoh_floor_rtt_p50_ms", ".2f") + ", p99 " + _b(b, "zenoh_floor_rtt_p99_ms", ".2f") + " ms",
         "p99 <= 1 ms, <= 1.5x floor"],
    ]
    if rt:
        rows.append([f"same, `--rt-priority {rt.get('rt_priority')}` (SCHED_FIFO on vehicle, driver, assistance and the floor; `docs/results/bench_rt.json`)", "p50 "
                     + _b(rt, "loop_rtt_p50_ms", ".2f") + ", p99 " + _b(rt, "loop_rtt_p99_ms", ".2f") + ", max "
                     + _b(rt, "loop_rtt_max_ms", ".1f") + " ms, " + _b(rt, "loop_lost", "d") + " lost",
                     "ping-pong p50 " + _b(rt, "zenoh_floor_rtt_p50_ms", ".2f") + ", p99 " + _b(rt, "zenoh_floor_rtt_p99_ms", ".2f") + " ms", "same"])
    rows.append([f"lockstep with recorder and metrics (nice {b.get('lockstep_observer_nice')}), default scheduling (`lockstep_steps_per_s`)",
                 _b(b, "lockstep_steps_per_s", ".0f", " steps/s"), "", ">= 2000"])
    if rt:
        rows.append([f"same, `--rt-priority {rt.get('rt_priority')}`", _b(rt, "lockstep_steps_per_s", ".0f", " steps/s"), "", "same"])
    rows += [
        ["recorder, 500 000 messages as fast as the publisher goes (`recorder_msgs_per_s`)",
         _b(b, "recorder_msgs_per_s", ".0f", " msg/s") + ", " + _b(b, "recorder_lost", "d") + " lost",
         "publisher alone " + _b(b, "recorder_publisher_msgs_per_s", ".0f", " msg/s"), ">= 20 000, 0 lost"],
        ["MCAP read back, independent reader (`mcap_read_msgs_per_s`)", _b(b, "mcap_read_msgs_per_s", ".0f", " msg/s")
         + " (decode " + _b(b, "mcap_decode_msgs_per_s", ".0f") + ")", "", ""],
        [f"recorder SIGKILLed at {_b(b, 'fault_recorder_kills', 'd')} random moments (`fault_recorder_kill_lost_ms`)",
         "at most " + _b(b, "fault_recorder_kill_lost_ms", ".0f", " ms") + " of data lost", "flush period 50 ms", "<= 100 ms"],
        ["assistance SIGKILL / SIGSTOP, torque at the simulator zero after (`fault_assist_*_fade_ms`)",
         _b(b, "fault_assist_kill_fade_ms", ".1f") + " ms / " + _b(b, "fault_assist_stop_fade_ms", ".1f") + " ms, bounded and stays zero: "
         + _b(b, "fault_torque_bounded"), "watchdog 20 ms + fade 60 ms", "<= 100 ms"],
    ]
    met = _bench_goals(b, rt)
    for r in rows:
        keys = [k for k in met if r[0].startswith(k)]
        r.append(met[keys[0]] if keys and r[3] else "")
    lock_rt = [r for r in rows if r[0].startswith("same, `--rt-priority") and "steps/s" in r[1]]
    for r in lock_rt:
        r[-1] = "yes" if rt and (rt.get("lockstep_steps_per_s") or 0) >= 2000 else "**no**"
    return _table(["figure", "value", "baseline in the same run", "goal", "met"], rows, "---")


def _v(b: dict | None, key: str):
    return None if b is None else b.get(key)


def _bench_goals(b: dict, rt: dict | None) -> dict[str, str]:
    """figure label prefix -> "yes" / "no" / "" (not measured) against the goal column."""
    def yes(*conds) -> str:
        if any(c is None for c in conds):
            return ""
        return "yes" if all(conds) else "**no**"

    def cmp(v, op, lim):
        return None if v is None else (v >= lim if op == ">=" else v <= lim)

    def loop(x):
        p99, floor = _v(x, "loop_rtt_p99_ms"), _v(x, "zenoh_floor_rtt_p99_ms")
        return yes(cmp(p99, "<=", 1.0), None if p99 is None or not floor else p99 / floor <= 1.5)

    out = {}
    for label, value in (
        ("simulator, ", yes(cmp(_v(b, "sim_realtime_factor_dt10ms"), ">=", 1000))),
        ("identification, ", yes(cmp(_v(b, "ident_wall_s_600s_100hz"), "<=", 2), cmp(_v(b, "ident_pole_error_pct"), "<=", 2))),
        ("synthesis, ", yes(cmp(_v(b, "design_wall_s_10_starts"), "<=", 15), cmp(_v(b, "design_h2_gap_pct"), "<=", 1))),
        ("1 kHz loop", loop(b)),
        ("same, `--rt-priority", loop(rt)),
        ("lockstep ", yes(cmp(_v(b, "lockstep_steps_per_s"), ">=", 2000))),
        ("recorder, ", yes(cmp(_v(b, "recorder_msgs_per_s"), ">=", 20000), None if _v(b, "recorder_lost") is None else _v(b, "recorder_lost") == 0)),
        ("recorder SIGKILLed", yes(cmp(_v(b, "fault_recorder_kill_lost_ms"), "<=", 100))),
        ("assistance SIGKILL", yes(cmp(_v(b, "fault_assist_kill_fade_ms"), "<=", 100), cmp(_v(b, "fault_assist_stop_fade_ms"), "<=", 100),
                                   _v(b, "fault_torque_bounded"))),
    ):
        out[label] = value
    return out


def study_virtual(d: dict) -> str:
    """The README's virtual study: the command sequence with its times, the ranking, personal vs one size."""
    s = d["study"]
    rep = s["report"]
    out = [_table(["step", "wall [s]"], [[f"`{st['command'].split(' --')[0]}`", f(st["wall_s"], ".0f")]
                                          for st in s["steps"]]), ""]
    out.append(f"Load average (1, 5, 15 min) when it started: {', '.join(map(str, s.get('load_average_before') or []))} "
               "on 2 cores." + (f" {s['load_note'][0].upper()}{s['load_note'][1:]}." if s.get("load_note") else ""))
    rk = rep.get("ranking", {})
    for key, label in (("dc_gain_lateral_offset", "identified DC gain curvature -> lateral offset"),
                       ("dominant_pole_real", "identified dominant pole (real part)")):
        if key in rk:
            out.append(f"- {label} against the true {rk['parameter']} of the {len(rk['participants'])} participants: "
                       f"Spearman rho = {rk[key]['spearman']:.3f} (p = {rk[key]['p']:.2g})")
    rows = []
    for e in rep.get("personal", []):
        for kind in ("one_size", "personal"):
            if kind in e:
                v = e[kind]
                rows.append([e["participant"], f(e["K_a"], ".2f"), kind.replace("_", " "), f(v["T_cont"], ".4f"),
                             f(v["P_m"], ".3f"), f(v["P_c"], ".3f"), f(v["lateral_error_max_m"], ".3f"),
                             f(v["lateral_error_mean_m"], ".3f"),
                             ("yes" if e.get("personal_better") else "no") if kind == "personal" else ""])
    if rows:
        out += ["", _table(["participant", "true K_a", "design", "T_cont", "P_m", "P_c", "max \\|y_CG\\| [m]",
                             "mean \\|y_CG\\| [m]", "personal better"], rows)]
    return "\n".join(out) + "\n"


def study_bench(d: dict) -> str:
    b = d["study_bench"]
    rows = [["catalogue index (`study_index_recordings_per_s`)", f(b.get("study_index_recordings_per_s"), ".2f")
             + " recordings/s"],
            ["batch identification, orders 2-3, `--jobs 1` (`study_identify_recordings_per_s_jobs1`)",
             f(b.get("study_identify_recordings_per_s_jobs1"), ".3f") + " recordings/s"],
            ["same, `--jobs 2` (`study_identify_recordings_per_s_jobs2`)",
             f(b.get("study_identify_recordings_per_s_jobs2"), ".3f") + " recordings/s, "
             + f(b.get("study_identify_jobs2_over_jobs1"), ".2f") + "x `--jobs 1` in the same run"],
            ["report, no personal-design simulations (`study_report_wall_s`)", f(b.get("study_report_wall_s"), ".1f") + " s"]]
    return (_table(["figure", "value"], rows) + f"\n\n`{b['command']}` ({b.get('study_index_recordings')} recordings "
            f"of 30-40 s, {b['generated_utc'][:10]}, 2 shared cores; load average "
            + (", ".join(map(str, b["load_average_before"])) + " at the start" if b.get("load_average_before")
               else b.get("load_note", "not recorded")) + ").\n")


#: block name -> (parts it reads, renderer)
BLOCKS: dict[str, tuple[tuple[str, ...], Callable[[dict], str]]] = {
    "sim_driver_alone": (("simulate",), sim_driver_alone),
    "ident_bench": (("bench", "ident_bench"), ident_bench),
    "ident_orders": (("ident_orders",), ident_orders),
    "ident_second": (("ident_second",), ident_second),
    "ident_assisted": (("ident_assisted",), ident_assisted),
    "assistance_table_short": (("assistance",), assistance_table_short),
    "assistance_table": (("assistance",), assistance_table),
    "assistance_ablations": (("assistance",), assistance_ablations),
    "assistance_seeds": (("assistance",), assistance_seeds),
    "assistance_quality": (("assistance",), assistance_quality),
    "assistance_caveats": (("assistance",), assistance_caveats),
    "assistance_levers": (("assistance",), assistance_levers),
    "readme_levers": (("assistance", "simulate"), readme_levers),
    "demo_summary": (("demo",), demo_summary),
    "tuning_summary": (("tuning",), tuning_summary),
    "tuning_bounds": (("tuning",), lambda d: _tuning_bounds(d["tuning"])),
    "bench_machine": (("bench",), bench_machine),
    "bench_table": (("bench",), bench_table),
    "safety_faults": (("bench_faults",), safety_faults),
    "lab_bench": (("bench_lab",), lab_bench),
    "study_virtual": (("study",), study_virtual),
    "study_bench": (("study_bench",), study_bench),
}


def _optional(part: str, root: Path) -> dict | None:
    try:
        return load(part, root)
    except InputError:
        if part == "bench_rt":
            return None
        raise


def render_block(name: str, root: Path = REPO, cache: dict | None = None) -> str:
    """The text of block ``name`` from the JSON under ``root/docs/results``."""
    if name not in BLOCKS:
        raise InputError(f"block {name!r} is unknown; known: {', '.join(BLOCKS)}")
    parts, fn = BLOCKS[name]
    cache = {} if cache is None else cache
    for p in parts + (("bench_rt",) if name == "bench_table" else ()):
        if p not in cache:
            cache[p] = _optional(p, root)
    return fn(cache).rstrip("\n") + "\n"


def render_text(text: str, label: str, root: Path = REPO, cache: dict | None = None) -> tuple[str, list[str]]:
    """``text`` with every block re-rendered, and the names of the blocks whose text changed."""
    opened = OPEN_RE.findall(text)
    closed = BLOCK_RE.findall(text)
    n_close = len(CLOSE_RE.findall(text))
    if len(opened) != len(closed) or n_close != len(closed):
        raise InputError(f"{label}: a `<!-- results:NAME -->` block is not closed by `<!-- /results -->` "
                         f"({len(opened)} opened, {n_close} closed)")
    changed: list[str] = []

    def sub(m: re.Match) -> str:
        name = m.group(1)
        try:
            new = render_block(name, root, cache)
        except InputError as exc:
            raise InputError(f"{label}: block {name}: {exc}") from None
        if new != m.group(2):
            changed.append(name)
        return f"<!-- results:{name} -->\n{new}<!-- /results -->"

    return BLOCK_RE.sub(sub, text), changed


def doc_files(root: Path = REPO) -> list[Path]:
    out: list[Path] = []
    for g in DOC_GLOBS:
        out += sorted(root.glob(g))
    return out


def render_all(root: Path = REPO, check: bool = False) -> list[str]:
    """Render (or with ``check`` only compare) every block of :func:`doc_files`.

    Returns one line per block that differs (``FILE: block NAME ...``); with ``check`` nothing is written.
    """
    cache: dict = {}
    problems = []
    for path in doc_files(root):
        text = path.read_text()
        if not OPEN_RE.search(text) and not CLOSE_RE.search(text):
            continue
        rel = path.relative_to(root)
        new, changed = render_text(text, str(rel), root, cache)
        for name in changed:
            problems.append(f"{rel}: block {name} differs from what docs/results/ renders"
                            + (" (run `ecopilot results render`)" if check else " (rewritten)"))
        if changed and not check:
            path.write_text(new)
    return problems
