"""Recorder: MCAP core checked with mcap's own reader and an independent protobuf decoder,
torn-file recovery, the recorder process (SIGTERM finishes the file; SIGKILL loses <= 100 ms),
raw channel for garbage, reading back into numpy, replay."""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from schemas import assist_pb2, driver_pb2, session_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import wait_for_services, wait_matching
from services.runtime.router import spawn_router
from services.bus.typed import TypedPublisher, TypedSubscriber
from services.cli import main as cli_main
from services.errors import InputError
from services.recorder.reader import iter_messages, metadata, attachments, topic_arrays, topics
from services.recorder.recover import recover
from services.recorder.replay import parse_rate, replay
from services.recorder.writer import RecordingWriter, recording_path, sanitize

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

RIG = f"r{os.getpid()}"


def _state(seq: int, sender: str = "vehicle", stamp: int | None = None) -> vehicle_pb2.VehicleState:
    m = vehicle_pb2.VehicleState(slip_angle=0.01 * seq, lateral_offset_cg=0.1 * seq, speed=18.0, step=seq)
    m.header.seq, m.header.sender, m.header.sim_time = seq, sender, 0.01 * seq
    m.header.stamp_ns = stamp if stamp is not None else 1_700_000_000_000_000_000 + seq * 10_000_000
    return m


def _write_sample(path: Path, tmp_path: Path) -> dict:
    cfg = tmp_path / "config.toml"
    cfg.write_text('[run]\nspeed = 18.0\n')
    w = RecordingWriter(path, metadata={"participant": "P07", "condition": "shared", "trial": 3})
    sha = w.attach_file(cfg)
    key = f"ecopilot/{RIG}/vehicle/state"
    base = 1_700_000_000_000_000_000
    seqs = [1, 2, 3, 6, 7]  # 2 missing
    for s in seqs:
        w.write(key, _state(s).SerializeToString(), base + s * 10_000_000 + 123)
    w.write(key, b"\xff\xfegarbage", base + 999)
    w.write(f"ecopilot/{RIG}/not/in/table", b"opaque", base + 1000)
    d = driver_pb2.DriverInput(torque=2.5)
    d.header.seq, d.header.sender, d.header.stamp_ns = 1, "driver", base + 5
    w.write(f"ecopilot/{RIG}/driver/input", d.SerializeToString(), base + 7)
    stats = w.close()
    return {"sha": sha, "stats": stats, "seqs": seqs, "key": key, "base": base}


# ------------------------------------------------------------------ names
def test_recording_path_sanitised_and_never_overwrites(tmp_path):
    p = recording_path(tmp_path, "P 07/../x", "shared ctl", 3, date=dt.date(2026, 1, 2))
    assert p == tmp_path / "P-07-x" / "2026-01-02_P-07-x_shared-ctl_t03.mcap"
    p.parent.mkdir()
    p.write_bytes(b"x")
    p2 = recording_path(tmp_path, "P 07/../x", "shared ctl", 3, date=dt.date(2026, 1, 2))
    assert p2.name == "2026-01-02_P-07-x_shared-ctl_t03-2.mcap"
    with pytest.raises(InputError, match="never overwritten"):
        RecordingWriter(p)
    assert p.read_bytes() == b"x"
    with pytest.raises(InputError, match="participant"):
        sanitize("participant", "///")


def test_recording_path_is_the_one_scheme(tmp_path):
    """<out>/<participant>/<date>[T<HHMMSS>]_<participant>_<condition>_t<NN>[_part<K>].mcap"""
    d = dt.date(2026, 12, 15)
    assert recording_path(tmp_path, "P07", "shared50", "3", d) == tmp_path / "P07" / "2026-12-15_P07_shared50_t03.mcap"
    assert recording_path(tmp_path, "P07", "shared50", 12, d).name == "2026-12-15_P07_shared50_t12.mcap"
    assert recording_path(tmp_path, "P07", "shared50", 123, d).name == "2026-12-15_P07_shared50_t123.mcap"
    assert recording_path(tmp_path, "P07", "manual", "practice", d).name == "2026-12-15_P07_manual_tpractice.mcap"
    assert recording_path(tmp_path, "demo", "shared_tuned", 1, d, time_of_day=dt.time(9, 5, 7)).name == \
        "2026-12-15T090507_demo_shared-tuned_t01.mcap"
    assert recording_path(tmp_path, "P07", "c", 3, d, part=2).name == "2026-12-15_P07_c_t03_part2.mcap"
    assert recording_path(tmp_path, "P07", "c", 3, d, part=1).name == "2026-12-15_P07_c_t03.mcap"
    today = dt.date.today().strftime("%Y-%m-%d")
    assert recording_path(tmp_path, "P07", "c", 1).name == f"{today}_P07_c_t01.mcap"
    for bad in ({"trial": -1}, {"trial": "%%"}, {"part": 0}, {"part": "2"}):
        kw = {"trial": 1, **bad}
        trial = kw.pop("trial")
        with pytest.raises(InputError, match="trial|part"):
            recording_path(tmp_path, "P07", "c", trial, d, **kw)


# ------------------------------------------------------------------ writer core, independent reader
def test_writer_channels_times_raw_metadata_with_mcap_reader(tmp_path):
    path = tmp_path / "a.mcap"
    info = _write_sample(path, tmp_path)
    assert info["stats"].gaps == 2 and info["stats"].raw == 2 and info["stats"].messages == 6
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        key = info["key"]
        gap_topic = f"ecopilot/{RIG}/recorder/gap"
        assert set(chans) == {key, key + "/raw", f"ecopilot/{RIG}/not/in/table/raw", f"ecopilot/{RIG}/driver/input",
                              gap_topic}
        # the gap (seq 3 -> 6) is stated where it happened: a JSON marker and a metadata record
        markers = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=[gap_topic])]
        assert [(g["topic"], g["last_seq_before"], g["first_seq_after"], g["missing"]) for g in markers] == \
            [(key, 3, 6, 2)]
        assert markers[0]["last_log_ns_before"] == info["base"] + 3 * 10_000_000 + 123
        assert chans[key].message_encoding == "protobuf"
        assert summary.schemas[chans[key].schema_id].name == "ecopilot.v1.VehicleState"
        assert chans[key + "/raw"].schema_id == 0
        # mcap_protobuf decodes from the embedded FileDescriptorSet only (dynamic classes)
        decoded = [(c.topic, m, d) for _s, c, m, d in reader.iter_decoded_messages(topics=[key])]
        assert [d.step for _t, _m, d in decoded] == info["seqs"]
        assert [m.log_time for _t, m, _d in decoded] == [info["base"] + s * 10_000_000 + 123 for s in info["seqs"]]
        assert [m.publish_time for _t, m, _d in decoded] == [info["base"] + s * 10_000_000 for s in info["seqs"]]
        assert decoded[2][2].header.sender == "vehicle"
        raw = [m.data for _s, _c, m in reader.iter_messages(topics=[key + "/raw"])]
        assert raw == [b"\xff\xfegarbage"]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["session"]["participant"] == "P07" and meta["session"]["trial"] == "3"
        assert json.loads(meta["recorder"]["stats"])["topics"][key]["gaps"] == 2
        assert meta["recorder"]["gap_markers"] == "1" and meta["gap_1"]["missing"] == "2"
        att = {a.name: a for a in reader.iter_attachments()}
        assert att["config.toml"].data == b'[run]\nspeed = 18.0\n'
    assert len(info["sha"]) == 64


def test_out_of_order_arrivals_are_late_not_gaps(tmp_path):
    """The lab's pattern after a partition healed (tests/test_multihost.py, machine loaded): samples
    queued on a second route arrive after fresh ones of the direct route. Before, the recorder
    counted 197 + 206 missing and a reset where none was missing (seq 15500 -> 15698 at 0.0 s
    silence, 15722 -> 15501, 15516 -> 15723). Now the file states exactly the seqs never received."""
    path = tmp_path / "r.mcap"
    key = f"ecopilot/{RIG}/vehicle/state"
    base = 1_700_000_000_000_000_000
    order = (list(range(1, 101)) + list(range(198, 223)) + list(range(101, 117)) + list(range(223, 301))
             + list(range(400, 451)) + list(range(117, 198)) + list(range(350, 380)) + [451, 452]
             + [1, 2, 3])     # 301-349 and 380-399 never arrive; then the publisher restarts
    order[order.index(223):order.index(223)] = [115, 116]   # delivered twice (a route change): kept once
    w = RecordingWriter(path, reorder_window_ns=3_000_000_000)
    for i, s in enumerate(order):   # 1 ms apart: all within the window; the restarted publisher stamps anew
        stamp = base + 10**12 + s if i >= len(order) - 3 else None
        w.write(key, _state(s, stamp=stamp).SerializeToString(), base + i * 1_000_000)
    st = w.close()
    assert st.gaps == 49 + 20 and st.topics[key].late == 16 + 81 + 30 and st.topics[key].resets == 1
    assert st.topics[key].duplicates == 2 and st.messages == len(order) - 2
    with open(path, "rb") as f:
        r = make_reader(f)
        markers = [json.loads(m.data) for _s, _c, m in r.iter_messages(topics=[f"ecopilot/{RIG}/recorder/gap"])]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    assert [(g["last_seq_before"], g["first_seq_after"], g["missing"], g["late"]) for g in markers] == \
        [(300, 400, 69, 30)]       # one hole 301-399 seen at 400; 350-379 came late; 69 never came
    assert meta["recorder"]["gaps"] == "69" and meta["recorder"]["gap_markers"] == "1"
    from services.recorder.tools import info

    assert info(path)["topics"][key]["gaps"] == 69   # rec info counts by the same rule


def test_a_step_stream_silent_until_the_end_is_stated_as_a_silence(tmp_path):
    """The lab's recording-host partition when the trial ends before one host's link is back
    (tests/test_multihost.py, 2 runs of 10): the control host's assist/command stopped at the cut
    and nothing after it showed a hole, so the file said nothing. Now a step topic's stream silent
    for 1 s or more at the end is stated; one silent less long, or a topic that is not published
    every step (health), is not."""
    from schemas import assist_pb2, health_pb2
    from services.recorder.tools import format_info, info

    path = tmp_path / "s.mcap"
    base = 1_700_000_000_000_000_000
    w = RecordingWriter(path)
    vs, cmd, app = (f"ecopilot/{RIG}/{k}" for k in ("vehicle/state", "assist/command", "assist/applied"))
    health = f"ecopilot/{RIG}/health/liveview"
    for i in range(1, 601):                       # 6 s at 100 Hz
        t = base + i * 10_000_000
        w.write(vs, _state(i, sender="udp-adapter").SerializeToString(), t)
        if i <= 300:                              # the control host cut off at 3 s, never back
            c = assist_pb2.AssistCommand(torque=0.5)
            c.header.seq, c.header.sender, c.header.stamp_ns = i, "assistance", t
            w.write(cmd, c.SerializeToString(), t + 1000)
        if i <= 550:                              # silent for the last 0.5 s only: not stated
            a = assist_pb2.AssistApplied(torque=0.5)
            a.header.seq, a.header.sender, a.header.stamp_ns = i, "udp-adapter", t
            w.write(app, a.SerializeToString(), t + 2000)
        if i % 100 == 0 and i <= 200:             # 1 Hz, stops at 2 s: not a step topic
            h = health_pb2.ServiceHealth()
            h.header.seq, h.header.sender, h.header.stamp_ns = i // 100, "liveview", t
            w.write(health, h.SerializeToString(), t + 3000)
    st = w.close()
    assert st.gaps == 0
    end = base + 600 * 10_000_000
    assert w.silences == [{"topic": cmd, "sender": "assistance", "last_seq": 300,
                           "last_log_ns": base + 300 * 10_000_000 + 1000, "end_log_ns": end,
                           "silent_s": (end - base - 300 * 10_000_000 - 1000) / 1e9}]
    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = [json.loads(m.data) for _s, _c, m in r.iter_messages(topics=[f"ecopilot/{RIG}/recorder/silence"])]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    assert msgs == w.silences
    assert meta["recorder"]["silences"] == "1" and meta["silence_1"]["topic"] == cmd
    rep = info(path)
    assert [(g["topic"], g["last_seq"]) for g in rep["silences"]] == [(cmd, 300)]
    assert rep["silences"][0]["silent_s"] == pytest.approx(3.0, abs=1e-3)
    line = [ln for ln in format_info(rep).splitlines() if "silent until the end" in ln]
    assert len(line) == 1 and "assist/command from assistance after seq 300" in line[0], line


def test_a_hole_open_longer_than_the_window_is_stated_while_recording(tmp_path):
    """A real gap is stated once its window passed (flush), with what is missing then; a sample
    arriving later still is counted late and leaves the stated gap as it is (no reset, no new gap)."""
    path = tmp_path / "w.mcap"
    key = f"ecopilot/{RIG}/vehicle/state"
    base = 1_700_000_000_000_000_000
    w = RecordingWriter(path, reorder_window_ns=500_000_000)
    t = 0
    for s in [1, 2, 3, 10]:
        t += 10_000_000
        w.write(key, _state(s).SerializeToString(), base + t)
    w.flush()
    assert w.open_holes == 1 and w.stats.gaps == 0            # 4-9 may still come
    w.write(key, _state(5).SerializeToString(), base + t + 100_000_000)
    for s in range(11, 80):                                   # 690 ms more of receive time
        w.write(key, _state(s).SerializeToString(), base + t + 100_000_000 + (s - 10) * 10_000_000)
    w.flush()
    assert w.open_holes == 0 and w.stats.gaps == 5 and len(w.gap_markers) == 1
    assert w.gap_markers[0]["missing"] == 5 and w.gap_markers[0]["late"] == 1
    w.write(key, _state(7).SerializeToString(), base + 2_000_000_000)      # later than the window
    w.write(key, _state(80).SerializeToString(), base + 2_001_000_000)
    st = w.close()
    assert st.gaps == 5 and st.topics[key].resets == 0 and st.topics[key].late == 2 and len(w.gap_markers) == 1


def test_reader_arrays(tmp_path):
    path = tmp_path / "a.mcap"
    info = _write_sample(path, tmp_path)
    st = topic_arrays(path, "vehicle/state")
    n = len(info["seqs"])
    assert st["log_time"].dtype == np.int64 and st["log_time"].shape == (n,)
    assert np.allclose(st["lateral_offset_cg"], 0.1 * np.array(info["seqs"]))
    assert np.allclose(st["header.sim_time"], 0.01 * np.array(info["seqs"]))
    assert st["step"].dtype == np.uint64 and list(st["step"]) == info["seqs"]
    only = topic_arrays(path, info["key"], fields=["speed"])
    assert set(only) == {"log_time", "publish_time", "speed"}
    with pytest.raises(InputError, match="fields"):
        topic_arrays(path, "vehicle/state", fields=["nope"])
    with pytest.raises(InputError, match="topic"):
        topic_arrays(path, "assist/command")
    recs = list(iter_messages(path, ["driver/input"]))
    assert len(recs) == 1 and recs[0].message.torque == 2.5
    assert topics(path)[info["key"] + "/raw"] == 1
    assert metadata(path)["session"]["condition"] == "shared"
    assert "config.toml" in attachments(path)


# ------------------------------------------------------------------ recover
def test_recover_torn_file_keeps_complete_chunks(tmp_path):
    path = tmp_path / "big.mcap"
    w = RecordingWriter(path, metadata={"participant": "x"})
    key = f"ecopilot/{RIG}/vehicle/state"
    sizes = []
    for i in range(1, 1001):
        w.write(key, _state(i).SerializeToString(), 1_700_000_000_000_000_000 + i)
        if i % 100 == 0:
            w.flush()  # as the node does every <= 100 ms
            sizes.append(path.stat().st_size)
    w.close()
    torn = tmp_path / "torn.mcap"
    data = path.read_bytes()
    torn.write_bytes(data[: (sizes[-2] + sizes[-1]) // 2])  # cut inside the tenth chunk
    with pytest.raises(Exception):
        with open(torn, "rb") as f:
            list(make_reader(f).iter_messages())
    out = tmp_path / "fixed.mcap"
    rep = recover(torn, out)
    assert not rep.complete and rep.error
    assert rep.messages == 900  # the nine complete chunks, the torn tenth lost
    with open(out, "rb") as f:
        seqs = [m.sequence for _s, _c, m in make_reader(f).iter_messages()]
    assert seqs == list(range(1, 901))
    assert metadata(out)["session"]["participant"] == "x"
    # a complete file recovers completely; OUT is never overwritten
    full = tmp_path / "full.mcap"
    assert recover(path, full).complete
    with pytest.raises(InputError, match="OUT"):
        recover(path, full)
    with pytest.raises(InputError, match="IN"):
        recover(tmp_path / "missing.mcap", tmp_path / "o.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert cli_main(["recover", str(bad), str(tmp_path / "o2.mcap")]) == 2
    assert cli_main(["recover", str(torn), str(tmp_path / "o3.mcap")]) == 0


def test_parse_rate():
    assert parse_rate("max") is None and parse_rate("2.5") == 2.5
    for bad in ("0", "-1", "fast", "nan"):
        with pytest.raises(InputError, match="--rate"):
            parse_rate(bad)


# ------------------------------------------------------------------ the recorder process
@pytest.fixture(scope="module")
def router():
    r = spawn_router(rig=RIG, lease_ms=1000)
    yield r
    assert r.stop() == 0


def _start_recorder(router, path: Path, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "services.recorder.node", "--rig", RIG, "--router",
                             router.endpoint, "--path", str(path), "--participant", "P01", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc


class _StdoutLines:
    """The recorder's stdout lines, read on a thread, so a test can wait for one of them (what the
    recorder process itself says it has written) and still collect the rest after it exits."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self.lines.append(None)   # EOF
            self._cv.notify_all()

    def wait_for(self, text: str, timeout: float) -> str:
        with self._cv:
            ok = self._cv.wait_for(lambda: any(ln is None or text in ln for ln in self.lines), timeout)
            hit = [ln for ln in self.lines if ln is not None and text in ln]
        assert ok and hit, f"recorder never printed {text!r} within {timeout} s: {self.lines}"
        return hit[0]

    def rest(self, timeout: float = 20) -> str:
        self._thread.join(timeout)
        return "\n".join(ln for ln in self.lines if ln is not None)


def test_recorder_process_sigterm_finishes_file_with_raw_channel(router, tmp_path):
    path = tmp_path / "rec.mcap"
    cfg = tmp_path / "profile.toml"
    cfg.write_text("[profile]\nrig = 'x'\n")
    proc = _start_recorder(router, path, "--attach", str(cfg), "--note", "first run")
    lines = _StdoutLines(proc)
    s = open_session(router.endpoint)
    try:
        wait_for_services(s, RIG, ["recorder"], timeout=20)
        pub = TypedPublisher(s, keys.assist_command(RIG), assist_pb2.AssistCommand, sender="assistance")
        wait_matching(pub, 10)
        n = 500
        for i in range(n):
            pub.put(assist_pb2.AssistCommand(torque=0.01 * i, feedforward_torque=0.005 * i, feedback_torque=0.005 * i))
        pub.put_bytes(b"\x00\xffnot protobuf at all")          # garbage on a typed topic
        sc = TypedPublisher(s, keys.session_control(RIG), session_pb2.SessionControl, sender="cli")
        wait_matching(sc, 10)
        sc.put(session_pb2.SessionControl(command=session_pb2.SessionControl.START_TRIAL,
                                          participant="P01", condition="shared", trial=2))
        # Readiness is what the recorder PROCESS says it has written: it prints
        # "ecopilot-recorder recorded session_control seq=N ... command=NOTE" once that message is
        # written and flushed. The NOTE goes out after the 500 commands and the garbage from the same
        # session with the same priority and congestion control (BLOCK), so the router delivers them
        # first, in order. (A probe subscriber in our own session heard the NOTE locally, before the
        # router had delivered anything to the recorder: 86 of 500 were recorded in one run.)
        sc.put(session_pb2.SessionControl(command=session_pb2.SessionControl.NOTE, operator_note="end"))
        lines.wait_for("recorded session_control seq=2 sender=cli command=NOTE", timeout=20)
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)
        out, err = lines.rest(), proc.stderr.read()
        assert proc.returncode == 0, err
        assert "finished" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        s.close()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        cmds = [d for _s, _c, _m, d in reader.iter_decoded_messages(topics=[keys.assist_command(RIG)])]
        assert len(cmds) == n and [c.header.seq for c in cmds] == list(range(1, n + 1))
        raw = [m.data for _s, _c, m in reader.iter_messages(topics=[keys.assist_command(RIG) + "/raw"])]
        assert raw == [b"\x00\xffnot protobuf at all"]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["session"]["operator_note"] == "first run" and meta["session"]["participant"] == "P01"
    assert meta["recorder"]["gaps"] == "0"
    assert any(m.get("command") == "START_TRIAL" and m.get("trial") == "2" for m in meta.values())
    assert "profile.toml" in attachments(path)
    # never overwrites: a second recorder on the same path refuses
    again = _start_recorder(router, path)
    _o, err = again.communicate(timeout=20)
    assert again.returncode == 2 and "never overwritten" in err


def test_recorder_node_names_its_file_with_recording_path(router, tmp_path):
    expect = recording_path(tmp_path / "recs", "P 09", "shared50", 4)   # before the file exists
    proc = _start_recorder_out(router, tmp_path / "recs", "--participant", "P 09", "--condition", "shared50",
                               "--trial", "4")
    lines = _StdoutLines(proc)
    try:
        ready = lines.wait_for("ecopilot-recorder ready path=", timeout=30)
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert ready.split("path=", 1)[1] == str(expect) and expect.is_file()
    assert metadata(expect)["session"]["participant"] == "P 09"


def _start_recorder_out(router, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.recorder.node", "--rig", RIG, "--router",
                             router.endpoint, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_recorder_sigkill_recovered_with_at_most_100ms_lost(router, tmp_path):
    path = tmp_path / "killed.mcap"
    proc = _start_recorder(router, path)
    s = open_session(router.endpoint)
    sent: list[tuple[int, int]] = []  # (seq, stamp_ns)
    try:
        wait_for_services(s, RIG, ["recorder"], timeout=20)
        pub = TypedPublisher(s, keys.vehicle_state(RIG), vehicle_pb2.VehicleState, sender="vehicle")
        wait_matching(pub, 10)
        t_end = time.monotonic() + 1.5
        kill_at = time.monotonic() + 1.0
        killed_ns = None
        next_t = time.monotonic()
        while time.monotonic() < t_end:
            m = vehicle_pb2.VehicleState(speed=18.0)
            seq = pub.put(m)
            sent.append((seq, m.header.stamp_ns))
            if killed_ns is None and time.monotonic() >= kill_at:
                proc.send_signal(signal.SIGKILL)
                killed_ns = time.time_ns()
            next_t += 0.001  # 1 kHz
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        s.close()
    with pytest.raises(Exception):
        with open(path, "rb") as f:
            list(make_reader(f).iter_messages())
    fixed = tmp_path / "fixed.mcap"
    rep = recover(path, fixed)
    assert not rep.complete
    with open(fixed, "rb") as f:
        msgs = [m for _s, _c, m in make_reader(f).iter_messages(topics=[keys.vehicle_state(RIG)])]
    seqs = [m.sequence for m in msgs]
    assert len(seqs) > 500 and seqs == list(range(1, len(seqs) + 1))  # a prefix, no holes
    last_kept_stamp = msgs[-1].publish_time
    sent_before_kill = [st for _q, st in sent if st <= killed_ns]
    lost_ms = (max(sent_before_kill) - last_kept_stamp) / 1e6
    print(f"SIGKILL: kept {len(seqs)} of {len(sent_before_kill)} sent before the kill, lost window {lost_ms:.1f} ms")
    assert lost_ms <= 100.0


def test_replay_republishes_bytes(router, tmp_path):
    path = tmp_path / "a.mcap"
    info = _write_sample(path, tmp_path)
    s1 = open_session(router.endpoint)
    s2 = open_session(router.endpoint)
    try:
        target = RIG + "replay"
        sub = TypedSubscriber(s2, keys.vehicle_state(target), vehicle_pb2.VehicleState)
        raw_sub_payloads: list[bytes] = []
        raw_sub_encodings: set[str] = set()
        raw_cv = threading.Condition()

        def on_raw(smp) -> None:
            with raw_cv:
                raw_sub_payloads.append(smp.payload.to_bytes())
                raw_sub_encodings.add(str(smp.encoding))
                raw_cv.notify_all()

        raw_sub = s2.declare_subscriber(keys.vehicle_state(target), on_raw)
        probe = s1.declare_publisher(keys.vehicle_state(target))
        wait_matching(probe, 10)
        probe.undeclare()
        rep = replay(path, s1, rate=None, rig=target, wait_s=0.5)   # driver/input has no subscriber here
        assert rep.per_topic[keys.vehicle_state(target)] == len(info["seqs"])
        got = [sub.recv(timeout=10) for _ in info["seqs"]]
        assert [g.header.seq for g in got] == info["seqs"]   # original headers kept
        with raw_cv:   # the plain subscriber's callback runs apart from the typed one's
            assert raw_cv.wait_for(lambda: len(raw_sub_payloads) >= len(info["seqs"]), 10), raw_sub_payloads
        assert all(p == _state(q).SerializeToString() for p, q in zip(raw_sub_payloads, info["seqs"]))
        assert raw_sub_encodings == {"application/protobuf;ecopilot.v1.VehicleState"}   # typed by its schema
        assert not rep.confirmers and not rep.confirmed   # no recorder on that rig: said, not assumed
        # paced replay: the recorded span (60 ms between first and last state) at rate 2 takes >= 30 ms
        rep2 = replay(path, s1, rate=2.0, rig=target, topics=[info["key"]])
        assert rep2.wall_s >= rep2.span_s / 2.0 * 0.95 and rep2.span_s > 0.05
        raw_sub.undeclare()
    finally:
        s1.close()
        s2.close()


def test_committed_sample_recording_opens_with_an_independent_reader():
    """recordings/sample/: a finished MCAP file that mcap's own reader opens, with every loop topic."""
    from pathlib import Path

    from mcap.reader import make_reader

    path = Path(__file__).resolve().parents[1] / "recordings" / "sample" / "demo_shared_tuned_10s.mcap"
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                  for cid, ch in summary.channels.items()}
        schemas = {s.encoding for s in summary.schemas.values()}
    assert schemas == {"protobuf"}
    for t in ("vehicle/state", "driver/input", "assist/command", "assist/applied", "road/preview"):
        assert topics[f"ecopilot/demo/{t}"] == 1000, (t, topics)
