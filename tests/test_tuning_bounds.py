"""The per-cell bounds of the tuning room (services/tuning/bounds.py) and the refresh path of
``ecopilot tune --report R --refresh`` that adds them to a result without searching again."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.tuning.bounds import front_bounds, pm_ceiling, steady_gains, steady_ycg_per_assist


# ----------------------------------------------------------------------------- P_m ceiling at the cap

def test_pm_ceiling_analytic_toy_cases():
    # one sample of 5 N m and one of 1 N m, cap 3: the assistance takes 3 and 1, the driver 2 and 0
    assert pm_ceiling([5.0, -1.0], 3.0) == pytest.approx((9 + 1) / 4)
    # a square wave of amplitude A > cap: P_m = cap^2 / (A - cap)^2 whatever its length or sign pattern
    for A in (4.0, 6.0, 12.0):
        g = A * np.sign(np.sin(np.linspace(0.1, 20.0, 999)))
        assert pm_ceiling(g, 3.0) == pytest.approx(9.0 / (A - 3.0) ** 2)
    # a sine of amplitude A = 2 cap: closed form of sum min(c,|g|)^2 / sum (|g|-c)^2 over a period
    c, A = 1.0, 2.0
    t = np.linspace(0.0, 2 * np.pi, 200001)[:-1]
    g = A * np.sin(t)
    # |sin| > 1/2 on (pi/6, 5pi/6): integrate over a half period [0, pi]
    a = np.pi / 6
    num = (A ** 2 * (a - np.sin(2 * a) / 2) + c ** 2 * (np.pi - 2 * a))            # int_0^pi min(c,|g|)^2
    den = (A ** 2 * ((np.pi - 2 * a) / 2 + np.sin(2 * a) / 2) - 4 * A * c * np.cos(a) + c ** 2 * (np.pi - 2 * a))
    assert pm_ceiling(g, c) == pytest.approx(num / den, rel=1e-4)
    # the cap covers every sample: the driver would apply nothing
    assert pm_ceiling([0.5, -2.9, 0.0], 3.0) == math.inf
    assert math.isnan(pm_ceiling([], 3.0))
    # a larger cap never lowers the ceiling
    rng = np.random.default_rng(0)
    g = 4.0 * rng.standard_normal(500)
    vals = [pm_ceiling(g, c) for c in (0.5, 1.0, 3.0, 6.0)]
    assert vals == sorted(vals)


def test_pm_ceiling_rejects_bad_input():
    with pytest.raises(ValueError, match="cap must be finite and > 0 N m, got 0"):
        pm_ceiling([1.0], 0)
    with pytest.raises(ValueError, match="non-finite"):
        pm_ceiling([1.0, math.nan], 3.0)


# ----------------------------------------------------------------------------- steady offset per N m

def test_steady_offset_matches_the_analytic_figure_and_the_reference():
    """Straight road, constant Gamma_a: the vehicle states settle to 0 but y_L; the total torque must
    balance the aligning torque (0), so Gamma_d = -Gamma_a; the nominal driver's steady torque law
    then needs delta_sw = -2 Gamma_a / (K_r v + K_t), i.e. theta_near = 2 v Gamma_a / (K_c (K_r v + K_t))
    and y_CG = y_L = l_s theta_near. At 18 m/s: 0.08 rad and 0.40 m per N m (REFERENCE section 4)."""
    from services.driver.params import NOMINAL
    from services.vehicle.params import LS2N

    for v in (12.0, 18.0, 24.0, 30.0):
        g = steady_gains("nominal", v)
        analytic = 2 * LS2N.l_s * v / (NOMINAL.K_c * (NOMINAL.K_r * v + NOMINAL.K_t))
        assert g["y_CG_per_Nm"] == pytest.approx(analytic, rel=1e-9)
        assert g["y_L_per_Nm"] == pytest.approx(analytic, rel=1e-9)
        assert g["driver_torque_per_Nm"] == pytest.approx(-1.0, abs=1e-9)
    g18 = steady_gains("nominal", 18.0)
    assert g18["y_CG_per_Nm"] == pytest.approx(0.40, abs=1e-9)
    assert g18["theta_near_per_Nm"] == pytest.approx(0.08, abs=1e-9)
    # REFERENCE section 1: y_CG = 0.209 m on rho = 0.01 1/m with no assistance (section 4: 20.9 rho)
    assert 0.01 * g18["y_CG_per_curvature"] == pytest.approx(0.209, abs=5e-4)


def test_integral_driver_has_no_steady_offset_per_assistance():
    for v in (12.0, 18.0, 30.0):
        g = steady_gains("integral", v)
        assert abs(g["y_CG_per_Nm"]) < 1e-9 and abs(steady_ycg_per_assist("integral", v)) < 1e-9
        assert g["driver_torque_per_Nm"] == pytest.approx(-1.0, abs=1e-9)   # it too lowers its torque one for one
    # REFERENCE section 4: the integral driver's steady offset on a bend is -7.8 rho
    assert steady_gains("integral", 18.0)["y_CG_per_curvature"] == pytest.approx(-7.8, abs=0.05)
    with pytest.raises(ValueError, match="unknown driver 'human'"):
        steady_gains("human", 18.0)
    with pytest.raises(ValueError, match="speed must be finite and > 0 m/s, got -1"):
        steady_gains("nominal", -1)


def test_front_bounds_counts_the_trade_off():
    goal = {"P_m_min": 0.15, "mean_ratio_le": 1.0, "max_ratio_lt": 1.0}
    front = [{"P_m": 0.05, "mean_ratio": 0.95, "max_ratio": 0.9}, {"P_m": 0.08, "mean_ratio": 0.99, "max_ratio": 0.95},
             {"P_m": 0.20, "mean_ratio": 1.30, "max_ratio": 0.9}, {"P_m": 0.30, "mean_ratio": 1.6, "max_ratio": 1.1},
             {"P_m": 0.12, "mean_ratio": 0.9, "max_ratio": 1.0}]
    b = front_bounds(front, goal)
    assert b == {"trials": 5, "lane_ok": 2, "P_m_best_lane_ok": 0.08, "P_m_ok": 2, "mean_ratio_best_P_m_ok": 1.30,
                 "P_m_max": 0.30}
    assert front_bounds([], goal)["P_m_best_lane_ok"] is None


def test_docstrings_of_the_bounds_are_numpydoc():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("_docs", Path(__file__).with_name("test_docstrings.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    found = list(mod.public_api("services.tuning.bounds"))
    assert {n for n, _ in found} >= {"services.tuning.bounds.pm_ceiling", "services.tuning.bounds.steady_ycg_per_assist"}
    bad = [p for name, obj in found for p in mod.problems(obj, name)]
    assert not bad, "\n".join(bad)


# ----------------------------------------------------------------------------- in the tuner's report

TINY = {
    "matrix": {"search_tracks": ["circuit"], "heldout_tracks": [], "speeds": [18.0], "heldout_speeds": [20.0],
               "drivers": ["nominal"], "seeds": [1], "report_seeds": [1, 2]},
    "search": {"trials": 1, "batch": 1, "jobs": 1, "starts": 2},
}


def test_refresh_reverifies_a_result_and_adds_the_bounds(tmp_path, capsys):
    """A tiny tune, its bounds stripped (a result written before they existed); ``--report --refresh``
    re-verifies it without searching: same cell figures (change 0), the ceiling from the driver-alone
    torque of every report seed, the table column."""
    from services.cli import main
    from services.tuning.core import Matrix, alone, run_tune, TuneSpec

    spec = TuneSpec.from_mapping(TINY)
    out = tmp_path / "r.json"
    res = run_tune(spec, out, storage=tmp_path / "st", before=False, echo=lambda s: None)
    c18 = res["cells"][0]
    m = Matrix(**{**spec.as_dict()["matrix"]})
    per_seed = [pm_ceiling(np.abs(_alone_torque(s, m)), m.torque_cap) for s in (1, 2)]
    assert c18["bounds"]["P_m_ceiling_per_seed"] == pytest.approx(per_seed, rel=1e-9)
    assert c18["bounds"]["P_m_ceiling"] == pytest.approx(min(per_seed))
    assert c18["bounds"]["steady_ycg_per_Nm"] == pytest.approx(0.40, abs=1e-9)
    assert res["nodes"]["nominal@18"]["bounds"]["trials"] == 1
    old = json.loads(out.read_text())
    for c in old["cells"]:
        c.pop("bounds")
    for n in old["nodes"].values():
        n.pop("bounds")
    out.write_text(json.dumps(old))
    assert main(["tune", "--report", str(out)]) == 0
    assert "| n/a |" in capsys.readouterr().out
    new = tmp_path / "new.json"
    table_md = tmp_path / "t.md"
    assert main(["tune", "--report", str(out), "--refresh", "--json", str(new), "--table", str(table_md)]) == 0
    r = json.loads(new.read_text())
    assert r["refresh"]["max_abs_change"] == 0.0 and r["refresh"]["command"].startswith("ecopilot tune --report")
    assert r["nodes"] == {k: {**n, "bounds": r["nodes"][k]["bounds"]} for k, n in old["nodes"].items()}
    assert r["cells"][0]["bounds"]["P_m_ceiling"] == pytest.approx(min(per_seed))
    head = table_md.read_text().splitlines()[0]
    assert "| P_m ceiling at cap |" in head
    assert f"| {min(per_seed):.3f} |" in table_md.read_text()
    assert "steady y_CG per N m of steady assistance 0.400" in table_md.read_text()
    capsys.readouterr()
    # errors are one line naming what is wrong
    assert main(["tune", "--refresh"]) == 2
    assert "--refresh: give --report" in capsys.readouterr().err
    assert main(["tune", "--report", str(out), "--refresh"]) == 2
    assert "--refresh: give --json OUT" in capsys.readouterr().err
    (tmp_path / "x.json").write_text('{"kind": "other"}')
    assert main(["tune", "--report", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "is not a tuning result" in err and "Traceback" not in err


def _alone_torque(seed, m):
    from services.simulation import Scenario, simulate
    from services.laws import NoAssist
    from services.tuning.core import _track, driver_params

    sc = Scenario(track=_track("circuit"), speed=18.0, dt=m.dt, driver=driver_params("nominal"), assist=NoAssist(),
                  remnant_rms=m.remnant, seed=seed, torque_cap=m.torque_cap, torque_slew=m.torque_slew)
    return np.asarray(simulate(sc)["driver_torque"], float)


# ----------------------------------------------------------------------------- per speed band (README block)

def _cell(driver, track, speed, ceiling, pm, binding, gain=0.4):
    return {"driver": driver, "track": track, "speed": speed, "heldout": False,
            "bounds": {"P_m_ceiling": ceiling, "P_m_ceiling_per_seed": [ceiling], "cap_binds": ceiling < 0.15,
                       "steady_ycg_per_Nm": gain},
            "laws": {"tuned": {"P_m": pm, "binding": binding, "meets_goal": not binding}}}


def test_bands_group_speeds_by_what_binds():
    from services.tuning.report import bands, bounds_markdown, speed_rows

    cells = [_cell("nominal", t, v, c, pm, b) for t in ("a", "b") for v, c, pm, b in
             ((12.0, 2.0, 0.10, ["P_m_low"]), (18.0, 0.4, 0.05, ["P_m_low"]), (24.0, 0.12 if t == "a" else 0.2, 0.06,
              ["P_m_low"]), (30.0, 0.05, 0.04, ["P_m_low", "Mm_i"]))]
    result = {"spec": {"goal": {"P_m_min": 0.15}, "matrix": {"torque_cap": 3.0}}, "cells": cells,
              "nodes": {"nominal@12": {"bounds": {"trials": 4, "lane_ok": 1, "P_m_best_lane_ok": 0.1, "P_m_ok": 2,
                                                  "mean_ratio_best_P_m_ok": 1.2, "P_m_max": 0.3}}}}
    rows = speed_rows(result)
    assert [r["speed"] for r in rows] == [12.0, 18.0, 24.0, 30.0]
    assert rows[2]["cap_binds"] == 1 and rows[3]["binding"] == {"P_m_low": 2, "Mm_i": 2}
    bd = bands(rows)
    assert [(b["kind"], b["speeds"]) for b in bd] == [("design", [12.0, 18.0]), ("mixed", [24.0]), ("cap", [30.0])]
    text = bounds_markdown(result)
    assert "- nominal driver, 30 m/s: **the cap binds**. P_m ceiling at the cap 0.050 < P_m_min 0.15 in all 2 cells" in text
    assert "(0.80 of the ceiling)" in text
    assert "- nominal driver, 12-18 m/s: **the cap does not bind**" in text
    assert "the best P_m of the 1 of 4 trials keeping the lane is 0.100" in text
    assert "**the cap binds in some cells**" in text


def test_committed_result_carries_the_bounds_and_the_cap_binds_where_its_ceiling_says():
    """docs/results/tuning/result.json, refreshed: every cell has its ceiling per report seed; cap_binds
    agrees with the ceiling; no law got above its cell's ceiling (the assumption, checked on the data); the steady offset is the
    model's; the README block renders from it."""
    from services.results.render import render_block
    from services.tuning.core import REPO

    r = json.loads((REPO / "docs" / "results" / "tuning" / "result.json").read_text())
    assert r["refresh"]["command"].startswith("ecopilot tune --report docs/results/tuning/result.json --refresh")
    p_min = r["spec"]["goal"]["P_m_min"]
    for c in r["cells"]:
        b = c["bounds"]
        assert len(b["P_m_ceiling_per_seed"]) == len(r["spec"]["matrix"]["report_seeds"])
        assert b["P_m_ceiling"] == min(b["P_m_ceiling_per_seed"])
        assert b["cap_binds"] == (b["P_m_ceiling"] < p_min)
        assert b["steady_ycg_per_Nm"] == pytest.approx(steady_ycg_per_assist(c["driver"], c["speed"]), abs=1e-12)
        for x in c["laws"].values():
            assert x["P_m"] <= b["P_m_ceiling"], c
    assert "**the cap binds**" in render_block("tuning_bounds", REPO)
