"""The paper's results side by side (``ecopilot compare``): Table 2, Fig. 9/10 and the trade-off chart.

Every row is simulated on the same run: the LIVIC track at 18 m/s, dt 0.01 s, Pade driver delay,
driver remnant 0.2 N m rms (1 Hz low-pass, seeded), torque cap 10 N m and slew 100 N m/s,
``alpha_ant = alpha_comp = 0.5``. T_cont is given raw and with a 0.05 N m dead-band (both torques
below it ignored). The "paper" row quotes the paper's Table 2 (not simulated).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..driver.params import DriverParams
from ..jsonio import json_safe
from ..road.tracks import get_track
from ..simulation import Scenario, simulate
from ..laws import NoAssist
from .controller import SharedController
from .design import DesignSpec, build_generator, cached_design
from .generator import steady_state_generator

PRESETS = Path(__file__).resolve().parent / "presets"
PAPER_TABLE2 = {"lateral_error_max_m": 1.39, "lateral_error_mean_m": 0.22, "lateral_error_std_m": 0.31,
                "T_co": 0.47, "T_res": 0.41, "T_cont": 0.11, "P_m": 0.22, "P_c": 0.57,
                "input_modulus_margin": 0.505}
COLUMNS = ("lateral_error_max_m", "lateral_error_mean_m", "lateral_error_std_m", "T_co", "T_res", "T_cont",
           "T_cont_deadband", "P_m", "P_c", "input_modulus_margin", "driver_torque_peak_Nm", "driver_torque_hf_rms_Nm")
HEAD = ("max|y_CG| m", "mean|y_CG| m", "std y_CG m", "T_co", "T_res", "T_cont", "T_cont db", "P_m", "P_c", "Mm_i",
        "peak Gd N m", "Gd >0.7 Hz rms N m")


def hf_rms(x: np.ndarray, dt: float, cutoff_hz: float = 0.7) -> float:
    """rms of ``x`` above ``cutoff_hz`` (2nd-order Butterworth high-pass, zero phase): the
    steering-torque oscillation a driver would feel."""
    from scipy.signal import butter, filtfilt

    b, a = butter(2, cutoff_hz * 2 * dt, "high")
    return float(np.std(filtfilt(b, a, x)))


@dataclass(frozen=True)
class Row:
    label: str
    driver: DriverParams
    law: str            # none | shared | feedforward | feedback | rajamani
    spec: DesignSpec | None


def preset(name: str) -> DesignSpec:
    """A tuned design of ``services/assistance/presets/NAME.toml``."""
    return DesignSpec.from_toml(PRESETS / f"{name}.toml")


def _controller(row: Row) -> tuple[object, float]:
    if row.law == "none":
        return NoAssist(), math.nan
    d = cached_design(row.spec, dp=row.driver)
    s = row.spec
    if row.law == "rajamani":
        gen = steady_state_generator(speed=s.speed)
    else:
        gen = build_generator(s, dp=row.driver)
    law = SharedController(d.K, gen, s.alpha_ant, preview=s.preview, ref_preview=s.ref_preview,
                           feedforward=row.law != "feedback", feedback=row.law != "feedforward", name=row.law)
    return law, d.result.input_modulus_margin


def run_row(row: Row, track, remnant: float, seed: int, seeds: tuple[int, ...] = ()):
    law, mm = _controller(row)
    sc = Scenario(track=track, speed=18.0, dt=0.01, assist=law, remnant_rms=remnant, seed=seed, driver=row.driver)
    r = simulate(sc)
    ind = r.indicators(deadband=0.05)
    out = {k: float(ind[k]) for k in COLUMNS if k in ind}
    out["input_modulus_margin"] = mm
    out["driver_torque_peak_Nm"] = float(ind["driver_torque_peak_Nm"])
    out["driver_torque_hf_rms_Nm"] = hf_rms(r["driver_torque"], sc.dt)
    if row.law != "none":
        from .synthesis import min_damping

        d = cached_design(row.spec, dp=row.driver)
        out["min_damping_ratio"] = min_damping(d.plant, d.K)
    if seeds:
        spread = {}
        for sd in seeds:
            ri = simulate(Scenario(track=track, speed=18.0, dt=0.01, assist=law, remnant_rms=remnant, seed=sd,
                                   driver=row.driver)).indicators(deadband=0.05)
            for k in ("lateral_error_max_m", "lateral_error_mean_m", "T_cont", "P_m", "P_c"):
                spread.setdefault(k, []).append(float(ri[k]))
        out["over_seeds"] = {k: {"min": min(v), "max": max(v), "mean": float(np.mean(v))} for k, v in spread.items()}
    return out, r


def default_rows() -> list[Row]:
    nom, integ = DriverParams(), DriverParams(K_i=0.5)
    paper = DesignSpec()
    rows = [
        Row("driver alone (nominal)", nom, "none", None),
        Row("shared, paper recipe (nominal)", nom, "shared", paper),
        Row("feedforward only (nominal)", nom, "feedforward", paper),
        Row("feedback only (nominal)", nom, "feedback", paper),
        Row("rajamani + feedback (nominal)", nom, "rajamani", paper),
        Row("shared, tuned (nominal)", nom, "shared", preset("nominal_tuned")),
        Row("driver alone (integral)", integ, "none", None),
        Row("shared, paper recipe (integral)", integ, "shared", paper),
        Row("shared, tuned, exact generator (integral)", integ, "shared", preset("integral_tuned")),
    ]
    try:
        rows.append(Row("shared, tuned, identified generator (integral)", integ, "shared",
                        preset("integral_identified")))
    except Exception:  # noqa: BLE001 - a preset that does not load is left out
        pass
    return rows


def ablation_rows() -> list[Row]:
    """One lever changed at a time from the tuned presets (what made the difference)."""
    nom, integ = DriverParams(), DriverParams(K_i=0.5)
    tn, ti = preset("nominal_tuned"), preset("integral_tuned")
    rows = [
        Row("nominal tuned, no damping floor", nom, "shared", tn.replace(zeta_min=0.0)),
        Row("nominal tuned, two horizons (feedforward 0.7 s, references 0.5 s)", nom, "shared",
            tn.replace(preview=0.7, ref_preview=0.5)),
        Row("nominal tuned, no preview", nom, "shared", tn.replace(preview=0.0, ref_preview=None)),
        Row("nominal tuned, white curvature (no 0.2 Hz shaping)", nom, "shared",
            tn.replace(weights=dataclasses.replace(tn.weights, rho_filter_hz=0.0))),
        Row("nominal tuned, paper weights c2/c4/c_da", nom, "shared",
            tn.replace(weights=dataclasses.replace(tn.weights, c2=20.0, c4=10.0, c_da=-10.0))),
        Row("nominal tuned, preview inside the H2 plant (Pade)", nom, "shared", tn.replace(preview_in_design=True)),
        Row("nominal tuned, consistent references", nom, "shared", tn.replace(consistent=True)),
        Row("integral tuned, no damping floor", integ, "shared", ti.replace(zeta_min=0.0)),
        Row("integral tuned, two horizons (feedforward 1.0 s, references 0.5 s)", integ, "shared",
            ti.replace(preview=1.0, ref_preview=0.5)),
        Row("integral tuned, no preview", integ, "shared", ti.replace(preview=0.0, ref_preview=None)),
        Row("integral tuned, consistent references", integ, "shared", ti.replace(consistent=True)),
    ]
    try:
        ii = preset("integral_identified")
        rows += [
            Row("integral identified, no damping floor", integ, "shared", ii.replace(zeta_min=0.0)),
            Row("integral identified, two horizons (feedforward 1.0 s, references 0.6 s)", integ, "shared",
                ii.replace(preview=1.0, ref_preview=0.6)),
            Row("integral identified, order 2 generator", integ, "shared", ii.replace(model_order=2)),
            Row("integral identified, order 3 generator", integ, "shared", ii.replace(model_order=3)),
            Row("integral identified, order 4, consistent references", integ, "shared", ii.replace(consistent=True)),
            Row("integral identified, order 4, no preview", integ, "shared", ii.replace(preview=0.0, ref_preview=None)),
        ]
    except Exception:  # noqa: BLE001
        pass
    return rows


def markdown_table(results: list[tuple[str, dict]]) -> str:
    lines = ["| run | " + " | ".join(HEAD) + " |", "|---|" + "---:|" * len(HEAD)]
    for label, r in results:
        cells = []
        for k in COLUMNS:
            v = r.get(k)
            cells.append("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sweep(spec: DesignSpec, driver: DriverParams, track, levels, remnant: float, seed: int) -> list[dict]:
    """Indicators over the sharing level ``alpha_ant = alpha_comp`` (one design per level)."""
    out = []
    for a in levels:
        s = spec.replace(alpha_ant=float(a), alpha_comp=float(a))
        try:
            r, _ = run_row(Row(f"a={a}", driver, "shared", s), track, remnant, seed)
        except Exception as exc:  # noqa: BLE001 - an infeasible level is reported, not fatal
            out.append({"level": float(a), "error": str(exc)})
            continue
        out.append({"level": float(a), **r})
    return out


def run_compare(track: str, json_path: str, plots: str | None = None, readme_table: str | None = None,
                seed: int = 1, remnant: float = 0.2, quick: bool = False) -> dict:
    t0 = time.perf_counter()
    tr = get_track(track)
    rows = default_rows()
    results: list[tuple[str, dict]] = [("paper, Table 2 (quoted)", dict(PAPER_TABLE2))]
    runs = {}
    for row in rows:
        tuned = "tuned" in row.label
        r, sim = run_row(row, tr, remnant, seed, seeds=(1, 2, 3, 4, 5) if tuned and not quick else ())
        results.append((row.label, r))
        runs[row.label] = sim
    ablations: list[tuple[str, dict]] = []
    if not quick:
        for row in ablation_rows():
            try:
                r, _ = run_row(row, tr, remnant, seed)
            except Exception as exc:  # noqa: BLE001 - e.g. an infeasible margin: reported
                r = {"error": str(exc)}
            ablations.append((row.label, r))
    levels = (0.3, 0.5, 0.7) if quick else (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
    curves = {}
    sweeps = [("tuned, nominal driver", preset("nominal_tuned"), DriverParams()),
              ("tuned, integral driver", preset("integral_tuned"), DriverParams(K_i=0.5)),
              ("paper recipe, nominal driver", DesignSpec(), DriverParams())]
    if not quick:
        try:
            sweeps.append(("tuned identified, integral driver", preset("integral_identified"), DriverParams(K_i=0.5)))
        except Exception:  # noqa: BLE001
            pass
    for name, spec, dp in sweeps:
        curves[name] = sweep(spec, dp, tr, levels, remnant, seed)
    table = markdown_table(results)
    abl_table = markdown_table(ablations) if ablations else ""
    out = {"ablations": [{"label": lbl, **r} for lbl, r in ablations], "ablation_table_markdown": abl_table,"track": str(track), "speed": 18.0, "dt": 0.01, "remnant_rms": remnant, "seed": seed,
           "deadband_Nm": 0.05, "rows": [{"label": lbl, **r} for lbl, r in results], "tradeoff": curves,
           "table_markdown": table, "wall_s": time.perf_counter() - t0}
    Path(json_path).parent.mkdir(parents=True, exist_ok=True)
    Path(json_path).write_text(json.dumps(json_safe(out), indent=2) + "\n")
    if readme_table:
        Path(readme_table).write_text(table + "\n\n" + abl_table + "\n")
    if plots:
        make_plots(Path(plots), runs, curves, results)
    return out



def make_plots(outdir: Path, runs: dict, curves: dict, results) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    # Fig. 9: torques
    pick = [k for k in runs if k.startswith("shared")]
    fig, axes = plt.subplots(len(pick), 1, figsize=(10, 2.4 * len(pick)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, k in zip(axes, pick):
        r = runs[k]
        ax.plot(r["t"], r["driver_torque"], lw=0.8, label="driver torque $\\Gamma_d$")
        ax.plot(r["t"], r["assist_torque"], lw=0.8, label="assistance torque $\\Gamma_a$")
        ax.set_ylabel("N m")
        ax.set_title(k, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(outdir / "assistance_fig9_torques.png", dpi=110)
    plt.close(fig)
    # Fig. 10: lateral error
    fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    for ax, drv in zip(axes, ("nominal", "integral")):
        for k, r in runs.items():
            if k.endswith(f"({drv})") and ("alone" in k or k.startswith("shared")):
                ax.plot(r["t"], r["lateral_offset_cg"], lw=0.8, label=k)
        ax.set_ylabel("$y_{CG}$ [m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(outdir / "assistance_fig10_lateral_error.png", dpi=110)
    plt.close(fig)
    # trade-off chart
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    ys = (("lateral_error_mean_m", "mean |y_CG| [m]"), ("T_cont", "T_cont (raw)"), ("P_c", "P_c"))
    alone = {lbl: r for lbl, r in results if lbl.startswith("driver alone")}
    for ax, (key, name) in zip(axes, ys):
        for cname, pts in curves.items():
            ok = [p for p in pts if "error" not in p]
            ax.plot([p["P_m"] for p in ok], [p[key] for p in ok], "o-", ms=3, label=cname)
            for p in ok:
                ax.annotate(f"{p['level']:.1f}", (p["P_m"], p[key]), fontsize=6)
        for lbl, r in alone.items():
            if key in r and r[key] is not None and math.isfinite(r[key]):
                ax.plot([0.0], [r[key]], "ks" if "nominal" in lbl else "k^", label=lbl)
        ax.plot([PAPER_TABLE2["P_m"]], [PAPER_TABLE2[key]], "r*", ms=12, label="paper, Table 2")
        ax.set_xlabel("P_m")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Trade-off over the sharing level alpha_ant = alpha_comp (labels), LIVIC 18 m/s, remnant 0.2 N m")
    fig.tight_layout()
    fig.savefig(outdir / "assistance_tradeoff.png", dpi=110)
    plt.close(fig)


__all__ = ["run_compare", "default_rows", "markdown_table", "sweep", "preset", "PAPER_TABLE2"]


# ----------------------------------------------------------------------------- matrix mode

def matrix_laws(schedules_dir: str | Path | None = None) -> dict:
    """The laws of the matrix comparison: ``(driver, speed) -> (law, Mm_i, min damping)`` factories.

    ``shared_tuned`` (the hand-tuned 18 m/s preset, re-designed at each speed) and ``tuned``
    (the shipped schedule of ``ecopilot tune``, or the ones in ``schedules_dir``)."""
    from ..tuning.core import preset_law_factory, schedule_law_factory
    from .schedule import SHIPPED, load_tuned_schedule

    d = Path(schedules_dir) if schedules_dir else SHIPPED
    schedules = {drv: load_tuned_schedule(d / f"tuned_{drv}.json") for drv in ("nominal", "integral")
                 if (d / f"tuned_{drv}.json").exists()}
    laws = {"shared_tuned": preset_law_factory()}
    if schedules:
        laws["tuned"] = schedule_law_factory(schedules)
    return laws


def run_matrix_compare(spec_path: str | Path, json_path: str | Path, plots: str | Path | None = None,
                       table_path: str | Path | None = None, schedules_dir: str | Path | None = None,
                       echo=print) -> dict:
    """``ecopilot compare --matrix SPEC.toml``: every cell of a tuning spec's scenario matrix (its rig
    cap, slew, remnant and report seeds), the driver alone against each law of :func:`matrix_laws`;
    a table (JSON + markdown, the paper's Table 2 quoted as the first row) and heat-maps of the
    improvement of max and mean |y_CG| (``1 - law / alone``), T_cont and P_m per cell."""
    from ..tuning.core import TuneSpec, verify_matrix, table

    spec = TuneSpec.from_toml(spec_path)
    t0 = time.perf_counter()
    rows = verify_matrix(spec, matrix_laws(schedules_dir), echo=echo)
    out = {"kind": "ecopilot.assistance.matrix_compare", "version": 1, "spec": spec.as_dict(),
           "paper_table2_quoted": {"track": "LS2N test track (paper)", "speed": 18.0, **PAPER_TABLE2},
           "cells": rows, "wall_s": time.perf_counter() - t0}
    p = PAPER_TABLE2
    md = ("| quoted: paper, Table 2 (LS2N track, 18 m/s) | max 1.39 / mean 0.22 / T_cont 0.11 / P_m 0.22 / "
          f"P_c 0.57 / Mm_i {p['input_modulus_margin']:.3f} |\n|---|---|\n\n") + table(out)
    out["table_markdown"] = md
    Path(json_path).parent.mkdir(parents=True, exist_ok=True)
    Path(json_path).write_text(json.dumps(json_safe(out), indent=1) + "\n")
    if table_path:
        Path(table_path).write_text(md)
    if plots:
        out["figures"] = matrix_heatmaps(out, Path(plots))
    return out


def matrix_heatmaps(result: dict, outdir: Path) -> list[str]:
    """One figure per driver: rows = law x quantity, a heat-map over track (rows) x speed (columns)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    cells = result["cells"]
    laws = list(cells[0]["laws"])
    qty = [("max_improvement", "max|y_CG| improvement", "RdYlGn", (-0.5, 0.5)),
           ("mean_improvement", "mean|y_CG| improvement", "RdYlGn", (-0.5, 0.5)),
           ("T_cont", "T_cont (goal <= 0.11)", "RdYlGn_r", (0.0, 0.22)),
           ("P_m", "P_m (goal 0.15..0.35)", "viridis", (0.0, 0.5))]
    files = []
    for drv in sorted({c["driver"] for c in cells}):
        sub = [c for c in cells if c["driver"] == drv]
        tracks = list(dict.fromkeys(c["track"] for c in sub))
        speeds = sorted({c["speed"] for c in sub})
        fig, axes = plt.subplots(len(laws), len(qty), figsize=(4.2 * len(qty), 2.2 * len(laws) + 0.6), squeeze=False)
        for i, law in enumerate(laws):
            for j, (key, title, cmap, (lo, hi)) in enumerate(qty):
                M = np.full((len(tracks), len(speeds)), np.nan)
                for c in sub:
                    M[tracks.index(c["track"]), speeds.index(c["speed"])] = c["laws"][law][key]
                ax = axes[i, j]
                im = ax.imshow(M, cmap=cmap, vmin=lo, vmax=hi, aspect="auto")
                for (a, b), val in np.ndenumerate(M):
                    c = next(x for x in sub if x["track"] == tracks[a] and x["speed"] == speeds[b])
                    mark = "" if c["laws"][law]["meets_goal"] else "*"
                    ax.text(b, a, f"{val:.2f}{mark}", ha="center", va="center", fontsize=7)
                ax.set_xticks(range(len(speeds)), [f"{v:g}" + ("h" if v in result["spec"]["matrix"]["heldout_speeds"]
                                                                else "") for v in speeds], fontsize=7)
                ax.set_yticks(range(len(tracks)), tracks, fontsize=7)
                ax.set_title(f"{law}: {title}", fontsize=8)
                fig.colorbar(im, ax=ax, fraction=0.04)
        m = result["spec"]["matrix"]
        fig.suptitle(f"{drv} driver, cap {m['torque_cap']:g} N m, slew {m['torque_slew']:g} N m/s, remnant "
                     f"{m['remnant']:g} N m; speeds m/s (h = held out), * = goal not met", fontsize=9)
        fig.tight_layout()
        f = outdir / f"matrix_{drv}.png"
        fig.savefig(f, dpi=100)
        plt.close(fig)
        files.append(str(f))
    return files
