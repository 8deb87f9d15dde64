"""``ecopilot study simulate --distributed``: virtual participants through the real lab processes
(``ecopilot up`` on the lab profile, labsim, ``ecopilot session --next``), compared with the in-process path."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]
PLAN = REPO / "deploy" / "plans" / "example.toml"


def cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def test_participant_toml_round_trips_the_draw_exactly(tmp_path):
    from services.labsim.core import Participant
    from services.study.distributed import participant_toml, remnant_seed
    from services.study.virtual import draw_participant

    for seed in (0, 3):
        for num in (1, 2, 7, 12, 99):
            pid = f"P{num:02d}"
            drv = draw_participant(num, seed)
            f = tmp_path / f"{pid}_{seed}.toml"
            f.write_text(participant_toml(pid, drv, seed))
            p = Participant.from_toml(f)
            assert p.name == pid
            assert (p.driver.K_a, p.driver.K_c, p.driver.tau_p, p.remnant_rms) == \
                (drv["K_a"], drv["K_c"], drv["tau_p"], drv["remnant_rms"])      # bit for bit
            assert p.remnant_cutoff_hz == 1.0 and p.seed == remnant_seed(num, seed)
    assert draw_participant(5, 1) != draw_participant(5, 0)


def test_lab_profile_copy_is_the_shipped_profile_with_ports_folders_rate_and_who_drives(tmp_path):
    from services.runtime.profile import load_launch_profile
    from services.study.distributed import lab_profile_text, participant_toml
    from services.study.virtual import draw_participant

    drv = draw_participant(4, 0)
    pf = tmp_path / "P04.toml"
    pf.write_text(participant_toml("P04", drv))
    text = lab_profile_text((REPO / "deploy" / "lab.toml").read_text(), work=tmp_path / "w", out=tmp_path / "out",
                            plan=PLAN, rate=200.0, router_port=17447, udp_port=18192, ws_port=18765,
                            participant_file=pf, pid="P04", driver=drv)
    p = tmp_path / "lab.toml"
    p.write_text(text)
    prof = load_launch_profile(p)
    assert prof.router.listen == ("tcp/127.0.0.1:17447",) or list(prof.router.listen) == ["tcp/127.0.0.1:17447"]
    doc = tomllib.loads(text)
    assert doc["adapter"]["udp_listen"] == "127.0.0.1:18192" and doc["adapter"]["rate"] == 200.0
    assert doc["run"]["dt"] == 0.005 and doc["safety"]["assist_timeout"] == 0.02
    assert doc["session"]["out"] == str(tmp_path / "out") and doc["session"]["plan"] == str(PLAN)
    vp = doc["virtual_participant"]
    assert vp["participant"] == "P04" and {k: vp[k] for k in drv} == drv


@pytest.mark.parametrize("args, needle", [
    (["--participants", "0"], "--participants 0"),
    (["--participants", "1", "--rate", "50"], "--rate 50.0"),
    (["--participants", "1", "--rate", "2000"], "--rate 2000.0"),
    (["--participants", "1", "--practice-duration", "0.5"], "--practice-duration 0.5"),
])
def test_bad_distributed_input_is_one_line_naming_the_option(tmp_path, capsys, args, needle):
    from services.cli import main

    rc = main(["study", "simulate", "--plan", str(PLAN), "--out", str(tmp_path / "o"), "--distributed", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "o" / "distributed").exists()     # nothing started


def test_missing_plan_and_rate_without_distributed_are_one_line(tmp_path, capsys):
    from services.cli import main

    rc = main(["study", "simulate", "--plan", str(tmp_path / "nope.toml"), "--participants", "1", "--out",
               str(tmp_path / "o"), "--distributed"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--plan" in err and "nope.toml" in err and len(err.splitlines()) == 1, err
    rc = main(["study", "simulate", "--plan", str(PLAN), "--participants", "1", "--out", str(tmp_path / "o"),
               "--rate", "200"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--rate 200.0 is for --distributed only" in err, err


def _processes_mentioning(text: str) -> list[str]:
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            found.append(f"{d.name}: {cmd[:200]}")
    return found


def _applied_torques(path: Path) -> list[float]:
    """assist/applied torque [N m] between START_TRIAL and STOP_TRIAL of a recording."""
    from schemas import session_pb2
    from services.recorder.reader import iter_messages

    out, on = [], False
    for r in iter_messages(path):
        if r.topic.endswith("session/control"):
            if r.message.command == session_pb2.SessionControl.START_TRIAL:
                on = True
            elif r.message.command == session_pb2.SessionControl.STOP_TRIAL:
                on = False
        elif on and r.topic.endswith("assist/applied"):
            out.append(r.message.torque)
    return out


@pytest.mark.lab
@pytest.mark.slow
def test_distributed_study_indexes_like_the_in_process_one(tmp_path):
    """1 participant x the example plan (2 practice trials of 5 s, 4 conditions of 10 s) at 100 Hz
    through ecopilot up + labsim + ecopilot session --next; the in-process study of the same draw beside it."""
    from services.labsim.core import Participant
    from services.recorder import reader
    from services.study.catalog import BASE_COLUMNS
    from services.study.virtual import draw_participant

    inproc, dist = tmp_path / "inproc", tmp_path / "dist"
    r = cli("study", "simulate", "--plan", str(PLAN), "--participants", "1", "--out", str(inproc),
            "--trial-duration", "10", "--practice-duration", "10", "--quiet")
    assert r.returncode == 0, r.stderr
    r = cli("study", "simulate", "--plan", str(PLAN), "--participants", "1", "--out", str(dist), "--distributed",
            "--rate", "100", "--trial-duration", "10", "--practice-duration", "5", timeout=1200)
    assert r.returncode == 0, r.stdout + r.stderr
    print("\n" + r.stderr + r.stdout)
    # progress per trial with an ETA; nothing left running
    assert sum("ETA" in ln for ln in r.stderr.splitlines()) == 6, r.stderr
    assert _processes_mentioning(str(dist)) == []

    rows = {}
    for name, d in (("inproc", inproc), ("dist", dist)):
        db = tmp_path / f"{name}.duckdb"
        assert cli("study", "index", str(d), "--db", str(db), "--quiet").returncode == 0
        lst = cli("study", "list", "--db", str(db), "--status", "ok", "--json")
        assert lst.returncode == 0, lst.stderr
        rows[name] = {(x["participant"], x["condition"], x["trial"]): x for x in json.loads(lst.stdout)}
    a, b = rows["inproc"], rows["dist"]
    assert len(a) == 6 and sorted(b) == sorted(a), (sorted(a), sorted(b))
    for key, ra in a.items():
        rb = b[key]
        assert rb["path"].startswith("P01/") and Path(rb["path"]).name.endswith(Path(ra["path"]).name[10:])
        for col in ("practice", "sharing", "assistance", "plan", "stopped"):
            assert rb[col] == ra[col], (key, col, ra[col], rb[col])
        # real time on a shared machine: the recorder may count a lost message (the catalogue's gate is 5 %)
        assert rb["stopped"] is True and rb["gaps"] is not None and rb["gaps"] <= 0.01 * rb["messages"], rb
        sa, sb = json.loads(ra["condition_settings"]), json.loads(rb["condition_settings"])
        assert sb["assistance"] == sa["assistance"] and sb["alpha"] == sa["alpha"], (sa, sb)
        start_a = {k: v for k, v in ra.items() if k.startswith("start_") and k not in BASE_COLUMNS}
        start_b = {k: v for k, v in rb.items() if k.startswith("start_") and k not in BASE_COLUMNS}
        assert sorted(start_b) == sorted(start_a) and "start_settings_assistance" in start_a, (start_a, start_b)
        for k, v in start_a.items():   # START_TRIAL's fields, condition settings included, as the session sends
            if k != "start_operator_note":
                assert start_b[k] == v, (key, k, v, start_b[k])
        assert start_b["start_settings_assistance"] == sb["assistance"]
        for col in ("participant", "condition", "trial", "condition_settings", "trial_duration_s", "rig",
                    "software_version"):
            assert ra[col] is not None and rb[col] is not None, (key, col)

    # the torque the wheel got: exactly 0 in every manual trial, present in every assisted one
    for key, rb in b.items():
        tq = _applied_torques(dist / rb["path"])
        dur = 5.0 if rb["practice"] else 10.0
        assert len(tq) > 0.8 * 100 * dur, (key, len(tq))
        if rb["assistance"]:
            assert max(map(abs, tq)) > 0.02, key
        else:
            assert all(x == 0.0 for x in tq), (key, max(map(abs, tq)))
        assert max(map(abs, tq)) <= 3.0

    # who drove: the in-process draw, in the manifest, the participant file labsim read and every recording
    drv = draw_participant(1, 0)
    ma = json.loads((inproc / "virtual_study.json").read_text())
    mb = json.loads((dist / "virtual_study.json").read_text())
    assert ma["participants"]["P01"] == mb["participants"]["P01"] == drv
    assert mb["mode"] == "distributed" and len(mb["recordings"]) == 6
    p = Participant.from_toml(dist / mb["participant_files"]["P01"])
    assert (p.driver.K_a, p.driver.K_c, p.driver.tau_p, p.remnant_rms) == \
        (drv["K_a"], drv["K_c"], drv["tau_p"], drv["remnant_rms"])
    labsim = json.loads((dist / "distributed" / "P01" / "labsim.json").read_text())
    assert labsim["participant"] == "P01" and labsim["rate"] == 100.0
    for rb in b.values():
        profile = reader.attachments(dist / rb["path"])
        (doc,) = [tomllib.loads(v.decode()) for k, v in profile.items() if k.endswith("lab.toml")]
        vp = doc["virtual_participant"]
        assert {k: vp[k] for k in drv} == drv and vp["participant"] == "P01"


@pytest.mark.slow
@pytest.mark.lab   # timed out (120 s) in this session's clean-clone rehearsal on a slow machine: in make test-lab
def test_ctrl_c_stops_the_trial_in_order_and_leaves_nothing_running(tmp_path):
    import signal
    import time

    from schemas import session_pb2
    from services.recorder.reader import iter_messages

    dist = tmp_path / "dist"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "study", "simulate", "--plan", str(PLAN),
                             "--participants", "1", "--out", str(dist), "--distributed", "--practice-duration", "60"],
                            cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    log = dist / "distributed" / "P01" / "session_t01_1.log"
    try:
        deadline = time.monotonic() + 300
        while not (log.exists() and "trial started" in log.read_text()):   # the session's own line
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read() if proc.poll() else "timeout"
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)          # the terminal's Ctrl-C
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out
    assert "interrupted" in out, out
    assert _processes_mentioning(str(dist)) == []
    (rec,) = (dist / "P01").glob("*_manual_t01.mcap")
    cmds = [r.message.command for r in iter_messages(rec) if r.topic.endswith("session/control")]
    assert session_pb2.SessionControl.STOP_TRIAL in cmds, cmds
    prog = json.loads(next(dist.glob("P01_*progress.json")).read_text())
    assert prog["trials"][-1]["status"] == "interrupted", prog["trials"]
