"""``ecopilot tune`` (services/tuning) and the ``tuned`` law with its shipped schedules."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.errors import InputError
from services.tuning.core import (
    Goal, Matrix, TuneSpec, binding, matrix_cells, run_cell, run_tune, table, violations,
)

TINY = {
    "matrix": {"search_tracks": ["circuit"], "heldout_tracks": [], "speeds": [18.0], "heldout_speeds": [20.0],
               "drivers": ["nominal"], "seeds": [1], "report_seeds": [1]},
    "search": {"trials": 2, "batch": 1, "jobs": 1, "starts": 2},
}


def test_spec_errors_name_the_key_and_value(tmp_path):
    with pytest.raises(InputError, match="unknown key 'speed' in \\[matrix\\]"):
        TuneSpec.from_mapping({"matrix": {"speed": [18]}})
    with pytest.raises(InputError, match="unknown table \\[serach\\]"):
        TuneSpec.from_mapping({"serach": {}})
    with pytest.raises(InputError, match="trials: bad value 'many'"):
        TuneSpec.from_mapping({"search": {"trials": "many"}})
    with pytest.raises(InputError, match="overlap the searched speeds"):
        TuneSpec.from_mapping({"matrix": {"speeds": [18.0], "heldout_speeds": [18.0]}})
    with pytest.raises(InputError, match="zeta_min lower bound 0.2 is below"):
        TuneSpec.from_mapping({"space": {"zeta_min": [0.2, 0.4]}})
    with pytest.raises(InputError, match="unknown driver 'human'"):
        TuneSpec.from_mapping({"matrix": {"drivers": ["human"]}})
    with pytest.raises(InputError, match=r"\[space\] c_int = \[-1.0, 10.0\]: the weight of the integral action must be >= 0"):
        TuneSpec.from_mapping({"space": {"c_int": [-1.0, 10.0]}})
    with pytest.raises(InputError, match=r"\[space\] c_int = \[10.0, 1.0\] is not a valid range"):
        TuneSpec.from_mapping({"space": {"c_int": [10.0, 1.0]}})
    with pytest.raises(InputError, match=r"\[space\] c_int: bad value 'lots'"):
        TuneSpec.from_mapping({"space": {"c_int": "lots"}})
    p = tmp_path / "s.toml"
    p.write_text('[goal]\nT_cont = 0.1\n')
    with pytest.raises(InputError, match="unknown key 'T_cont' in \\[goal\\]"):
        TuneSpec.from_toml(p)


def test_violations_are_zero_inside_the_goal_and_name_the_binding_constraint():
    ref = {"lateral_error_max_m": 2.0, "lateral_error_mean_m": 0.2}
    ok = {"lateral_error_max_m": 1.8, "lateral_error_mean_m": 0.19, "P_m": 0.2, "T_cont": 0.08, "P_c": 0.8}
    v = violations(ok, ref, Goal(), mm=0.5, zeta=0.35)
    assert all(x == 0 for x in v.values())
    bad = {**ok, "lateral_error_mean_m": 0.24, "P_m": 0.05}
    v = violations(bad, ref, Goal(), mm=0.5, zeta=0.35)
    assert v["mean"] == pytest.approx(2.0) and v["P_m_low"] == pytest.approx(2.0)
    assert binding(v) == ["mean", "P_m_low"] or binding(v) == ["P_m_low", "mean"]
    # max must be strictly below the driver alone; the margin and damping are constraints too
    assert violations({**ok, "lateral_error_max_m": 2.0}, ref, Goal(), 0.5, 0.35)["max"] > 0
    assert set(binding(violations(ok, ref, Goal(), mm=0.4, zeta=0.2))) == {"Mm_i", "damping"}


def test_matrix_marks_heldout_cells():
    spec = TuneSpec()
    cells = matrix_cells(spec)
    assert len(cells) == 2 * 3 * 7
    held = [c for c in cells if c["heldout"]]
    assert all(c["track"] == "scaner" or c["speed"] in (15.0, 21.0, 27.0) for c in held)
    assert not any(c["track"] in ("livic", "circuit") and c["speed"] in (12.0, 18.0, 24.0, 30.0) for c in held)


def test_tiny_tune_runs_resumes_and_writes_a_verified_schedule(tmp_path):
    from services.assistance.schedule import load_tuned_schedule

    spec = TuneSpec.from_mapping(TINY)
    out, store = tmp_path / "r.json", tmp_path / "studies"
    lines: list[str] = []
    res = run_tune(spec, out, storage=store, before=False, echo=lines.append)
    assert any("2/2 trials" in s and "ETA" in s for s in lines)
    node = res["nodes"]["nominal@18"]
    assert len(node["front"]) == 2 and node["result"]["K"] is not None
    sch = load_tuned_schedule(tmp_path / "tuned_nominal.json")
    assert np.allclose(sch.K[0], node["result"]["K"])
    # every cell (the held-out speed too) re-verified on the design plant and simulated at the cap
    assert [c["speed"] for c in res["cells"]] == [18.0, 20.0]
    assert res["cells"][1]["heldout"] is True
    for chk in res["schedule_checks"]["nominal"]:
        assert chk["stable"] and chk["input_modulus_margin"] >= 0.5 - 1e-3
    assert "| nominal | circuit | 20 | yes |" in table(json.loads(out.read_text()))
    # resumption: the same storage keeps the two trials; one more trial runs only one
    lines.clear()
    spec3 = TuneSpec.from_mapping({**TINY, "search": {**TINY["search"], "trials": 3}})
    run_tune(spec3, out, storage=store, before=False, echo=lines.append)
    assert any("resuming, 2/3 trials" in s for s in lines)
    assert any("3/3 trials" in s and "+1" in s for s in lines)
    assert len(json.loads(out.read_text())["nodes"]["nominal@18"]["front"]) == 3
    # a changed search space (here: the integral action's weight) does not resume those trials
    lines.clear()
    spec4 = TuneSpec.from_mapping({**TINY, "search": {**TINY["search"], "trials": 3}, "space": {"c_int": [1.0, 2.0]}})
    run_tune(spec4, out, storage=store, before=False, echo=lines.append)
    assert not any("resuming" in s for s in lines) and any("3/3 trials" in s and "+1" in s for s in lines)


def test_tune_cli_errors_are_one_line(tmp_path, capsys):
    from services.cli import main

    p = tmp_path / "s.toml"
    p.write_text('[matrix]\ntracks = ["livic"]\n')
    assert main(["tune", str(p), "--json", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'tracks' in [matrix]" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- shipped schedules

@pytest.mark.parametrize("driver", ["nominal", "integral"])
def test_shipped_schedule_reverified_at_every_matrix_speed(driver):
    from services.assistance.schedule import shipped_schedule
    from services.tuning.core import driver_params

    sch = shipped_schedule(driver_params(driver))
    assert sch.driver.integral == (driver == "integral")
    spec = TuneSpec.from_mapping(sch.source["spec"])
    for v in sorted(spec.matrix.speeds + spec.matrix.heldout_speeds):
        chk = sch.check(v)
        assert chk["stable"], v
        assert chk["input_modulus_margin"] >= spec.goal.mm_min - 2e-3, (v, chk)
        assert chk["min_damping_ratio"] >= spec.goal.zeta_floor - 1e-3, (v, chk)
    # at a node the interpolated gain is the node's gain; between nodes it lies between them
    assert np.allclose(sch.gains(sch.speeds[0]), sch.K[0])
    mid = 0.5 * (sch.speeds[0] + sch.speeds[1])
    assert np.allclose(sch.gains(mid), 0.5 * (sch.K[0] + sch.K[1]))
    assert np.allclose(sch.gains(1.0), sch.K[0]) and np.allclose(sch.gains(99.0), sch.K[-1])


def test_tuned_law_picks_the_schedule_by_driver_and_speed():
    from services.driver.params import INTEGRAL, NOMINAL
    from services.assistance.schedule import shipped_schedule
    from services.assistance.laws import make_law

    a = make_law("tuned", speed=21.0, driver=NOMINAL)
    b = make_law("tuned", speed=21.0, driver=INTEGRAL)
    assert a.name == b.name == "tuned"
    ka = shipped_schedule(NOMINAL).gains(21.0)
    assert ka.size == 7 and ka[6] < 0 and a.has_integral          # the designed integral action (nominal)
    assert np.allclose(np.append(a.K, a.k_I), ka)
    assert np.allclose(b.K, shipped_schedule(INTEGRAL).gains(21.0)) and not b.has_integral
    assert not np.allclose(a.K, b.K)


def test_integral_action_is_searched_for_the_nominal_driver_only():
    """The integral driver's own integrator makes y_L's DC gain from the assistance 0: c_int is not
    a search dimension for it (the result says so); for the nominal driver it is, and the tiny run's
    gain has the integral gain as its 7th entry."""
    from services.tuning.core import integral_designable, suggest, Space

    assert integral_designable("nominal") and not integral_designable("integral")

    class T:
        def suggest_float(self, name, lo, hi, log=False):
            self.log = getattr(self, "log", {})
            self.log[name] = log
            return lo

    t = T()
    sp = Space(c_int=(0.5, 300.0))
    assert suggest(t, sp, "nominal")["c_int"] == 0.5 and t.log["c_int"] is True
    t2 = T()
    assert suggest(t2, sp, "integral")["c_int"] == 0.0 and "c_int" not in t2.log


def test_tiny_tune_with_integral_action_writes_a_seven_gain_schedule(tmp_path):
    from services.assistance.schedule import load_tuned_schedule

    spec = TuneSpec.from_mapping({**TINY, "space": {"c_int": [5.0, 50.0]}})
    res = run_tune(spec, tmp_path / "r.json", storage=tmp_path / "st", before=False, echo=lambda s: None)
    sch = load_tuned_schedule(tmp_path / "tuned_nominal.json")
    assert sch.K.shape == (1, 7) and sch.K[0, 6] < 0
    assert res["integral_action"]["nominal"].startswith("designed: c_int searched in [5, 50]")
    for chk in res["schedule_checks"]["nominal"]:
        assert chk["stable"] and chk["input_modulus_margin"] >= 0.5 - 1e-3 and chk["min_damping_ratio"] >= 0.3 - 1e-3
    assert "integral action, nominal: designed" in table(json.loads((tmp_path / "r.json").read_text()))


def _demo_cell(law):
    m = Matrix(torque_cap=3.0, torque_slew=60.0, remnant=0.2)
    return run_cell(law, "nominal", "circuit", 18.0, 1, m)


def test_issue_reproduced_preset_worse_than_driver_alone_on_the_circuit():
    """The issue's table, demo cell (circuit, 18 m/s, nominal driver, 3 N m cap, remnant 0.2):
    the hand-tuned preset makes mean and max |y_CG| worse than the driver alone."""
    from services.assistance.laws import make_law
    from services.driver.params import NOMINAL

    alone = _demo_cell(None)
    before = _demo_cell(make_law("shared_tuned", speed=18.0, driver=NOMINAL))
    assert before["lateral_error_mean_m"] > 1.2 * alone["lateral_error_mean_m"]
    assert before["lateral_error_max_m"] > alone["lateral_error_max_m"]


def test_tuned_law_on_the_demo_cell_lowers_max_and_mean():
    """Demo cell at the rig's cap: the shipped schedule (designed integral action, nominal driver)
    cuts max |y_CG| by more than 5 % and keeps mean |y_CG| no worse than the driver alone; it
    shares little (P_m about 0.05, below the goal's 0.15: README, tuning)."""
    from services.assistance.laws import make_law
    from services.driver.params import NOMINAL

    alone = _demo_cell(None)
    law = make_law("tuned", speed=18.0, driver=NOMINAL)
    assert law.has_integral
    after = _demo_cell(law)
    assert after["lateral_error_max_m"] < 0.95 * alone["lateral_error_max_m"]
    assert after["lateral_error_mean_m"] <= alone["lateral_error_mean_m"]
    assert 0.02 < after["P_m"] < 0.15 and after["assist_torque_peak_Nm"] <= 3.0 + 1e-9


def test_compare_matrix_mode_table_and_heatmaps(tmp_path):
    from services.cli import main

    spec = tmp_path / "m.toml"
    spec.write_text('[matrix]\nsearch_tracks = ["circuit"]\nheldout_tracks = []\nspeeds = [18.0]\n'
                    'heldout_speeds = [21.0]\ndrivers = ["nominal"]\nreport_seeds = [1]\n')
    out = tmp_path / "c.json"
    assert main(["compare", "--matrix", str(spec), "--json", str(out), "--plots", str(tmp_path),
                 "--table", str(tmp_path / "t.md")]) == 0
    res = json.loads(out.read_text())
    assert res["spec"]["matrix"]["torque_cap"] == 3.0
    assert [c["speed"] for c in res["cells"]] == [18.0, 21.0]
    assert set(res["cells"][0]["laws"]) == {"shared_tuned", "tuned"}
    assert res["paper_table2_quoted"]["lateral_error_max_m"] == 1.39
    assert "P_m_cap_estimate" in res["cells"][0]["alone"]
    assert (tmp_path / "matrix_nominal.png").stat().st_size > 10_000
    assert "quoted: paper, Table 2" in (tmp_path / "t.md").read_text()


@pytest.mark.shared
def test_issue_row_livic_18_at_the_rig_cap():
    """The issue's LIVIC row with the rig's 3 N m cap (nominal driver, remnant 0.2, seed 1, slew 100):
    shared_tuned max 1.278 m, P_m 0.131, mean worse than the driver alone."""
    from services.driver.params import NOMINAL
    from services.assistance.laws import make_law
    from services.tuning.core import track_path

    try:
        track_path("livic")
    except InputError as exc:
        pytest.skip(str(exc))
    m = Matrix(torque_cap=3.0, torque_slew=100.0, remnant=0.2)
    alone = run_cell(None, "nominal", "livic", 18.0, 1, m)
    before = run_cell(make_law("shared_tuned", speed=18.0, driver=NOMINAL), "nominal", "livic", 18.0, 1, m)
    assert before["lateral_error_max_m"] == pytest.approx(1.278, abs=5e-4)
    assert before["P_m"] == pytest.approx(0.131, abs=5e-4)
    assert before["lateral_error_mean_m"] > 1.2 * alone["lateral_error_mean_m"]


def test_committed_result_names_what_binds_in_every_cell_and_carries_the_integral_action():
    """docs/results/tuning/result.json (the committed run): a cell that misses the goal names the
    constraints that bind; the nominal schedule's designed integral action is in its gains."""
    from services.tuning.core import REPO

    r = json.loads((REPO / "docs" / "results" / "tuning" / "result.json").read_text())
    assert r["command"].startswith("ecopilot tune docs/results/tuning/spec.toml")
    assert r["spec"]["space"]["c_int"][1] > 0
    for c in r["cells"]:
        for x in c["laws"].values():
            assert x["meets_goal"] == (not x["binding"]), c
    assert r["integral_action"]["nominal"].startswith("designed")
    assert r["integral_action"]["integral"].startswith("not designable")
    for k, n in r["nodes"].items():
        assert len(n["result"]["K"]) == (7 if k.startswith("nominal") else 6), k
