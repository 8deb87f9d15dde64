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
    """One virtual participant (P01) through the example plan: 2 practice + 4 conditions, 25 s trials."""
    from services.study.virtual import simulate_study

    out = tmp_path_factory.mktemp("study") / "rec"
    simulate_study(PLAN, 2, out, trial_duration=25.0, practice_duration=25.0, only=["P01"])
    return out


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
        assert rep["topics"][f"ecopilot/sim/{topic}"]["messages"] == 2500
    assert rep["gaps_total"] == 0


def test_index_list_identify_design_report(study, tmp_path):
    db = tmp_path / "study.duckdb"
    r = cli("study", "index", str(study), "--db", str(db), "--quiet", "--json", str(tmp_path / "i.json"))
    idx = json.loads((tmp_path / "i.json").read_text())
    assert idx["new"] == 6 and idx["by_status"] == {"ok": 6}, (idx, r.stdout)   # the manifest is the study's own
    r2 = cli("study", "index", str(study), "--db", str(db), "--quiet")
    assert "0 new, 0 changed, 6 unchanged" in r2.stdout
    rows = json.loads(cli("study", "list", "--db", str(db), "--participant", "P01", "--json").stdout)
    assert len(rows) == 6 and {r["condition"] for r in rows} == {"manual", "shared25", "shared50", "shared75"}
    assert sum(bool(r["practice"]) for r in rows) == 2
    assert all(r["start_condition"] == r["condition"] for r in rows)   # START_TRIAL fields as columns
    assert json.loads(rows[-1]["condition_settings"])["assistance_setting"] in ("one_size", "off")
    # batch identification of the practice trials and one condition, resumable
    cli("study", "identify", "--db", str(db), "--orders", "2", "--limit", "2", "--quiet", "--starts", "2")
    r3 = cli("study", "identify", "--db", str(db), "--orders", "2", "--limit", "1", "--quiet", "--starts", "2")
    assert "2 already done" in r3.stdout
    import duckdb

    con = duckdb.connect(str(db), read_only=True)
    got = con.execute("SELECT status, model_path, order_used, mean_fit FROM identifications").fetchall()
    n_ind = con.execute("SELECT count(DISTINCT indicator) FROM indicators").fetchone()[0]
    con.close()
    assert len(got) == 3 and all(g[0] in ("ok", "rejected") for g in got)
    assert n_ind >= 10
    ok = [g for g in got if g[0] == "ok"]
    assert ok and all(Path(g[1]).is_file() and g[2] == 2 for g in ok)
    prov = json.loads(Path(ok[0][1]).read_text())["provenance"]
    assert prov["by"] == "ecopilot study identify" and len(prov["sha256"]) == 64
    # long-format export
    out = cli("study", "export", "--db", str(db), "--out", str(tmp_path / "exp")).stdout.split()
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
    data = good[1].read_bytes()
    (d / "P01" / good[1].name).write_bytes(data[: len(data) // 2])                    # torn
    (d / "notes.txt").write_text("operator notes\n")                                  # not MCAP
    (d / "P01" / "fake.mcap").write_bytes(b"not an mcap file at all")               # not MCAP, .mcap name
    (d / "P01" / "empty.mcap").write_bytes(b"")
    w = RecordingWriter(d / "P01" / "nometa.mcap")                                    # no session metadata
    w.close()
    db = tmp_path / "bad.duckdb"
    r = cli("study", "index", str(d), "--db", str(db), "--quiet")
    rows = json.loads(cli("study", "list", "--db", str(db), "--json").stdout)
    by = {Path(x["path"]).name: x for x in rows}
    assert len(rows) == 7, r.stdout
    assert by[good[0].name]["status"] == "ok"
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
    r = cli("study", "index", str(d), "--db", str(db), "--quiet")
    assert "0 new, 1 changed, 6 unchanged" in r.stdout
    rows = json.loads(cli("study", "list", "--db", str(db), "--status", "ok", "--json").stdout)
    assert len(rows) == 2


def test_personal_setting_resolves_to_the_participant_gains_file(tmp_path):
    from services.errors import InputError
    from services.session.plan import Condition
    from services.study.personal import resolve_condition

    c = Condition("personal50", True, 0.5, {"assistance_setting": "personal"})
    with pytest.raises(InputError, match="no personal gains file"):
        resolve_condition(c, "P07", tmp_path)
    (tmp_path / "personal").mkdir()
    (tmp_path / "personal" / "P07.gains.json").write_text(json.dumps({"personal": {"accepted": True}}))
    s = resolve_condition(c, "P07", tmp_path)
    assert s["gains_file"].endswith("P07.gains.json") and s["law"] == "shared" and s["alpha"] == 0.5
    assert resolve_condition(Condition("manual", False, 0.0), "P07", tmp_path)["assistance"] is False
    with pytest.raises(InputError, match="assistance_setting"):
        resolve_condition(Condition("x", True, 0.5, {"assistance_setting": "mine"}), "P07", tmp_path)
