"""Session bus client (:mod:`services.session.client`): the recorder's confirmation lines, the
recorder process follower, the START/STOP_TRIAL messages, and the zenoh wiring on a real router."""

from __future__ import annotations

import json
import sys
import threading
import time

import pytest

from services.errors import InputError
from services.session.client import (SENDER, Recorder, TrialBus, parse_ack, recorder_args, start_control, stop_note,
                                     trial_status)
from services.session.conditions import from_message, parse_condition

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

SOFTWARE = {"software_version": "9.9", "git_commit": "abc123"}

#: a stand-in recorder speaking the real one's protocol: ready, one confirmation per stdin-free
#: step, a partial last line, ``finished`` on SIGTERM
FAKE = r"""
import signal, sys, time
done = []
signal.signal(signal.SIGTERM, lambda *a: done.append(1))
print("ecopilot-recorder ready path=x.mcap args=" + " ".join(sys.argv[1:]), flush=True)
print("ecopilot-recorder recorded session_control seq=1 sender=session command=NOTE", flush=True)
print("ecopilot-recorder recorded session_control seq=2 sender=other command=NOTE", flush=True)
sys.stdout.write("ecopilot-recorder recorded session_control seq=3 ")   # no newline yet: not an ack
sys.stdout.flush()
while not done:
    time.sleep(0.01)
print("sender=session command=STOP_TRIAL", flush=True)
print("ecopilot-recorder finished path=x.mcap messages=3", flush=True)
"""


def test_parse_ack_reads_the_recorders_confirmation_only():
    assert parse_ack("ecopilot-recorder recorded session_control seq=12 sender=session command=START_TRIAL") == (
        12, "session")
    assert parse_ack("ecopilot-recorder ready path=x.mcap") is None
    assert parse_ack("ecopilot-recorder recorded session_control seq=x sender=session command=NOTE") is None
    assert parse_ack("note: ecopilot-recorder recorded session_control seq=1 sender=session ") is None


def test_recorder_follows_its_log_acks_and_finished_line(tmp_path):
    rec = Recorder(["--path", "x.mcap"], tmp_path / "r.log", command=[sys.executable, "-c", FAKE])
    try:
        assert rec.wait_ready(30).endswith("args=--path x.mcap")
        assert rec.wait_ack(1, SENDER, 30)
        assert (2, "other") in rec.acks and not rec.wait_ack(2, SENDER, 0.2)
        assert not rec.wait_ack(3, SENDER, 0.2)      # the line is not complete: not confirmed
        assert rec.alive()
    finally:
        fin = rec.stop()
    assert fin == "ecopilot-recorder finished path=x.mcap messages=3"
    assert not rec.alive() and rec.eof
    assert (3, "session") in rec.acks                   # completed before the end of file
    assert (tmp_path / "r.log").read_text().count("\n") == 5


def test_recorder_that_dies_is_seen_at_once(tmp_path):
    rec = Recorder([], tmp_path / "r.log", command=[sys.executable, "-c", "print('boom'); raise SystemExit(3)"])
    t = time.monotonic()
    assert rec.wait_ready(30) is None and time.monotonic() - t < 20     # end of file, not the timeout
    assert not rec.wait_ack(1, SENDER, 30)
    assert rec.stop() == "recorder exited with 3" and rec.lines == ["boom"]


def test_recorder_args_attach_each_file_once_in_order():
    cmd = recorder_args(rig="lab", router="tcp/127.0.0.1:7447", participant="P07", condition="shared50", trial=3,
                        path="rec/P07.mcap", note="", attach=["a.toml", "b.toml", "a.toml"])
    assert cmd[:cmd.index("--attach")] == ["--rig", "lab", "--router", "tcp/127.0.0.1:7447", "--name", "recorder-P07",
                                           "--path", "rec/P07.mcap", "--participant", "P07", "--condition",
                                           "shared50", "--trial", "3", "--note", ""]
    assert cmd[cmd.index("--attach"):] == ["--attach", "a.toml", "--attach", "b.toml"]


def test_start_trial_carries_settings_and_software_in_their_fields_not_the_note():
    from schemas import session_pb2

    s = parse_condition({"sharing": 0.25, "torque_cap": 2.0}).resolved()
    m = start_control(participant="P07", condition="c", trial=2, note="hello", settings=s, software=SOFTWARE)
    assert m.command == session_pb2.SessionControl.START_TRIAL and (m.participant, m.trial) == ("P07", 2)
    assert from_message(m.settings) == s
    # the operator's note is the operator's words; the software is in its own fields
    assert m.operator_note == "hello" and (m.software_version, m.git_commit) == ("9.9", "abc123")
    bare = start_control(participant="P07", condition="c", trial=2, note="", settings=None, software=SOFTWARE)
    assert not bare.HasField("settings") and bare.operator_note == "" and bare.software_version == "9.9"


def test_stop_note_and_status():
    assert stop_note("duration", []) == "ended_by=duration valid=true"
    assert stop_note("operator", ["a", "b"]) == 'ended_by=operator valid=false invalid="a; b"'
    assert [trial_status(True, e) for e in ("duration", "operator", "SIGINT")] == ["done", "done", "interrupted"]
    assert trial_status(False, "duration") == trial_status(False, "SIGTERM") == "invalid"


class _Console:
    def __init__(self):
        self.events, self.drivers = [], []

    def on_event(self, m, t):
        self.events.append((m.reason, t))

    def on_driver(self, t):
        self.drivers.append(t)

    def on_alive(self, name, up, t):
        pass


def _until(pred, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)


@pytest.mark.slow
def test_trial_bus_on_a_real_router():
    from schemas import driver_pb2, metrics_pb2, safety_pb2, session_pb2
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import declare_alive, wait_matching
    from services.runtime.router import spawn_router
    from services.bus.typed import TypedPublisher, TypedSubscriber

    rig = "sessclienttest"
    router = spawn_router(rig=rig)
    other = open_session(router.endpoint)
    bus = TrialBus(router.endpoint, rig)
    try:
        stop = threading.Event()
        # no listener yet: waiting for one times out with the key named
        with pytest.raises(InputError, match="nobody listens on .*session/control"):
            bus.wait_listener(0.3, stop)
        # nobody subscribes to the e-stop: the operator is told so
        assert "WARNING: nobody subscribes" in bus.safety(True, "op")
        ctl, cmds = [], []
        subs = [TypedSubscriber(other, keys.session_control(rig), session_pb2.SessionControl,
                                lambda m, k, n: ctl.append(m)),
                TypedSubscriber(other, keys.safety_command(rig), safety_pb2.SafetyCommand,
                                lambda m, k, n: cmds.append(m))]
        bus.wait_listener(30, stop)
        assert bus.note(participant="P07", condition="c", trial=1, text="hi") == 1
        assert bus.stop(participant="P07", condition="c", trial=1, note=stop_note("duration", [])) == 2
        _until(lambda: len(ctl) == 2)
        assert [(m.command, m.operator_note, m.header.sender) for m in ctl] == [
            (session_pb2.SessionControl.NOTE, "hi", SENDER),
            (session_pb2.SessionControl.STOP_TRIAL, "ended_by=duration valid=true", SENDER)]
        _until(lambda: bus._cmd.matching)
        assert bus.safety(False, "op") == "emergency stop release sent"
        _until(lambda: len(cmds) == 1)
        assert cmds[0].command == safety_pb2.SafetyCommand.RELEASE and cmds[0].operator == "op"
        # events before the console are kept and replayed; driver input only once attached
        ev = TypedPublisher(other, keys.safety_event(rig), safety_pb2.SafetyEvent, sender="adapter")
        live = TypedPublisher(other, keys.metrics_live(rig), metrics_pb2.MetricsLive, sender="metrics")
        drv = TypedPublisher(other, keys.driver_input(rig), driver_pb2.DriverInput, sender="adapter")
        for p in (ev, live, drv):
            wait_matching(p, 30)
        ev.put(safety_pb2.SafetyEvent(reason="early"))
        live.put(metrics_pb2.MetricsLive(indicators=metrics_pb2.Indicators(p_c=0.5)))
        _until(lambda: bus._early and bus.live)
        con = _Console()
        bus.attach(con, 123.0)
        assert con.events == [("early", 123.0)] and bus.live[-1].indicators.p_c == 0.5
        ev.put(safety_pb2.SafetyEvent(reason="late"))
        drv.put(driver_pb2.DriverInput(torque=0.1))
        _until(lambda: len(con.events) == 2 and con.drivers)
        assert con.events[1][0] == "late"
        # the liveliness wait returns once the service is alive and stops on the event
        token = declare_alive(other, rig, "assistance")
        bus.wait_for(["assistance"], 30, stop)
        stop.set()
        with pytest.raises(KeyboardInterrupt):
            bus.wait_for(["nobody"], 30, stop)
        token.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        bus.close()
        other.close()
        router.stop()


class _Rec:
    """A recorder as the watcher sees it: alive or not, and what its queryable says it records."""

    def __init__(self, remote: bool):
        self.up, self.now_path, self.name, self.host, self.path = True, "P1/a.mcap", "recorder", "recording", "P1/a.mcap"
        self.remote = remote

    def alive(self):
        return self.up

    def current_path(self):
        return self.now_path

    def exit_text(self):
        return "exited with -9"

    acks: dict = {}
    answered_at = float("-inf")

    def refresh(self):   # the real one asks without waiting; this one's answer is there at once
        self.answered_at = float("inf")


def test_a_remote_recorder_cut_off_and_back_still_recording_keeps_the_trial_valid():
    """A recording host cut off for 1.3 s (its recorder service's liveliness gone, then back,
    still recording the trial): warned, then told how long and where it records; the trial stays
    valid and the outage is kept. Not back by the trial's end, or back without the trial: invalid.
    A local recorder process that exits: invalid at once (its file ends there)."""
    from services.session.client import RecorderWatch

    rec = _Rec(remote=True)
    w = RecorderWatch(rec, remote=True, t0=100.0)
    assert w.tick(100.5) == []
    rec.up = False
    (line,) = w.tick(101.0)
    assert line.startswith("WARNING: recorder service 'recorder' on host recording unreachable") and w.invalid is None
    assert w.tick(101.5) == []                                   # once
    rec.up, rec.now_path = True, "P1/a-part2.mcap"               # restarted meanwhile: a later part
    (line,) = w.tick(102.3)
    assert "back after 1.30 s" in line and "P1/a-part2.mcap" in line and "gap markers" in line
    assert w.invalid is None and w.outages == [(1.0, 2.3)] and w.end(110.0) is None

    rec = _Rec(remote=True)
    w = RecorderWatch(rec, remote=True, t0=0.0)
    rec.up = False
    w.tick(1.0)
    assert "unreachable since 1.0 s" in w.end(5.0) and w.invalid
    rec = _Rec(remote=True)
    w = RecorderWatch(rec, remote=True, t0=0.0)
    rec.up = False
    w.tick(1.0)
    rec.up, rec.now_path = True, None
    (line,) = w.tick(2.0)
    assert line.startswith("WARNING") and "not recording the trial" in w.invalid

    rec = _Rec(remote=False)
    w = RecorderWatch(rec, remote=False, t0=0.0)
    rec.up = False
    (line,) = w.tick(1.0)
    assert line == "WARNING: the trial recorder stopped (exited with -9): the file ends here"
    assert w.invalid == "trial recorder stopped (exited with -9)" and w.tick(2.0) == []


def test_a_remote_recorder_back_but_not_receiving_the_loop_invalidates_the_trial():
    """A recorder frozen past its lease came back answering, recording the trial, but never heard
    vehicle/state again (tests/test_recorder_parts.py, 4 of 14 runs before the recorder declared
    its subscriber again): the session called the trial valid. Now, 2 s after it is back, its
    counts of the step topics must have grown; a topic that did not is named and the trial is
    invalid. Counts that grew keep it valid; topics that are not step topics are not asked."""
    from services.session.client import RecorderWatch

    vs, di, ev = "ecopilot/r/vehicle/state", "ecopilot/r/driver/input", "ecopilot/r/safety/event"
    for grows, invalid in ((True, False), (False, True)):
        rec = _Rec(remote=True)
        rec.last_doc = {"path": "P1/a.mcap", "received": {vs: 100, di: 100, ev: 3}}
        w = RecorderWatch(rec, remote=True, t0=0.0)
        rec.up = False
        w.tick(1.0)
        rec.up = True
        (line,) = w.tick(2.3)
        assert "back after" in line
        rec.answered_at = float("-inf")   # the next answer comes only when asked
        assert w.tick(3.0) == [] and w.tick(4.0) == []          # before the check
        assert w.tick(4.4) == [] and rec.answered_at == float("inf")   # asked (once), answered
        rec.last_doc = {"path": "P1/a.mcap", "received": {vs: 500 if grows else 100, di: 500, ev: 3}}
        out = w.tick(4.5)
        if invalid:
            assert out == [f"WARNING: {w.invalid}"] and vs in w.invalid and di not in w.invalid, out
            assert "came back but recorded nothing of" in w.invalid
        else:
            assert out == [] and w.invalid is None and w.end(10.0) is None
        assert w.tick(5.5) == []                                  # checked once


def test_a_note_the_remote_recorder_never_confirmed_is_sent_again_once_it_answers():
    """A NOTE sent while the recording host is cut off never reaches its recorder (zenoh keeps
    nothing for a lost route): the watcher re-sends every note not confirmed after 1 s, once the
    recorder answers, marked as re-sent with its first time, until confirmed (at most 5 times)."""
    from services.session.client import RecorderWatch

    rec = _Rec(remote=True)
    rec.acks = {}
    sent: list[tuple[int, str]] = []

    def resend(text):
        sent.append((100 + len(sent), text))
        return sent[-1][0]

    w = RecorderWatch(rec, remote=True, t0=0.0, resend=resend)
    w.sent(1, "WARNING: driver input stopped", 2.0)     # lost: never confirmed
    w.sent(2, "a note that arrived", 2.1)
    rec.acks[(2, "session")] = {}
    assert w.tick(2.5) == [] and sent == []              # younger than 1 s: not yet
    rec.up = False
    w.tick(3.5)                                           # unreachable: nothing re-sent
    assert sent == []
    rec.up = True
    w.tick(4.0)
    assert [t for _, t in sent] == ["WARNING: driver input stopped (re-sent: first sent at 2.0 s into the trial)"]
    rec.acks[(100, "session")] = {}                       # the re-sent one is confirmed
    w.tick(6.0)
    assert len(sent) == 1 and w.pending() == []
    w.sent(3, "never confirmed", 7.0)
    for t in range(8, 30):
        w.tick(float(t))
    assert len(sent) == 1 + 5 and w.pending() == [(3, "never confirmed")]
