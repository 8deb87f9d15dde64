"""Session runner: conditions that apply, ``session --next`` following the plan, progress that
survives a crash, Ctrl-C of the whole process group, and the operator console's warnings."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import shutil
import sys
import threading
import time
from pathlib import Path

import pytest

from services.errors import InputError
from services.session.conditions import CONDITION_KEYS, ConditionSettings, from_message, parse_condition
from services.session.plan import parse_plan

REPO = Path(__file__).resolve().parents[1]

TWO = """
[plan]
name = "two"
counterbalance = "none"
trial_duration = 2.0
[[condition]]
name = "manual"
assistance = false
[[condition]]
name = "shared50"
sharing = 0.5
"""


# ---- conditions ----------------------------------------------------------------------------
def test_misspelt_condition_setting_is_an_error_naming_it_and_the_valid_ones():
    doc = {"condition": [{"name": "a", "sharing": 0.5, "alpha_antt": 0.3, "torque": 1}]}
    with pytest.raises(InputError) as ei:
        parse_plan(doc, "p.toml")
    msg = str(ei.value)
    assert "'alpha_antt'" in msg and "'torque'" in msg and "p.toml [[condition]] #1 a" in msg
    assert "valid: " + ", ".join(CONDITION_KEYS) in msg


@pytest.mark.parametrize("table, match", [
    ({"alpha_ant": 1.5}, r"alpha_ant = 1.5 must be a number in \[0, 1\]"),
    ({"torque_cap": -1}, r"torque_cap = -1 must be a number > 0"),
    ({"torque_scale": "x"}, "torque_scale = 'x'"),
    ({"assistance": False, "alpha_ant": 0.5}, "alpha_ant given with assistance = false"),
    ({"law": "a b"}, "law = 'a b'"),
])
def test_condition_setting_errors_name_field_and_value(table, match):
    with pytest.raises(InputError, match=match):
        parse_condition(table, "c")


def test_sharing_sets_the_authority_and_manual_is_zero():
    assert parse_condition({"assistance": False}).scale == 0.0
    assert [parse_condition({"sharing": s}).scale for s in (0.25, 0.5, 0.75)] == [0.25, 0.5, 0.75]
    # the law's own alpha settings carry the sharing: no extra scale unless asked
    assert parse_condition({"sharing": 0.5, "alpha_ant": 0.5}).scale == 1.0
    assert parse_condition({"sharing": 0.5, "alpha_ant": 0.5, "torque_scale": 0.8}).scale == 0.8
    assert parse_condition({"sharing": 0.5, "alpha_ant": 0.5}).law_options() == {"alpha_ant": 0.5}


def test_settings_round_trip_through_start_trial():
    from schemas import session_pb2

    s = parse_condition({"sharing": 0.25, "alpha_comp": 0.3, "torque_cap": 2.0, "law": "shared"}).resolved()
    m = session_pb2.SessionControl(command=session_pb2.SessionControl.START_TRIAL)
    s.to_message(m.settings)
    back = from_message(session_pb2.SessionControl.FromString(m.SerializeToString()).settings)
    assert back == s and back.alpha_ant is None and back.alpha_comp == 0.3 and back.scale == 1.0
    off = ConditionSettings(assistance=False, sharing=0.0).resolved()
    m2 = session_pb2.SessionControl()
    off.to_message(m2.settings)
    assert m2.HasField("settings") and from_message(m2.settings).scale == 0.0


def test_gains_file_resolved_with_digest(tmp_path):
    g = tmp_path / "g.json"
    g.write_text("{}")
    s = parse_condition({"gains": "g.json"}).resolved(tmp_path)
    assert s.gains == str(g.resolve()) and len(s.gains_sha256) == 64
    with pytest.raises(InputError, match="gains = 'nope.json': file not found"):
        parse_condition({"gains": "nope.json"}).resolved(tmp_path)


def _design_file(study, participant="P07", accepted=True):
    f = study / "personal" / f"{participant}.gains.json"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps({"K": [0.0] * 6, "personal": {"participant": participant, "from": "practice",
                                                        "accepted": accepted}}))
    return f


def test_personal_gains_resolve_to_the_participants_design_with_digest(tmp_path):
    """``gains = "personal"``: the session resolves each participant's own accepted design (law
    ``shared``, alpha_ant = sharing unless given); a participant without one, a design not
    accepted or unreadable, or no participant: one line naming the participant, the condition and
    the command to run."""
    import hashlib

    cond = parse_condition({"sharing": 0.5, "gains": "personal"})
    assert cond.personal and cond.rebuilds_law
    with pytest.raises(InputError) as ei:
        cond.resolved(tmp_path, participant="P07", study_dir=tmp_path, where="condition personal50")
    msg = str(ei.value)
    assert "\n" not in msg and "participant P07, condition personal50" in msg and "no personal design" in msg
    assert "ecopilot study design" in msg and "--participant P07" in msg
    with pytest.raises(InputError, match="resolved per participant"):
        cond.resolved(tmp_path)
    f = _design_file(tmp_path, accepted=False)
    with pytest.raises(InputError, match="P07.gains.json' was not accepted by the verification"):
        cond.resolved(tmp_path, participant="P07", study_dir=tmp_path)
    f.write_text("{not json")
    with pytest.raises(InputError, match="unreadable"):
        cond.resolved(tmp_path, participant="P07", study_dir=tmp_path)
    f = _design_file(tmp_path)
    s = cond.resolved(tmp_path, participant="P07", study_dir=tmp_path)
    assert s.gains == str(f.resolve()) and s.gains_sha256 == hashlib.sha256(f.read_bytes()).hexdigest()
    assert (s.law, s.alpha_ant, s.sharing, s.scale) == ("shared", 0.5, 0.5, 1.0)
    assert s.law_options() == {"alpha_ant": 0.5, "gains": str(f.resolve())}
    given = parse_condition({"sharing": 0.5, "gains": "personal", "law": "shared_tuned", "alpha_ant": 0.3})
    s2 = given.resolved(participant="P07", study_dir=tmp_path)
    assert (s2.law, s2.alpha_ant) == ("shared_tuned", 0.3)
    with pytest.raises(InputError, match="participant 'P0/7' must be a pseudonym"):
        cond.resolved(participant="P0/7", study_dir=tmp_path)
    # the settings START_TRIAL carries are the resolved file, checked again by the receiver
    from schemas import session_pb2

    m = session_pb2.SessionControl()
    s.to_message(m.settings)
    assert from_message(m.settings) == s


def test_authority_gate_ramps_and_gives_exact_zero():
    from services.assistance.service_core import AuthorityGate

    g = AuthorityGate(1.0, ramp_s=0.1)
    g.target = 0.0
    seen = [g.step(0.01) for _ in range(15)]
    assert all(b < a for a, b in zip(seen[:10], seen[1:10])) and seen[-1] == 0.0
    assert max(abs(a - b) for a, b in zip(seen, seen[1:])) <= 0.1 + 1e-12    # bumpless: 0.01 s / 0.1 s
    assert g.apply(2.7, 0.0) == 0.0 and g.apply(float("nan"), 0.0) == 0.0
    assert str(g.apply(-2.7, 0.0)) == "0.0"


# ---- progress --------------------------------------------------------------------------------
def test_progress_next_resume_and_lock(tmp_path):
    from services.session.progress import Progress

    pf = tmp_path / "two.toml"
    pf.write_text(TWO)
    from services.session.plan import load_plan

    plan = load_plan(pf)
    pr = Progress(tmp_path / "rec", "P01", plan)
    t = pr.next_trial()
    assert (t.index, t.condition.name) == (1, "manual")
    e = pr.begin(t, tmp_path / "a.mcap")
    # a crashed session leaves "running": a new Progress sees it, the trial is still next
    pr2 = Progress(tmp_path / "rec", "P01", plan)
    assert [x["status"] for x in pr2.unfinished()] == ["running"] and pr2.next_trial().index == 1
    pr.finish(e, "done")
    pr3 = Progress(tmp_path / "rec", "P01", plan)
    assert pr3.next_trial().condition.name == "shared50"
    e = pr3.begin(pr3.next_trial(), None)
    pr3.finish(e, "invalid", warnings=["driver input stopped at 1.0 s"])
    assert Progress(tmp_path / "rec", "P01", plan).next_trial().index == 2   # invalid: run again
    with pr3.lock():
        with pytest.raises(InputError, match="another session"):
            with Progress(tmp_path / "rec", "P01", plan).lock():
                pass
    pf.write_text(TWO.replace('counterbalance = "none"', 'participants = ["P09", "P01"]\ncounterbalance = "latin"'))
    with pytest.raises(InputError, match="differs from the plan"):   # the plan changed under the participant
        Progress(tmp_path / "rec", "P01", load_plan(pf))


# ---- operator console (pure) -------------------------------------------------------------------
def _ev(kind, reason, sender="udp-adapter", source=""):
    from schemas import safety_pb2

    m = safety_pb2.SafetyEvent(kind=kind, reason=reason, source=source)
    m.header.sender = sender
    return m


def test_console_warns_within_a_second_when_driver_input_stops():
    from services.session.console import OperatorConsole

    c = OperatorConsole(100.0, input_stall=0.5, watched=(), alive=())
    t, lines = 100.0, []
    while t < 103.0:                               # 100 Hz input for 2 s, then nothing
        if t < 102.0:
            c.on_driver(t)
        for ln in c.tick(t):
            lines.append((t, ln))
        t = round(t + 0.01, 6)
    warn = [(t, ln) for t, ln in lines if "driver input stopped" in ln]
    assert len(warn) == 1 and warn[0][0] - 102.0 < 1.0, lines
    assert c.invalid and "driver input stopped at 2.0 s" in c.invalid[0]


def test_console_manual_condition_counts_the_assistance_stale_without_printing_it():
    """A newcomer's manual trial opened with "safety STALE_INPUT from udp-adapter: assist input
    silent for more than 40 ms": its assistance commands exactly 0 N m, a late 0 changes nothing.
    Counted in the status line; a stale simulator input is still printed at once."""
    from schemas import safety_pb2
    from services.session.console import OperatorConsole

    K = safety_pb2.SafetyEvent
    c = OperatorConsole(0.0, watched=("assistance",), alive={"assistance"}, needs_assistance=False)
    c.on_driver(0.0)
    c.on_event(_ev(K.STALE_INPUT, "assist input silent for more than 40 ms", source="assist"), 0.0)
    c.on_event(_ev(K.RESUMED, "assist input fresh again", source="assist"), 0.05)
    assert not any("STALE_INPUT" in ln for ln in c.tick(0.1))
    assert "STALE_INPUT 1" in c.events_summary()
    c.on_event(_ev(K.STALE_INPUT, "driver input silent for more than 50 ms", source="driver"), 0.2)
    assert any("STALE_INPUT" in ln for ln in c.tick(0.3))
    # an assisted condition prints the assistance's too
    a = OperatorConsole(0.0, watched=("assistance",), alive={"assistance"}, needs_assistance=True)
    a.on_driver(0.0)
    a.on_event(_ev(K.STALE_INPUT, "assist input silent for more than 40 ms", source="assist"), 0.0)
    assert any("STALE_INPUT" in ln for ln in a.tick(0.1))


def test_console_summarises_an_event_flood_and_flags_a_restart():
    from schemas import safety_pb2
    from services.session.console import MAX_IMMEDIATE, OperatorConsole

    c = OperatorConsole(0.0, watched=("assistance",), alive={"assistance"})
    printed = []
    for i in range(2000):                          # 2000 events in 2 s
        t = i * 0.001
        kind = (safety_pb2.SafetyEvent.TORQUE_LIMIT, safety_pb2.SafetyEvent.RATE_LIMIT,
                safety_pb2.SafetyEvent.STALE_INPUT, safety_pb2.SafetyEvent.NON_FINITE_INPUT,
                safety_pb2.SafetyEvent.BAD_MESSAGE)[i % 5]
        c.on_event(_ev(kind, f"event {i}"), t)
        c.on_driver(t)
        if i % 100 == 0:
            printed += c.tick(t)
    assert len(printed) <= 2 * MAX_IMMEDIATE, printed
    summ = c.events_summary()
    assert summ.startswith("safety 2000 (") and "TORQUE_LIMIT 400" in summ and "latest BAD_MESSAGE" in summ
    assert not c.invalid
    # a long reason is cut at a word, marked, never mid-word
    c.on_event(_ev(safety_pb2.SafetyEvent.LATERAL_ACCELERATION, "ISO 11270: induced lateral acceleration "
                   "over the limit in the assistance's direction, measured 3.4 m/s^2"), 2.1)
    tail = c.events_summary().split(": ", 1)[1]
    assert tail.endswith("assistance's...") and len(tail) <= 80, tail
    # a simulator restart, whatever the kind the adapter uses, is warned at once and invalidates
    c.on_event(_ev(safety_pb2.SafetyEvent.STALE_INPUT, "simulator restarted: sequence went back to 1"), 2.5)
    c.on_alive("assistance", False, 2.6)
    c.on_driver(2.6)
    out = c.tick(2.6)
    assert any(ln.startswith("WARNING: restart reported by udp-adapter") for ln in out)
    assert any(ln.startswith("WARNING: assistance is gone") for ln in out)
    assert len(c.invalid) == 2
    c.on_alive("assistance", True, 3.0)
    assert any("assistance is back" in ln for ln in c.tick(3.0))


# ---- the session command against a real router ------------------------------------------------
class FakeRig:
    """Router, plus this test's own session publishing driver input (100 Hz, switchable), live
    indicators, and an ``assistance`` liveliness token; collects session control."""

    def __init__(self, tmp_path, rig="runner"):
        from schemas import driver_pb2, metrics_pb2, session_pb2
        from services.bus import keys
        from services.bus.config import open_session
        from services.bus.liveliness import declare_alive
        from services.runtime.router import spawn_router
        from services.bus.typed import TypedPublisher, TypedSubscriber

        self.rig = rig
        self.router = spawn_router(rig=rig)
        self.s = open_session(self.router.endpoint)
        self.got = []
        self.sub = TypedSubscriber(self.s, keys.session_control(rig), session_pb2.SessionControl,
                                   lambda m, k, n: self.got.append(m))
        self.drv = TypedPublisher(self.s, keys.driver_input(rig), driver_pb2.DriverInput, sender="udp-adapter")
        self.live = TypedPublisher(self.s, keys.metrics_live(rig), metrics_pb2.MetricsLive, sender="metrics")
        self.token = declare_alive(self.s, rig, "assistance")
        self.driving = threading.Event()
        self.driving.set()
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._feed, daemon=True)
        self.th.start()
        self.plan = tmp_path / "two.toml"
        self.plan.write_text(TWO)
        self.out = tmp_path / "rec"
        self.profile = tmp_path / "lab.toml"
        self.profile.write_text(
            f'[profile]\nrig = "{rig}"\n[router]\nembedded = false\nendpoint = "{self.router.endpoint}"\n'
            f'[run]\ntorque_cap = 3.0\n[adapter]\nchannel_map = "{REPO / "deploy" / "udp_channels.toml"}"\n'
            f'[session]\nplan = "{self.plan}"\nout = "{self.out}"\nwait_for = ["assistance"]\n')

    def _feed(self):
        from schemas import driver_pb2, metrics_pb2

        k = 0
        while not self.stop.wait(0.01):
            if self.driving.is_set():
                self.drv.put(driver_pb2.DriverInput(torque=0.1), sim_time=k * 0.01)
            k += 1
            if k % 10 == 0:   # the last second of the fed simulated time (a fixed [0, 5] s window lay
                # before the trial whenever the session started more than 2.5 s after the rig, as
                # under load, and the console rightly never showed it)
                self.live.put(metrics_pb2.MetricsLive(indicators=metrics_pb2.Indicators(t_co=0.625, p_m=float("nan")),
                                                      window_start=max(0.0, k * 0.01 - 1.0), window_end=k * 0.01))

    def session(self, *extra, **kw):
        cmd = [sys.executable, "-m", "services.cli", "session", "--participant", "P01", "--profile",
               str(self.profile), "--summary-wait", "0", "--operator", "tester", *extra]
        return cmd

    def close(self):
        self.stop.set()
        self.th.join()
        if self.token is not None:
            self.token.undeclare()
        self.sub.undeclare()
        self.s.close()
        self.router.stop()


def _env():
    return {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.fixture
def rig(tmp_path):
    r = FakeRig(tmp_path)
    yield r
    r.close()


def _progress(rig):
    return json.loads((rig.out / "P01_two_progress.json").read_text())


@pytest.mark.slow
def test_next_runs_the_plan_in_order_with_settings_metadata_and_progress(rig):
    from schemas import session_pb2
    from services.recorder.reader import attachments, iter_messages, metadata

    C = session_pb2.SessionControl
    p = subprocess.run(rig.session("--next", "--duration", "1.5"), capture_output=True, text=True, timeout=90,
                       cwd=REPO, env=_env(), stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "trial started: participant P01, condition manual, assistance off (0 N m), trial 1" in p.stdout
    assert "T_co 0.62" in p.stdout and "P_m n/a" in p.stdout          # NaN indicators shown, not dropped
    assert "STOP_TRIAL recorded" in p.stdout and "ecopilot-recorder finished" in p.stdout
    assert "next: trial 2 (shared50)" in p.stdout
    # out of order / wrong condition: refused without --force
    bad = subprocess.run(rig.session("--condition", "manual", "--trial", "1"), capture_output=True, text=True,
                         timeout=60, cwd=REPO, env=_env(), stdin=subprocess.DEVNULL)
    assert bad.returncode == 2 and "trial 1 of P01 is done already" in bad.stderr and "--force" in bad.stderr
    p2 = subprocess.run(rig.session("--next", "--duration", "1.5"), capture_output=True, text=True, timeout=90,
                        cwd=REPO, env=_env(), stdin=subprocess.DEVNULL)
    assert p2.returncode == 0, p2.stdout + p2.stderr
    assert "condition shared50, assistance on, sharing 0.5, torque scale 0.5, trial 2" in p2.stdout
    done = subprocess.run(rig.session("--next"), capture_output=True, text=True, timeout=60, cwd=REPO, env=_env(),
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 2 and "has done all 2 trials" in done.stderr

    starts = [m for m in rig.got if m.command == C.START_TRIAL]
    assert [(m.condition, m.trial, m.settings.assistance, m.settings.torque_scale) for m in starts] == [
        ("manual", 1, False, 0.0), ("shared50", 2, True, 0.5)]
    prog = _progress(rig)
    assert [(e["trial"], e["status"]) for e in prog["trials"]] == [(1, "done"), (2, "done")]
    path = Path(prog["trials"][1]["path"])
    assert path.is_file() and rig.out in path.parents and "shared50" in path.name
    meta = metadata(path)
    starts_meta = [v for v in meta.values() if v.get("command") == "START_TRIAL"]
    assert len(starts_meta) == 1 and json.loads(starts_meta[0]["settings"])["torque_scale"] == 0.5
    assert starts_meta[0]["operator_note"] == "" and starts_meta[0]["session_software_version"]   # own keys
    stops = [v for v in meta.values() if v.get("command") == "STOP_TRIAL"]
    assert len(stops) == 1 and "valid=true" in stops[0]["operator_note"]
    att = attachments(path)
    names = {Path(n).name for n in att}
    assert {"lab.toml", "two.toml", "udp_channels.toml"} <= names
    trial_doc = json.loads(next(v for n, v in att.items() if n.endswith(".trial.json")))
    assert trial_doc["settings"]["scale"] == 0.5 and trial_doc["software_version"]
    assert trial_doc["git_commit"] != "" and trial_doc["channel_map"].endswith("udp_channels.toml")
    recs = [r.message for r in iter_messages(path) if r.topic.endswith("session/control")]
    assert [m.command for m in recs if m.command != C.NOTE] == [C.START_TRIAL, C.STOP_TRIAL]
    assert recs[[m.command for m in recs].index(C.START_TRIAL)].settings.sharing == 0.5


@pytest.mark.slow
@pytest.mark.realtime
def test_ctrl_c_of_the_process_group_stops_the_trial_cleanly(rig):
    """SIGINT to every process of the group (the terminal's Ctrl-C): STOP_TRIAL recorded and
    confirmed, the file finished, the trial marked interrupted and run again by --next."""
    from schemas import session_pb2
    from services.recorder.reader import iter_messages

    C = session_pb2.SessionControl
    # no terminal at all: stdin closed (sh execs the session with fd 0 closed), own process group
    proc = subprocess.Popen(["sh", "-c", 'exec "$@" 0<&-', "sh", *rig.session("--next", "--duration", "60")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=_env(),
                            start_new_session=True)
    lines = []
    started = threading.Event()

    def read():
        for ln in proc.stdout:
            lines.append(ln)
            if ln.startswith("trial started"):
                started.set()

    th = threading.Thread(target=read, daemon=True)
    th.start()
    assert started.wait(60), "".join(lines)
    t_sig = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)          # every process of the group, like a terminal
    rc = proc.wait(30)
    took = time.monotonic() - t_sig
    th.join(5)
    out = "".join(lines)
    assert rc == 128 + signal.SIGINT, out + proc.stderr.read()
    assert "SIGINT: stopping the trial" in out and "STOP_TRIAL recorded" in out, out
    assert "ecopilot-recorder finished" in out and "did not confirm" not in out, out
    assert took < 8.0, f"stop took {took:.1f} s"
    print(f"\nCtrl-C of the process group -> session exited (STOP_TRIAL recorded, file finished) in {took:.2f} s")
    prog = _progress(rig)
    assert [(e["trial"], e["status"], e["ended_by"]) for e in prog["trials"]] == [(1, "interrupted", "SIGINT")]
    path = Path(prog["trials"][0]["path"])
    recs = [r.message for r in iter_messages(path) if r.topic.endswith("session/control")]
    assert [m.command for m in recs if m.command != C.NOTE] == [C.START_TRIAL, C.STOP_TRIAL]
    assert "ended_by=SIGINT" in recs[-1].operator_note


@pytest.mark.slow
@pytest.mark.realtime
def test_driver_input_stopping_is_warned_recorded_and_not_rc0(rig):
    from services.recorder.reader import metadata

    proc = subprocess.Popen(rig.session("--next", "--duration", "4"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env=_env(), stdin=subprocess.DEVNULL)
    lines = []
    seen = {}

    def read():
        for ln in proc.stdout:
            lines.append(ln)
            for key in ("trial started", "WARNING: driver input stopped", "WARNING: restart reported",
                        "WARNING: assistance is gone"):
                if ln.startswith(key) and key not in seen:
                    seen[key] = time.monotonic()

    th = threading.Thread(target=read, daemon=True)
    th.start()
    deadline = time.monotonic() + 60
    while "trial started" not in seen and time.monotonic() < deadline:
        time.sleep(0.01)
    # wait until the session saw input (its status line), then the simulator stops sending
    while not any(ln.startswith("[") for ln in lines) and time.monotonic() < deadline:
        time.sleep(0.01)
    rig.driving.clear()
    t_stop = time.monotonic()
    # the adapter reports a simulator restart (kind/reason matched generically); the assistance goes
    from schemas import safety_pb2
    from services.bus import keys
    from services.bus.typed import TypedPublisher

    evp = TypedPublisher(rig.s, keys.safety_event(rig.rig), safety_pb2.SafetyEvent, sender="udp-adapter")
    t_ev = time.monotonic()
    evp.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.STALE_INPUT, source="udp",
                                   reason="simulator restarted (sequence went back to 1)"))
    rig.token.undeclare()
    rig.token = None
    t_gone = time.monotonic()
    rc = proc.wait(60)
    th.join(5)
    out = "".join(lines)
    assert rc == 3, out + proc.stderr.read()
    assert "WARNING: driver input stopped" in seen, out
    assert seen["WARNING: driver input stopped"] - t_stop < 1.0, out
    print(f"\ndriver input stopped -> console warning after {seen['WARNING: driver input stopped'] - t_stop:.2f} s")
    invalid = [ln for ln in lines if ln.startswith("WARNING: trial INVALID: ")]
    assert len(invalid) == 1 and "driver input stopped" in invalid[0] and "restart reported" in invalid[0], out
    assert seen["WARNING: restart reported"] - t_ev < 1.0 and seen["WARNING: assistance is gone"] - t_gone < 1.0, out
    prog = _progress(rig)
    assert prog["trials"][0]["status"] == "invalid" and not prog["trials"][0]["valid"]
    stops = [v for v in metadata(Path(prog["trials"][0]["path"])).values() if v.get("command") == "STOP_TRIAL"]
    assert "valid=false" in stops[0]["operator_note"] and "driver input stopped" in stops[0]["operator_note"]


# ---- the sharing level changes the authority (distributed sim run, the real assistance node) ---------
@pytest.mark.slow
def test_p_m_rises_with_the_sharing_level_and_manual_applies_zero(tmp_path):
    """The assistance node given each condition (``--condition-file``, the same settings object
    START_TRIAL carries) in a lockstep sim run with the virtual driver: P_m of the trial summary
    rises 25 < 50 < 75, and the manual condition applies exactly 0.0 at every step."""
    from services.runtime.harness import RunHarness
    from services.runtime.profile import RunProfile

    run = RunProfile(rig="sharing", duration=8.0, law="shared", torque_cap=10.0, remnant_rms=0.0,
                     wait_for=("driver", "assistance", "metrics", "tester"))   # tester: the collector is up
    n = run.steps()
    p_m = {}
    for name, table in (("manual", {"assistance": False}), ("shared25", {"sharing": 0.25}),
                        ("shared50", {"sharing": 0.5}), ("shared75", {"sharing": 0.75}),
                        ("capped", {"sharing": 1.0, "torque_cap": 0.05})):
        d = tmp_path / name
        d.mkdir()
        f = d / "condition.json"
        f.write_text(json.dumps({"name": name, **table}))
        r = RunHarness(d, run, ["metrics", "assistance", "driver", "vehicle"], recorder=False,
                       extra_args={"assistance": ["--condition-file", str(f)]})
        try:
            assert r.col.wait_trial(180), f"{name}: no trial summary"
            arr = r.col.arrays(n)
            p_m[name] = r.col.trial.indicators.p_m
            if name == "manual":
                assert all(x == 0.0 for x in arr["assist_torque"]), max(abs(arr["assist_torque"]))
            elif name == "capped":     # the condition's cap holds, and the run reached it
                a = abs(arr["assist_torque"])
                assert a.max() <= 0.05 + 1e-12 and (a >= 0.05 - 1e-9).mean() > 0.05, (a.max(), (a >= 0.0499).mean())
            else:
                assert abs(arr["assist_torque"]).max() > 0.05
        finally:
            r.close()
    print(f"\nP_m by condition: {p_m}")
    assert p_m["manual"] == 0.0
    assert 0.0 < p_m["shared25"] < p_m["shared50"] < p_m["shared75"], p_m


@pytest.mark.slow
@pytest.mark.realtime
def test_a_killed_session_leaves_a_finished_file_and_next_resumes(rig):
    """SIGKILL the session mid-trial: its recorder (own process session) gets SIGTERM from the
    kernel (parent-death signal) and finishes the file; the progress file says ``running``, and
    the next ``--next`` reports it and runs the same trial again, in a new file."""
    from services.recorder.reader import iter_messages

    proc = subprocess.Popen(rig.session("--next", "--duration", "60"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO, env=_env(), stdin=subprocess.DEVNULL)
    started = threading.Event()

    def read():
        for ln in proc.stdout:
            if ln.startswith("trial started"):
                started.set()

    threading.Thread(target=read, daemon=True).start()
    assert started.wait(60)
    prog = _progress(rig)
    assert [e["status"] for e in prog["trials"]] == ["running"]
    first = Path(prog["trials"][0]["path"])
    proc.kill()
    proc.wait(10)
    # the recorder finishes the file on its own: the MCAP reader reads it to the end (summary written)
    _deadline = time.monotonic() + 30
    while True:
        try:
            n = sum(1 for _ in iter_messages(first))
            break
        except Exception as exc:
            if time.monotonic() > _deadline:   # what the recorder said and whether it runs: the diagnosis
                log = first.with_name(first.stem + ".recorder.log")
                ps = subprocess.run(["ps", "-o", "pid,stat,etime,args", "-C", "python3", "-C", "python"],
                                    capture_output=True, text=True).stdout
                pids = subprocess.run(["pgrep", "-f", "--", f"--path {first}"], capture_output=True,
                                      text=True).stdout.split()
                spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
                for pid in pids:   # where its threads are (py-spy, when installed: a diagnosis tool only)
                    if Path(spy).is_file():
                        ps += subprocess.run([spy, "dump", "--pid", pid], capture_output=True, text=True,
                                             timeout=30).stdout[-6000:]
                raise AssertionError(f"{exc}\nrecorder log:\n{log.read_text()[-3000:] if log.is_file() else '(none)'}"
                                     f"\nps:\n{ps[-3000:]}") from None
            time.sleep(0.1)
    assert n > 0
    # and it exits on its own (pgrep's pattern after "--": it starts with a dash)
    gone = time.monotonic() + 10
    while subprocess.run(["pgrep", "-f", "--", f"--path {first}"], capture_output=True).returncode == 0:
        if time.monotonic() > gone:
            subprocess.run(["pkill", "-KILL", "-f", "--", f"--path {first}"], check=False)
            raise AssertionError("the killed session's recorder finished its file but did not exit within 10 s")
        time.sleep(0.1)
    p = subprocess.run(rig.session("--next", "--duration", "1"), capture_output=True, text=True, timeout=90, cwd=REPO,
                       env=_env(), stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "note: trial 1 (manual) was left running by a session that ended without finishing it" in p.stdout
    prog = _progress(rig)
    assert [(e["trial"], e["status"]) for e in prog["trials"]] == [(1, "interrupted"), (1, "done")]
    assert Path(prog["trials"][1]["path"]) != first and first.is_file()


# ---- a personal condition: the participant's own design, from their identified practice -------------
PRACTICE = """
[plan]
name = "practice"
counterbalance = "none"
trial_duration = 10.0
[practice]
trials = 1
condition = "manual"
duration = 40.0
[[condition]]
name = "manual"
assistance = false
"""

PERSONAL = """
[plan]
name = "personal"
counterbalance = "none"
trial_duration = 2.0
[[condition]]
name = "personal50"
sharing = 0.5
gains = "personal"
[[condition]]
name = "manual"
assistance = false
"""


@pytest.mark.slow
def test_next_runs_a_personal_condition_with_the_participants_identified_design(rig, tmp_path):
    """A ``gains = "personal"`` condition, live: refused in one line (participant, condition, the
    command to run) before anything starts while P01 has no design; then P01's practice is
    simulated, indexed, identified and designed (the study room) in the recordings folder, and
    ``session --next`` sends that design file and its SHA-256 with START_TRIAL, attaches it and
    records it (file, digest, provenance) in the trial metadata."""
    import hashlib

    from schemas import session_pb2
    from services.recorder.reader import attachments, metadata
    from services.study.batch import identify_catalogue
    from services.study.catalog import connect, index
    from services.study.personal import design_personal
    from services.study.virtual import simulate_study

    C = session_pb2.SessionControl
    plan = tmp_path / "personal.toml"
    plan.write_text(PERSONAL)
    cmd = rig.session("--next", "--plan", str(plan), "--duration", "1.5")
    bad = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO, env=_env(),
                         stdin=subprocess.DEVNULL)
    assert bad.returncode == 2, bad.stdout + bad.stderr
    err = bad.stderr.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert "participant P01, condition personal50" in err and "ecopilot study design" in err, err
    assert not (rig.out / "P01_personal_progress.json").exists() and not list(rig.out.rglob("*personal50*"))
    assert [m for m in rig.got if m.command == C.START_TRIAL] == []

    (tmp_path / "practice.toml").write_text(PRACTICE)
    simulate_study(tmp_path / "practice.toml", 1, rig.out, practice_duration=40.0)
    db = tmp_path / "study.duckdb"
    index(rig.out, db)
    identify_catalogue(db, orders="2", starts=2)
    con = connect(db)
    try:
        design = design_personal(con, "P01", "practice", rig.out)
    finally:
        con.close()
    gains = Path(design["gains_file"])
    assert design["accepted"] and gains == rig.out / "personal" / "P01.gains.json"
    sha = hashlib.sha256(gains.read_bytes()).hexdigest()

    p = subprocess.run(cmd, capture_output=True, text=True, timeout=90, cwd=REPO, env=_env(),
                       stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "condition personal50, assistance on, sharing 0.5, torque scale 1, law shared, alpha_ant 0.5, " \
           "gains P01.gains.json, trial 1" in p.stdout, p.stdout
    starts = [m for m in rig.got if m.command == C.START_TRIAL]
    assert len(starts) == 1
    st = starts[0].settings
    assert (st.gains, st.gains_sha256, st.law, st.alpha_ant, st.sharing) == (str(gains.resolve()), sha, "shared",
                                                                             0.5, 0.5)
    path = Path(_progress_of(rig, "personal")["trials"][0]["path"])
    att = attachments(path)
    assert att[next(n for n in att if n.endswith("P01.gains.json"))] == gains.read_bytes()
    doc = json.loads(next(v for n, v in att.items() if n.endswith(".trial.json")))
    assert doc["gains"] == str(gains.resolve()) and doc["gains_sha256"] == sha
    per = doc["personal"]
    assert (per["design_file"], per["design_sha256"], per["participant"], per["from"]) == (
        str(gains.resolve()), sha, "P01", "practice")
    assert per["model"] == design["model"] and per["recording"] == design["recording"] and per["accepted"]
    start = next(v for v in metadata(path).values() if v.get("command") == "START_TRIAL")
    assert json.loads(start["settings"])["gains_sha256"] == sha


def _progress_of(rig, plan_name):
    return json.loads((rig.out / f"P01_{plan_name}_progress.json").read_text())


def test_the_trial_summary_shown_is_this_trials():
    """A metrics service restarted before the trial summarises what it saw before; the console
    printed that summary (all zeros) as the trial's (newcomer trial)."""
    from schemas import metrics_pb2
    from services.session.console import trial_summary

    other = metrics_pb2.TrialSummary(participant="", condition="", trial=0, samples=10)
    ours = metrics_pb2.TrialSummary(participant="P07", condition="shared75", trial=4, samples=9000)
    prev = metrics_pb2.TrialSummary(participant="P07", condition="shared50", trial=3, samples=4500)
    assert trial_summary([prev, ours, other], "P07", "shared75", 4) is ours
    assert trial_summary([prev, other], "P07", "shared75", 4) is None


def test_live_windows_before_the_trial_are_not_shown_as_the_trials():
    from schemas import metrics_pb2
    from services.session.console import OperatorConsole, trial_window

    rest = metrics_pb2.MetricsLive(window_start=15.0, window_end=20.0)     # the rest before START at 21 s
    first = metrics_pb2.MetricsLive(window_start=20.0, window_end=25.0)    # 4 of its 5 s in the trial
    assert trial_window([rest], 21.0) is None
    assert trial_window([rest, first], 21.0) is first
    assert trial_window([rest], None) is rest
    line = OperatorConsole(0.0).status(6.0, 45.0, first, t_start=21.0)
    assert "[0-4 s]" in line, line


def test_safety_event_times_say_their_time_base_and_events_after_the_end_say_so():
    """The summary's latest event is timed in trial time on the session's clock; an event received
    after the STOP_TRIAL is timed from the trial's end, not as a time past the duration."""
    from schemas import safety_pb2
    from services.session.console import OperatorConsole

    c = OperatorConsole(100.0)
    c.on_event(_ev(safety_pb2.SafetyEvent.TORQUE_LIMIT, "cap"), 112.3)
    assert "latest TORQUE_LIMIT from udp-adapter at 12.3 s into the trial (received, session clock): cap" in \
        c.events_summary(), c.events_summary()
    c.end(160.0)
    c.on_event(_ev(safety_pb2.SafetyEvent.STALE_INPUT, "late"), 160.4)
    assert "at 0.4 s after the trial's end (received, session clock): late" in c.events_summary()
