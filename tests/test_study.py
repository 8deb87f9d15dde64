"""The study room: a tiny virtual study through simulate, index, identify, design and report, and a
folder of bad input (torn, not MCAP, no session metadata, duplicate) that indexes with a reason each."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PLAN = REPO / "deploy" / "plans" / "example.toml"


def cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"ecopilot {' '.join(args)} -> {r.returncode}\n{r.stdout}\n{r.stderr}")
    return r


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """One virtual participant (P01) through the example plan: 2 practice trials of 40 s, 4 conditions of 21 s."""
    from services.study.virtual import simulate_study

    out = tmp_path_factory.mktemp("study") / "rec"
    simulate_study(PLAN, 2, out, trial_duration=21.0, practice_duration=40.0, only=["P01"])
    return out


@pytest.fixture(scope="module")
def catalogue(study, tmp_path_factory):
    """The tiny study indexed, its two practice trials identified (order 2)."""
    from services.study.batch import identify_catalogue
    from services.study.catalog import index

    db = tmp_path_factory.mktemp("cat") / "study.duckdb"
    idx = index(study, db)
    first = identify_catalogue(db, orders="2", limit=2, starts=2)
    return db, study, idx, first


def test_simulated_recordings_read_like_session_recordings(study):
    from services.recorder import reader
    from services.recorder.tools import info

    files = sorted(study.rglob("*.mcap"))
    assert len(files) == 6
    assert files[0].name.startswith("2026-12-15_P01_manual_t01")   # recording_path's scheme
    meta = reader.metadata(files[0])
    for k in ("participant", "condition", "trial", "rig", "software_version", "configuration_sha256", "started_ns"):
        assert k in meta["session"], k
    rep = info(files[0])
    assert [t["stopped"] for t in rep["trials"]] == [True]
    for topic in ("road/preview", "vehicle/state", "driver/input", "assist/command", "assist/applied"):
        assert rep["topics"][f"ecopilot/sim/{topic}"]["messages"] == 4000
    assert rep["gaps_total"] == 0


def test_index_list_identify_export(catalogue, tmp_path):
    from services.study.analysis import export_long
    from services.study.batch import identify_catalogue
    from services.study.catalog import index, list_recordings

    db, study, idx, first = catalogue
    assert idx["new"] == 6 and idx["by_status"] == {"ok": 6}, idx   # the manifest is the study's own output
    assert first["identified"] == 2
    idx = index(study, db)
    assert (idx["new"], idx["changed"], idx["unchanged"]) == (0, 0, 6)
    rows = list_recordings(db, participant="P01")
    assert len(rows) == 6 and {r["condition"] for r in rows} == {"manual", "shared25", "shared50", "shared75"}
    assert sum(bool(r["practice"]) for r in rows) == 2
    assert all(r["start_condition"] == r["condition"] for r in rows)   # START_TRIAL fields as columns
    assert json.loads(rows[-1]["condition_settings"])["assistance_setting"] in ("one_size", "off")
    # batch identification of the practice trials and one condition, resumable
    r3 = identify_catalogue(db, orders="2", limit=1, starts=2)
    assert r3["skipped_already_done"] == 2 and r3["identified"] == 1
    import duckdb

    con = duckdb.connect(str(db), read_only=True)
    got = con.execute("SELECT status, model_path, order_used, mean_fit FROM identifications").fetchall()
    n_ind = con.execute("SELECT count(DISTINCT indicator) FROM indicators").fetchone()[0]
    con.close()
    assert len(got) == 3 and all(g[0] in ("ok", "rejected") for g in got)
    assert n_ind >= 10
    from services.metrics.recording import metrics_of          # the metrics room's own reading of the same file

    con = duckdb.connect(str(db), read_only=True)
    path, tc = con.execute("SELECT r.path, x.value FROM indicators x JOIN recordings r USING (sha256) "
                           "WHERE x.indicator = 'T_cont' LIMIT 1").fetchone()
    con.close()
    assert tc == pytest.approx(metrics_of(study / path)["indicators"]["T_cont"], abs=1e-12)
    ok = [g for g in got if g[0] == "ok"]
    assert ok and all(Path(g[1]).is_file() and g[2] == 2 for g in ok)
    prov = json.loads(Path(ok[0][1]).read_text())["provenance"]
    assert prov["by"] == "ecopilot study identify" and len(prov["sha256"]) == 64
    # long-format export
    out = export_long(db, tmp_path / "exp")
    assert {Path(f).name for f in out} == {"indicators_long.csv", "indicators_long.parquet", "models_long.csv",
                                          "models_long.parquet"}
    import pyarrow.parquet as pq

    assert pq.read_table(tmp_path / "exp" / "indicators_long.parquet").num_rows >= 30


def test_bad_input_indexed_with_a_reason_each(study, tmp_path):
    from services.recorder.writer import RecordingWriter

    d = tmp_path / "bad"
    (d / "P01").mkdir(parents=True)
    good = sorted(study.rglob("*.mcap"))
    shutil.copy(good[0], d / "P01" / good[0].name)
    shutil.copy(good[0], d / "P01" / (good[0].stem + "-2.mcap"))                      # duplicate trial
    shutil.copy(good[0], d / "P01" / (good[0].stem + "_part2.mcap"))                  # 2nd part of that trial
    data = good[1].read_bytes()
    (d / "P01" / good[1].name).write_bytes(data[: len(data) // 2])                    # torn
    (d / "notes.txt").write_text("operator notes\n")                                  # not MCAP
    (d / "P01" / "fake.mcap").write_bytes(b"not an mcap file at all")               # not MCAP, .mcap name
    (d / "P01" / "empty.mcap").write_bytes(b"")
    w = RecordingWriter(d / "P01" / "nometa.mcap")                                    # no session metadata
    w.close()
    from services.study.catalog import index, list_recordings

    db = tmp_path / "bad.duckdb"
    index(d, db)
    rows = json.loads(cli("study", "list", "--db", str(db), "--json").stdout)   # as a user lists it
    by = {Path(x["path"]).name: x for x in rows}
    assert len(rows) == 8, rows
    assert by[good[0].name]["status"] == "ok"
    assert by[good[0].stem + "_part2.mcap"]["status"] == "ok" and by[good[0].stem + "_part2.mcap"]["part"] == 2
    import duckdb

    con = duckdb.connect(str(db), read_only=True)
    parts = con.execute("SELECT parts, len(paths) FROM trials WHERE trial_key = ?",
                        [by[good[0].name]["trial_key"]]).fetchall()
    con.close()
    assert parts == [(2, 2)]                                                         # parts joined into one trial
    assert by[good[0].stem + "-2.mcap"]["status"] == "duplicate"
    assert by[good[1].name]["status"] == "torn" and "ecopilot recover" in by[good[1].name]["reason"]
    assert by[good[1].name]["participant"] == "P01"          # from the file name
    assert by["notes.txt"]["status"] == "not_mcap"
    assert by["fake.mcap"]["status"] == "not_mcap" and "magic" in by["fake.mcap"]["reason"]
    assert by["empty.mcap"]["status"] == "not_mcap"
    assert by["nometa.mcap"]["status"] == "no_session"
    assert all(x["reason"] for x in rows if x["status"] != "ok")
    # a changed file is re-read: repair the torn one
    shutil.copy(good[1], d / "P01" / good[1].name)
    idx = index(d, db)
    assert (idx["new"], idx["changed"], idx["unchanged"]) == (0, 1, 7)
    assert len(list_recordings(db, status="ok")) == 3


def test_personal_setting_resolves_to_the_participant_gains_file(tmp_path):
    from services.errors import InputError
    from services.session.conditions import ConditionSettings
    from services.session.plan import Condition
    from services.study.personal import resolve_condition

    c = Condition("personal50", ConditionSettings(assistance=True, sharing=0.5, gains="personal"))
    with pytest.raises(InputError, match="P07 has no personal design"):
        resolve_condition(c, "P07", tmp_path)
    (tmp_path / "personal").mkdir()
    (tmp_path / "personal" / "P07.gains.json").write_text(json.dumps({"personal": {"accepted": True}}))
    s = resolve_condition(c, "P07", tmp_path)
    assert s["gains_file"].endswith("P07.gains.json") and s["law"] == "shared" and s["alpha"] == 0.5
    assert resolve_condition(Condition("manual", ConditionSettings(assistance=False, sharing=0.0)), "P07",
                             tmp_path)["assistance"] is False
    assert resolve_condition(Condition("one", ConditionSettings(sharing=0.5)), "P07", tmp_path)["gains_file"] is None


def test_personal_design_is_verified_and_written(catalogue):
    from services.assistance.design import load_gains
    from services.study.catalog import connect
    from services.study.personal import design_personal

    db, study, _idx, _first = catalogue
    con = connect(db)
    r = design_personal(con, "P01", "practice", study)
    rows = con.execute("SELECT participant, accepted, input_modulus_margin FROM personal_designs").fetchall()
    con.close()
    assert r["accepted"] and r["verification"]["stable"] and r["verification"]["input_modulus_margin"] >= 0.5 - 1e-6
    assert rows == [("P01", True, pytest.approx(r["verification"]["input_modulus_margin"]))]
    gf = load_gains(r["gains_file"])                        # a gains file the assistance laws read
    assert gf.spec.generator == "model" and Path(gf.spec.model).is_file()
    assert Path(r["gains_file"]) == study / "personal" / "P01.gains.json"


def test_the_assistance_runs_the_personal_design_a_session_sends(catalogue):
    """The settings ``session --next`` sends for a ``gains = "personal"`` condition (resolved by the
    session room, through START_TRIAL's ConditionSettings) are built and swapped in by the
    assistance's core: its gain is the participant's design, not the one-size law's."""
    import logging
    from types import SimpleNamespace

    import numpy as np

    from schemas import session_pb2
    from services.assistance.design import load_gains
    from services.assistance.service_core import AssistCore
    from services.runtime.profile import RunProfile
    from services.session.conditions import from_message, parse_condition
    from services.study.catalog import connect
    from services.study.personal import design_personal

    db, study, _idx, _first = catalogue
    con = connect(db)
    try:
        design_personal(con, "P01", "practice", study)
    finally:
        con.close()
    s = parse_condition({"sharing": 0.5, "gains": "personal"}).resolved(participant="P01", study_dir=study,
                                                                         where="condition personal50")
    m = session_pb2.SessionControl(command=session_pb2.SessionControl.START_TRIAL)
    s.to_message(m.settings)
    got = from_message(session_pb2.SessionControl.FromString(m.SerializeToString()).settings)
    prof = RunProfile(rig="core", duration=3.0, law="shared", track="circuit", torque_cap=2.0, torque_slew=40.0,
                      swap_time=0.1)
    counts: dict[str, int] = {}
    events: list = []
    core = AssistCore(prof, count=lambda n: counts.__setitem__(n, counts.get(n, 0) + 1),
                      event=lambda *a: events.append(a), log=logging.getLogger("t"), rest=True)
    one_size = np.array(core.ev.K)
    gen = core.apply_condition("personal50/t1", got)
    assert gen is not None
    core.build_condition(gen, got, "personal50/t1")
    assert events == [] and "bad_conditions" not in counts
    state = SimpleNamespace(step=1, speed=18.0, header=SimpleNamespace(sim_time=0.01), slip_angle=0.0, yaw_rate=0.0,
                            heading_error=0.0, lateral_offset=0.3, steering_angle=0.0, steering_rate=0.0)
    out = core.step(state)
    assert counts["condition_laws"] == 1 and core.cond["key"] == got.law_key() and "personal50" in out[3]
    K = np.asarray(load_gains(got.gains).K)
    assert np.allclose(core.ev.K, K) and not np.allclose(K, one_size)
    assert abs(out[0]) <= prof.torque_cap


def test_report_renders_in_headless_chromium(catalogue, tmp_path):
    from services.study.report import write_report

    db, study, _idx, _first = catalogue
    out = tmp_path / "report.html"
    r = write_report(db, out, manifest=study / "virtual_study.json", compare=False)
    text = out.read_text()
    assert r["figures"] == 2 and text.count("data:image/png;base64,") == 2
    assert "src='http" not in text and "href='http" not in text      # self-contained
    assert "Data quality" in text and "Software versions" in text and "P01" in text
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium not installed (apt-get update && apt-get install -y chromium)")
    base = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000"]
    dom = subprocess.run(base + ["--dump-dom", out.as_uri()], capture_output=True, text=True, timeout=300)
    import re

    m = re.search(r"data-check=\"([^\"]*)\"", dom.stdout)
    assert m, dom.stderr[-2000:]
    check = json.loads(m.group(1).replace("&quot;", '"'))
    assert check == {"images": 2, "broken": 0, "errors": []}, check
    png = tmp_path / "report.png"
    subprocess.run(base + [f"--screenshot={png}", "--window-size=1300,2400", out.as_uri()], capture_output=True,
                   timeout=300)
    assert png.is_file() and png.stat().st_size > 20_000            # something was drawn


def test_condition_summary_within_subject_statistics():
    import numpy as np

    from services.study.analysis import condition_summary

    rng = np.random.default_rng(0)
    rows = []
    for i in range(8):
        base = rng.normal(0.3, 0.05)
        for j, (c, sh) in enumerate((("manual", 0.0), ("s25", 0.25), ("s50", 0.5), ("s75", 0.75))):
            rows.append({"participant": f"P{i:02d}", "condition": c, "sharing": sh, "practice": False,
                         "assistance": sh > 0, "indicators": {"SDLP_m": base + 0.05 * j + rng.normal(0, 0.005),
                                                              "T_cont": 0.02 * j + rng.normal(0, 0.002)}})
    s = condition_summary(rows, indicators=("SDLP_m", "T_cont"))
    sd = s["indicators"]["SDLP_m"]
    assert sd["friedman"]["n"] == 8 and sd["friedman"]["p"] < 1e-3 and sd["friedman"]["kendall_w"] > 0.8
    assert [(p["a"], p["b"]) for p in sd["pairwise"]] == [("manual", "s25"), ("s25", "s50"), ("s50", "s75")]
    assert all(p["rank_biserial"] == 1.0 and p["ci95_mean_diff"][0] > 0 for p in sd["pairwise"])
    tc = s["indicators"]["T_cont"]
    assert "manual" not in tc["by_condition"]           # a sharing indicator: undefined without assistance
    assert tc["friedman"]["conditions"] == ["s25", "s50", "s75"]
