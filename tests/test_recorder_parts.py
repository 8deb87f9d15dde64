"""A trial recorder (``--trials``) SIGKILLed mid-trial and restarted by the launcher continues the
trial into its second part (services/recorder/parts.py); ``ecopilot rec info`` shows one trial.

Real parts: ``ecopilot up`` with the recorder service (restart on failure), a publisher of a
sequenced stream and the session's START/STOP_TRIAL in this process; readiness on the
recorder's own confirmations (its ``received`` queryable), never on sleeps.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from _proc import lines_of, spawn_python, stop, wait_for, wait_line

from schemas import session_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.typed import TypedPublisher

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

RIG = f"parts{os.getpid() % 10000}"


def _profile(tmp_path: Path, out: Path) -> Path:
    p = tmp_path / "rec.toml"
    p.write_text(f"""
[profile]
name = "rec"
rig = "{RIG}"
log_dir = "{tmp_path / 'logs'}"
ready_timeout = 30.0
stop_timeout = 5.0

[router]
embedded = true
listen = ["tcp/127.0.0.1:0"]
lease_ms = 1000

[[service]]
name = "recorder"
command = ["{{python}}", "-m", "services.recorder.node", "--rig", "{{rig}}", "--router", "{{router}}", "--trials",
           "--out", "{out}", "--host", "rec", "--flush-ms", "20"]
restart = "on-failure"
max_restarts = 3
restart_delay = 0.2
""")
    return p


def _launched_recorder(up) -> tuple[str, int]:
    """The router endpoint and the recorder's pid that ``ecopilot up`` reports, once all is up."""
    endpoint = wait_line(up, r"router ready on ").split("router ready on ")[1].split(" ")[0]
    pid = int(wait_line(up, r"\[launcher\] started recorder pid").split(" pid ")[1].split(":")[0])
    wait_line(up, r"services up")
    return endpoint, pid


def test_recorder_killed_mid_trial_continues_the_trial_in_part_two(tmp_path, capsys):
    from services.cli import main as cli_main
    from services.recorder.reader import metadata
    from services.recorder.tools import info
    from services.session.client import RemoteRecorder

    out = tmp_path / "rec"
    # the launcher's lines (stderr) and anything else on one stream, read by _proc's line reader
    up = spawn_python("-m", "services.cli", "up", "--profile", str(_profile(tmp_path, out)),
                      stderr=subprocess.STDOUT)

    def log() -> str:
        return lines_of(up).text()

    s = None
    stop_feed = threading.Event()
    try:
        endpoint, pid = _launched_recorder(up)
        s = open_session(endpoint)
        C = session_pb2.SessionControl
        ctl = TypedPublisher(s, keys.session_control(RIG), C, sender="session")
        vs = TypedPublisher(s, keys.vehicle_state(RIG), vehicle_pb2.VehicleState, sender="vehicle")
        rec = RemoteRecorder(s, RIG, "recorder")
        assert rec.wait_ready(30), log()
        ids = dict(participant="P09", condition="shared", trial=4)
        seq = ctl.put(C(command=C.NOTE, operator_note="handshake", **ids))
        while not rec.wait_ack(seq, "session", 0.25):      # until its subscription is routed
            seq = ctl.put(C(command=C.NOTE, operator_note="handshake", **ids))
        from services.session.client import start_control
        from services.session.conditions import parse_condition

        start = ctl.put(start_control(note="first try", settings=parse_condition({"sharing": 0.5}).resolved(),
                                      software={"software_version": "9.9", "git_commit": "abc123"}, **ids))
        assert rec.wait_ack(start, "session", 10)
        part1 = Path(rec.ack_path(start, "session"))

        def feed():   # a 500 Hz stream through the kill and the restart
            while not stop_feed.is_set():
                vs.put(vehicle_pb2.VehicleState(speed=18.0))
                time.sleep(0.002)

        def recorded(n: int, part2: bool = False):
            def pred():
                doc = rec._query() or {}
                if part2 and "_part2" not in str(doc.get("path")):
                    return None
                return doc.get("received", {}).get(keys.vehicle_state(RIG), 0) >= n
            return pred

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        # the kill lands mid-trial, once the recorder has confirmed a good part of the stream
        wait_for(recorded(200), 30, "the recorder recording the stream")
        os.kill(pid, signal.SIGKILL)
        wait_line(up, r"restarted recorder")
        wait_for(lambda: log().count("[launcher] recorder alive") >= 2, 30, "the restarted recorder alive")
        # the restarted recorder writes part 2 and records the stream again
        wait_for(recorded(200, part2=True), 30, "the restarted recorder recording part 2")
        stop_feed.set()
        th.join()
        stop_seq = ctl.put(C(command=C.STOP_TRIAL, operator_note="ended_by=test", **ids))
        assert rec.wait_ack(stop_seq, "session", 10)
        part2 = Path(rec.ack_path(stop_seq, "session"))
    finally:
        stop_feed.set()
        if s is not None:
            s.close()
        stop(up, timeout=30)
    assert up.returncode == 0, log()
    assert part2 == part1.with_name(part1.stem + "_part2.mcap"), (part1, part2)
    assert part1.name.endswith("_P09_shared_t04.mcap")
    # part 1: recovered in place (finished, readable), the torn bytes kept beside it
    assert part1.with_name(part1.name + ".torn").is_file()
    m1, m2 = metadata(part1), metadata(part2)
    assert m1["recovered"]["complete"] == "False"
    for m in (m1, m2):   # the same trial
        assert (m["session"]["participant"], m["session"]["condition"], m["session"]["trial"]) == ("P09", "shared", "4")
    assert m2["session"]["part"] == "2" and m2["part"]["previous_part"] == str(part1)
    # the START_TRIAL's fields in their own metadata keys: the operator's note is only the note
    sm = m1["session"]
    assert sm["operator_note"] == "first try" and sm["session_software_version"] == "9.9"
    assert sm["session_git_commit"] == "abc123" and json.loads(sm["settings"])["sharing"] == 0.5
    assert m2["part"]["previous_recovered"] == "True"
    # the restart is stated as a gap of the stream in part 2, continuing part 1's sequence numbers
    from services.recorder.reader import topic_arrays

    seq1 = [int(x) for x in topic_arrays(part1, "vehicle/state")["header.seq"]]
    seq2 = [int(x) for x in topic_arrays(part2, "vehicle/state")["header.seq"]]
    vgap = [v for k, v in sorted(m2.items(), key=lambda kv: kv[0]) if k.startswith("gap_")
            and v["topic"] == keys.vehicle_state(RIG)]
    vgap.sort(key=lambda v: int(v["first_log_ns_after"]))
    g = vgap[0]
    assert (int(g["last_seq_before"]), int(g["first_seq_after"])) == (max(seq1), min(seq2)), (g, seq1[-3:], seq2[:3])
    assert int(g["missing"]) == min(seq2) - max(seq1) - 1 >= 1 and float(g["silent_s"]) > 0.0
    assert int(g["last_log_ns_before"]) <= int(m2["part"]["previous_last_log_ns"])
    # every loss in part 2 is stated (the restart's and any of the re-routing after it)
    s2 = sorted(set(seq2) | {max(seq1)})
    assert sum(int(v["missing"]) for v in vgap) == sum(b - a - 1 for a, b in zip(s2, s2[1:]))
    assert "clock_offsets" in m2    # measured again for the part (no clock service here: none)
    # rec info on either part: one trial, START in part 1, STOP in part 2
    for p in (part1, part2):
        rep = info(p)
        assert [x["part"] for x in rep["parts"]] == [1, 2]
        (t,) = rep["trials_across_parts"]
        assert (t["trial"], t["participant"], t["condition"], t["stopped"], t["parts"]) == (4, "P09", "shared", True, [1, 2])
        assert 0.0 < t["lost_between_parts_s"] < t["duration_s"]
    assert cli_main(["rec", "info", str(part2)]) == 0
    text = capsys.readouterr().out
    assert "trial 4 P09/shared over parts 1+2" in text and "stopped" in text
    json.dumps(rep)   # JSON-ready


def test_a_one_file_recorder_resumes_only_its_own_run(tmp_path):
    """The state a one-file recorder (ecopilot up / demo, no --trials) leaves is continued only by the
    same command restarted by the same launcher: another command, another parent or a trial
    recorder starts afresh (services/recorder/parts.same_run)."""
    from services.recorder.parts import file_request, part_path, same_run

    req = file_request(str(tmp_path / "a.mcap"), "recordings", "demo", "none", "1")
    doc = {"mode": "file", "request": req, "ppid": 4242}
    assert same_run(doc, file_request(str(tmp_path / "a.mcap"), "recordings", "demo", "none", "1"), 4242)
    assert not same_run(doc, req, 4343)                                                   # another launcher
    assert not same_run(doc, file_request(str(tmp_path / "b.mcap"), "recordings", "demo", "none", "1"), 4242)
    assert not same_run(doc, None, 4242)                                                  # a trial recorder
    assert same_run({"ids": ["P09", "shared", 4, "session"]}, None, 1)                   # a trial's state (no mode)
    assert not same_run({"ids": ["P09", "shared", 4, "session"]}, req, 4242)
    # the next part's name: beside part 1, never over an existing file
    first = tmp_path / "2026-12-15T101010_demo_none_t01.mcap"
    assert part_path(first, 2).name == "2026-12-15T101010_demo_none_t01_part2.mcap"
    part_path(first, 2).write_bytes(b"x")
    assert part_path(first, 2).name == "2026-12-15T101010_demo_none_t01_part3.mcap"
    assert part_path(first.with_name(first.stem + "_part2.mcap"), 3).name.endswith("_t01_part3.mcap")


def test_a_session_keeps_its_trial_valid_through_an_outage_of_the_remote_recorder(tmp_path):
    """A lab's recording PC off the network for ~2.5 s mid-trial (here: its recorder service
    SIGSTOPped past its 1 s lease, so its liveliness goes, then SIGCONT): ``ecopilot session``
    with ``[session] recorder = "recorder"`` warns that it is unreachable, says when it is back
    and where it records, re-sends the notes it missed, and the trial ends valid (rc 0) with the
    outage in ``.trial.json``; the file states the gap in its markers and holds the re-sent notes."""
    from services.bus.liveliness import declare_alive
    from services.recorder.reader import iter_messages, metadata

    out = tmp_path / "rec"
    up = spawn_python("-m", "services.cli", "up", "--profile", str(_profile(tmp_path, out)), stderr=subprocess.STDOUT)
    s = sess = None
    stop_feed = threading.Event()
    try:
        endpoint, pid = _launched_recorder(up)
        s = open_session(endpoint)
        token = declare_alive(s, RIG, "assistance")   # the session watches for an assistance
        vs = TypedPublisher(s, keys.vehicle_state(RIG), vehicle_pb2.VehicleState, sender="vehicle")
        from schemas import driver_pb2

        di = TypedPublisher(s, keys.driver_input(RIG), driver_pb2.DriverInput, sender="driver")

        def feed():   # the loop's stream at 200 Hz: driver input keeps the trial valid
            k = 0
            while not stop_feed.is_set():
                vs.put(vehicle_pb2.VehicleState(speed=18.0, step=k))
                di.put(driver_pb2.DriverInput(torque=0.1))
                k += 1
                time.sleep(0.005)

        threading.Thread(target=feed, daemon=True).start()
        prof = tmp_path / "control.toml"
        prof.write_text(f'[profile]\nrig = "{RIG}"\n[router]\nembedded = false\nendpoint = "{endpoint}"\n'
                        f'[run]\nrig = "{RIG}"\n[session]\nrecorder = "recorder"\nout = "{tmp_path / "ctl"}"\n'
                        'wait_timeout = 30.0\n')
        sess = spawn_python("-m", "services.cli", "session", "--participant", "P3", "--condition", "cut",
                            "--trial", "1", "--profile", str(prof), "--duration", "10", "--summary-wait", "0",
                            stdin=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        rec_line = wait_line(sess, r"^recording .* on host rec ", 60)
        os.kill(pid, signal.SIGSTOP)
        try:
            wait_line(sess, r"WARNING: recorder service 'recorder' on host rec unreachable", 20)
            time.sleep(1.0)   # the outage's length (the phase, not a readiness wait)
        finally:
            os.kill(pid, signal.SIGCONT)
        back = wait_line(sess, r"recorder service 'recorder' on host rec back after", 30)
        assert sess.wait(60) == 0, lines_of(sess).text()
        token.undeclare()
    finally:
        stop_feed.set()
        if sess is not None and sess.poll() is None:
            stop(sess)
        if s is not None:
            s.close()
        stop(up, timeout=30)
    text = lines_of(sess).text()
    assert "INVALID" not in text and "STOP_TRIAL recorded" in text, text
    assert "never confirmed" not in text, text
    path = Path(rec_line.split(" (")[1].split(",")[0])   # the full path on the recording host
    assert path.is_file() and path.parent == out / "P3", rec_line
    doc = json.loads(next((tmp_path / "ctl").rglob("*.trial.json")).read_text())
    assert doc["valid"] is True and doc["recording_host"] == "rec" and len(doc["recorder_outages"]) == 1, doc
    lost, back_at = doc["recorder_outages"][0]
    assert 0.0 < lost < back_at < 10.0, doc
    # the file: finished, the gap stated, the warning sent during the outage there (re-sent)
    meta = metadata(path)
    gaps = [v for k, v in meta.items() if k.startswith("gap_") and v["topic"] == keys.vehicle_state(RIG)]
    # (a stopped process gets what its socket held at once when it resumes: counted, not timed as silence)
    missing = sum(int(g["missing"]) for g in gaps)
    assert missing >= 100, gaps    # >= 0.5 s of the 200 Hz stream, stated
    notes = [r.message.operator_note for r in iter_messages(path) if r.topic.endswith("session/control")]
    assert any("unreachable" in n and "(re-sent: first sent at" in n for n in notes), notes
    assert any("back after" in n for n in notes), notes
    print(f"\n{back.strip()}; outage {lost:.2f}-{back_at:.2f} s of the trial; {len(gaps)} vehicle/state gap "
          f"marker(s), {missing} missing")
