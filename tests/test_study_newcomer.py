"""Issue 14 leftovers found by a newcomer in the study room: ``study design`` of a participant who is
not in the study, and the report's statistics on degenerate data (no scipy warning reaches the
user, "not testable (reason)", never "p 0")."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def _catalogue(tmp_path: Path) -> Path:
    """A catalogue with recordings of P01 and P02 (none identified)."""
    from services.study.catalog import connect

    db = tmp_path / "study.duckdb"
    con = connect(db)
    for i, p in enumerate(("P02", "P01", "P01")):
        con.execute("INSERT INTO recordings (path, sha256, status, participant, practice) VALUES (?, ?, 'ok', ?, true)",
                    [f"{p}/r{i}.mcap", f"sha{i}", p])
    con.close()
    return db


def test_design_of_a_participant_not_in_the_study_names_the_known_ones(tmp_path):
    db = _catalogue(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cp = subprocess.run([sys.executable, "-m", "services.cli", "study", "design", "--db", str(db), "--participant",
                         "P99"], capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert cp.returncode == 2 and "Traceback" not in cp.stderr, cp.stderr
    assert "--participant P99: not in the study" in cp.stderr and "known: P01, P02" in cp.stderr, cp.stderr
    assert "accepted" not in cp.stderr   # not the message of a participant without identification
    # a participant of the study without an accepted identification keeps that message
    cp = subprocess.run([sys.executable, "-m", "services.cli", "study", "design", "--db", str(db), "--participant",
                         "P01"], capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert cp.returncode == 2 and "P01: no accepted identification" in cp.stderr, cp.stderr


def _rows(values: dict[str, list[float]], ind: str = "T_res") -> list[dict]:
    """Rows of condition trials: ``values[condition][participant index]``."""
    rows = []
    for c, vs in values.items():
        for i, v in enumerate(vs):
            rows.append({"participant": f"P{i:02d}", "condition": c, "sharing": float(c[1:]) / 100, "practice": False,
                         "assistance": True, "indicators": {ind: v}})
    return rows


def test_degenerate_within_subject_data_are_not_testable_and_warn_nobody():
    from services.study.analysis import condition_summary

    # a sharing indicator that is 0 in every trial (T_res with an assistance that always helps): the
    # Friedman statistic is 0/0 (scipy: RuntimeWarning, NaN), every paired difference is 0
    tied = _rows({"s25": [0.0] * 4, "s50": [0.0] * 4, "s75": [0.0] * 4})
    with warnings.catch_warnings():
        warnings.simplefilter("error")     # any warning fails the test
        s = condition_summary(tied, indicators=("T_res",))
    r = s["indicators"]["T_res"]
    assert "friedman" not in r and "equal across the conditions" in r["not_testable"]["friedman"]
    assert [p["not_testable"] for p in r["not_testable"]["pairwise"]] == ["every paired difference is 0"] * 2
    # a constant paired difference (the bootstrap's degenerate case) is reported, quietly
    shifted = _rows({"s25": [0.1, 0.2, 0.3, 0.4], "s50": [0.2, 0.3, 0.4, 0.5], "s75": [0.3, 0.5, 0.2, 0.9]})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = condition_summary(shifted, indicators=("T_res",))
    pr = s["indicators"]["T_res"]["pairwise"][0]
    assert pr["mean_diff"] == pytest.approx(0.1) and pr["ci95_mean_diff"] == pytest.approx([0.1, 0.1])
    assert s["indicators"]["T_res"]["friedman"]["n"] == 4


def test_spearman_of_four_participants_is_exact_and_never_printed_as_p_0():
    from services.study.analysis import format_p, spearman

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = spearman([2.5, 3.0, 3.4, 4.1], [0.1, 0.2, 0.5, 0.9])
        const = spearman([2.5, 3.0, 3.4, 4.1], [0.3] * 4)
    # rho 1 with n = 4: 2 of the 24 pairings are as extreme (rho = +-1), p = 1/12 (scipy's t
    # approximation says 0: what the report printed as "p 0")
    assert r["spearman"] == pytest.approx(1.0) and r["p"] == pytest.approx(2 / 24) and "exact" in r["p_method"]
    assert format_p(r["p"]) == "p 0.083"
    assert "equal" in const["not_testable"] and const["spearman"] is None
    for p in (0.0, 1e-300, 4.1e-9, 9.99e-4):
        assert format_p(p) == "p < 1e-3"
    assert format_p(float("nan")) == "p n/a" and format_p(0.19) == "p 0.19"
    # a larger study keeps the t approximation (no n! enumeration)
    x = np.arange(12.0)
    assert spearman(x, x ** 2)["p_method"] == "t approximation"


def test_report_ranking_of_degenerate_models_is_not_testable():
    from services.study.report import ranking

    manifest = {"participants": {f"P0{i}": {"K_a": 2.0 + i} for i in range(1, 5)}, "varied_parameter": "K_a"}
    table = [{"participant": f"P0{i}", "models": 1, "dc_gain": {"lateral_offset": 0.1 * i},
              "dominant_pole_real": -0.5} for i in range(1, 5)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rk = ranking([], manifest, table)
    assert rk["dc_gain_lateral_offset"]["p"] == pytest.approx(1 / 12)
    assert "dominant_pole_real" not in rk and "equal" in rk["not_testable"]["dominant_pole_real"]


def test_a_recorders_state_file_is_not_indexed(tmp_path):
    """A recorder writing a trial keeps ``.<name>.trial.json`` beside it (services/recorder/parts.py):
    an index run meanwhile does not list it as a bad file."""
    from services.study.catalog import connect, index

    (tmp_path / "rec" / "P01").mkdir(parents=True)
    (tmp_path / "rec" / "P01" / ".recorder-P01.trial.json").write_text("{}")
    (tmp_path / "rec" / "P01" / "notes.txt").write_text("operator notes")
    db = tmp_path / "study.duckdb"
    index(tmp_path / "rec", db)
    con = connect(db)
    paths = [r[0] for r in con.execute("SELECT path FROM recordings").fetchall()]
    con.close()
    assert [Path(p).name for p in paths] == ["notes.txt"], paths
