"""A trial recorded in two parts (recorder restarted mid-trial): ``study identify`` and
``ecopilot identify FILE FILE`` fit the parts jointly, as the segments of one dataset."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

#: one 90 s practice trial (then a 10 s trial, not used)
PLAN = """
[plan]
name = "split"
counterbalance = "none"
trial_duration = 10.0
[practice]
trials = 1
condition = "manual"
duration = 90.0
[[condition]]
name = "manual"
assistance = false
"""


@pytest.fixture(scope="module")
def split_trial(tmp_path_factory):
    """P01's 90 s trial written as a session writes it, cut by ``rec trim`` into part 1 (0..45 s:
    START_TRIAL, no STOP) and part 2 (47 s..end: no START, STOP_TRIAL), 2 s lost between them (the
    recorder's restart), in a study folder of their own; indexed."""
    from services.recorder.tools import trim
    from services.study.catalog import index
    from services.study.virtual import simulate_study

    base = tmp_path_factory.mktemp("parts")
    (base / "plan.toml").write_text(PLAN)
    simulate_study(base / "plan.toml", 1, base / "src", practice_duration=90.0)
    src = next((base / "src").rglob("*_t01.mcap"))
    study = base / "study"
    (study / "P01").mkdir(parents=True)
    p1, p2 = study / "P01" / src.name, study / "P01" / (src.stem + "_part2.mcap")
    trim(src, p1, end_s=45.0)
    trim(src, p2, start_s=47.0)
    db = base / "study.duckdb"
    index(study, db)
    return db, study, src, p1, p2


def test_the_parts_share_a_trial_and_each_has_its_window(split_trial):
    from services.study.catalog import connect

    db, _study, _src, p1, p2 = split_trial
    con = connect(db)
    rows = con.execute("SELECT path, part, trial_key, stopped, trial_duration_s FROM recordings ORDER BY part").fetchall()
    trials = con.execute("SELECT trial_key, parts, paths FROM trials").fetchall()
    con.close()
    assert [(Path(r[0]).name, r[1], r[2]) for r in rows] == [(p1.name, 1, "P01|manual|1"), (p2.name, 2, "P01|manual|1")]
    assert rows[0][3] is False and rows[1][3] is True          # part 2 ends at its STOP_TRIAL
    assert rows[0][4] == pytest.approx(45.0, abs=0.05) and rows[1][4] == pytest.approx(43.0, abs=0.05)
    assert trials[0][1] == 2 and [Path(p).name for p in trials[0][2]] == [p1.name, p2.name]


def test_study_identify_fits_the_parts_jointly(split_trial):
    """One model from both parts (samples of both, 2 segments, each with its own initial state),
    its mean validation FIT no worse than the best part fitted alone (order 2 forced)."""
    from services.identification.modelfile import load_model
    from services.identification.oe import identify_dataset
    from services.identification.recording import read_recording
    from services.study.batch import identify_catalogue
    from services.study.catalog import connect

    db, study, _src, p1, p2 = split_trial
    singles = {}
    for p in (p1, p2):   # each part alone, read as `ecopilot identify` reads it (its trial window)
        ds = read_recording(p)
        m = identify_dataset(ds, order=2, split=0.7, starts=2)
        singles[p.name] = (ds.samples, float(np.nanmean(list(m.fit.values()))))
    res = identify_catalogue(db, orders="2", starts=2)
    assert res["identified"] == 1, res                       # one job for the trial, not one per part
    con = connect(db)
    rows = {Path(r[0]).name: r[1:] for r in con.execute(
        "SELECT r.path, i.status, i.reason, i.samples, i.mean_fit, i.quality_json, i.model_path FROM "
        "identifications i JOIN recordings r USING (sha256)").fetchall()}
    n_ind = con.execute("SELECT count(DISTINCT sha256) FROM indicators").fetchone()[0]
    con.close()
    status, _reason, samples, mean_fit, q, model_path = rows[p1.name]
    q = json.loads(q)
    assert status == "ok", rows
    assert samples == singles[p1.name][0] + singles[p2.name][0] and q["segments"] == 2
    assert [Path(x).name for x in q["parts"]] == [p1.name, p2.name]
    assert q["window_s"] == pytest.approx(88.0, abs=0.1) and q["stopped"] is True
    assert rows[p2.name][0] == "joined" and p1.name in rows[p2.name][1]
    model = load_model(model_path)
    assert model.info["segments"] == [0, singles[p1.name][0], samples]
    assert [Path(x["recording"]).name for x in model.provenance["parts"]] == [p1.name, p2.name]
    best = max(f for _n, f in singles.values())
    print(f"\nmean validation FIT: joint {mean_fit:.1f} % ({samples} samples, 2 segments); parts alone "
          + ", ".join(f"{k} {f:.1f} % ({n} samples)" for k, (n, f) in singles.items()))
    assert mean_fit >= best, (mean_fit, singles)
    assert n_ind == 1                                       # indicators once per trial
    # resumable: the trial is done (its later part too)
    assert identify_catalogue(db, orders="2", starts=2)["identified"] == 0


def test_ecopilot_identify_refuses_files_of_different_trials(split_trial, capsys):
    from services.cli import main

    _db, _study, src, p1, _p2 = split_trial
    other = next(src.parent.glob("*_t02.mcap"))
    assert main(["identify", str(p1), str(other), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "differ in participant/condition/trial" in err and other.name in err, err


@pytest.mark.slow
def test_ecopilot_identify_given_the_parts_of_a_trial_fits_them_jointly(split_trial, tmp_path):
    _db, _study, src, p1, p2 = split_trial
    out = tmp_path / "joint.json"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "services.cli", "identify", str(p2), str(p1), "--order", "2",
                        "--starts", "2", "--json", str(out), "--quiet"], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    segs = doc["provenance"]["segments"]
    assert len(segs) == 2 and segs[0][1] < 46.0 < segs[1][0]   # in time order, whatever the argument order
    assert doc["samples"] > 8000
    assert any(n.startswith("part 2: a STOP_TRIAL without a START_TRIAL") for n in doc["provenance"]["notes"])
    bad = subprocess.run([sys.executable, "-m", "services.cli", "identify", str(p1), str(src), "--quiet"], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, \
        bad.stderr


def test_a_part_that_arrives_later_gets_the_trial_identified_again_jointly(split_trial, tmp_path):
    """Part 1 alone indexed and identified; part 2 copied in later (a recorder's second file
    recovered afterwards): the re-index pairs them and ``study identify`` fits the trial again from
    both, without --retry-failed."""
    import shutil

    from services.study.batch import identify_catalogue
    from services.study.catalog import connect, index

    _db, _study, _src, p1, p2 = split_trial
    d = tmp_path / "study"
    (d / "P01").mkdir(parents=True)
    shutil.copy2(p1, d / "P01" / p1.name)
    db = tmp_path / "s.duckdb"
    index(d, db)
    assert identify_catalogue(db, orders="2", starts=2)["identified"] == 1
    con = connect(db)
    first = con.execute("SELECT status, samples, quality_json FROM identifications").fetchall()
    con.close()
    assert len(first) == 1 and "parts" not in json.loads(first[0][2])
    shutil.copy2(p2, d / "P01" / p2.name)
    assert index(d, db)["new"] == 1
    assert identify_catalogue(db, orders="2", starts=2)["identified"] == 1
    con = connect(db)
    rows = sorted(con.execute("SELECT status, json_extract(quality_json, '$.segments')::INT FROM "
                              "identifications").fetchall(), key=str)
    con.close()
    assert rows == [("joined", None), ("ok", 2)], rows
