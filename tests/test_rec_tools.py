"""Recording tools: torn/in-progress/garbage files give one-line errors in every reading command
(metrics, replay, identify, rec info/export/trim), ``ecopilot rec info`` (rates, gaps, drop
counters, trial markers, safety events), ``rec export`` (CSV and Parquet, units in the column
names, trial windows, a merged time base) and ``rec trim``. Files are written with the recorder's
writer and checked with mcap's own reader and pyarrow."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import pytest
from mcap.reader import make_reader

from schemas import driver_pb2, health_pb2, metrics_pb2, safety_pb2, session_pb2, vehicle_pb2
from services.cli import main as cli_main
from services.errors import InputError
from services.recorder import reader
from services.recorder.writer import RecordingWriter

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

RIG = "t1"
BASE = 1_700_000_000_000_000_000
MS = 1_000_000
SAMPLE = Path(__file__).resolve().parents[1] / "recordings" / "sample" / "demo_shared_tuned_10s.mcap"


def _hdr(m, seq: int, sender: str, t_ns: int, sim: float = 0.0):
    m.header.seq, m.header.sender, m.header.stamp_ns, m.header.sim_time = seq, sender, t_ns, sim
    return m


def _key(suffix: str) -> str:
    return f"ecopilot/{RIG}/{suffix}"


def write_session(path: Path, *, close: bool = True, dropped_field: bool = False) -> RecordingWriter:
    """A known recording: vehicle/state at 100 Hz for 2 s with seq 51..53 missing (3 gaps),
    driver/input at 50 Hz, START_TRIAL 4 at 0.5 s, STOP_TRIAL 4 at 1.5 s, two safety events,
    adapter health with sequence_gaps 7 and latency stats with lost 5."""
    w = RecordingWriter(path, metadata={"participant": "P07", "condition": "shared", "trial": 4})
    w.add_attachment("profile.toml", b"[run]\nspeed = 18.0\n", "application/toml")
    seq = 0
    for k in range(200):          # 0 .. 1.99 s
        t = BASE + k * 10 * MS
        if 50 <= k <= 52:
            continue               # three lost samples (seq numbers 51..53 never arrive)
        seq = k + 1
        m = _hdr(vehicle_pb2.VehicleState(lateral_offset_cg=0.001 * k, speed=18.0, step=k), seq, "vehicle", t,
                 0.01 * k)
        w.write(_key("vehicle/state"), m.SerializeToString(), t + 1 * MS)
        if k % 2 == 0:
            d = _hdr(driver_pb2.DriverInput(torque=0.1 * k), k // 2 + 1, "driver", t, 0.01 * k)
            w.write(_key("driver/input"), d.SerializeToString(), t + 2 * MS)
    for i, (cmd, at) in enumerate([(session_pb2.SessionControl.START_TRIAL, 500),
                                   (session_pb2.SessionControl.STOP_TRIAL, 1500)], start=1):
        sc = _hdr(session_pb2.SessionControl(command=cmd, participant="P07", condition="shared", trial=4), i,
                  "session", BASE + at * MS)
        w.write(_key("session/control"), sc.SerializeToString(), BASE + at * MS + 3 * MS)
    for i, (kind, at) in enumerate([(safety_pb2.SafetyEvent.TORQUE_LIMIT, 700),
                                    (safety_pb2.SafetyEvent.STALE_INPUT, 900)], start=1):
        ev = _hdr(safety_pb2.SafetyEvent(kind=kind, reason=f"event {i}", value=3.5, limit=3.0, source="wheel"),
                  i, "wheel-adapter", BASE + at * MS)
        w.write(_key("safety/event"), ev.SerializeToString(), BASE + at * MS + MS)
    for i in range(2):
        h = _hdr(health_pb2.ServiceHealth(service="udp-adapter", state=2, received=100 * (i + 1),
                                          sequence_gaps=3 + 4 * i), i + 1, "udp-adapter", BASE + (i + 1) * 900 * MS)
        w.write(_key("health/udp-adapter"), h.SerializeToString(), BASE + (i + 1) * 900 * MS)
        lat = _hdr(metrics_pb2.LatencyStats(p50_ms=0.5, p99_ms=1.2, samples=90, lost=2 + 3 * i), i + 1,
                   "udp-adapter", BASE + (i + 1) * 950 * MS)
        w.write(_key("metrics/latency"), lat.SerializeToString(), BASE + (i + 1) * 950 * MS)
    w.flush()
    if close:
        w.close()
    return w


@pytest.fixture()
def finished(tmp_path) -> Path:
    p = tmp_path / "session.mcap"
    write_session(p)
    return p


# ------------------------------------------------------------------ bad files: every command, one line
def _bad_files(tmp_path: Path) -> dict[str, Path]:
    good = tmp_path / "good.mcap"
    write_session(good)
    data = good.read_bytes()
    files = {}
    files["torn"] = tmp_path / "torn.mcap"
    files["torn"].write_bytes(data[: len(data) * 2 // 3])
    files["in-progress"] = tmp_path / "live.mcap"
    w = write_session(files["in-progress"], close=False)   # the writer is still open, chunks flushed
    files["_writer"] = w
    files["random"] = tmp_path / "random.mcap"
    files["random"].write_bytes(os.urandom(4096))
    files["empty"] = tmp_path / "empty.mcap"
    files["empty"].write_bytes(b"")
    files["magic-only"] = tmp_path / "magic.mcap"
    files["magic-only"].write_bytes(data[:8])
    files["directory"] = tmp_path / "P07"          # a participant's folder given for a file
    files["directory"].mkdir()
    return files


COMMANDS = {
    "metrics": lambda f, out: ["metrics", str(f)],
    "replay": lambda f, out: ["replay", str(f), "--router", "tcp/127.0.0.1:9", "--rate", "max"],
    "identify": lambda f, out: ["identify", str(f)],
    "rec info": lambda f, out: ["rec", "info", str(f)],
    "rec export": lambda f, out: ["rec", "export", str(f), "--format", "csv", "--out", str(out / "exp")],
    "rec trim": lambda f, out: ["rec", "trim", str(f), str(out / "trimmed.mcap"), "--start", "0", "--end", "1"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_bad_recordings_give_one_line_errors_in_every_command(command, tmp_path, capsys):
    files = _bad_files(tmp_path)
    writer = files.pop("_writer")
    try:
        for kind, f in files.items():
            rc = cli_main(COMMANDS[command](f, tmp_path))
            cap = capsys.readouterr()
            err = cap.err.strip()
            assert rc == 2, (command, kind, cap.out, err)
            assert "Traceback" not in cap.err and len(err.splitlines()) == 1, (command, kind, err)
            assert str(f) in err, (command, kind, err)
            if kind in ("torn", "in-progress", "magic-only"):
                assert "ecopilot recover" in err, (command, kind, err)
            else:
                assert "not an MCAP" in err, (command, kind, err)
        assert not (tmp_path / "exp").exists() and not (tmp_path / "trimmed.mcap").exists()
    finally:
        writer.close()


def test_rec_info_json_says_torn(tmp_path, capsys):
    files = _bad_files(tmp_path)
    files.pop("_writer").close()
    out = tmp_path / "info.json"
    assert cli_main(["rec", "info", str(files["torn"]), "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    doc = json.loads(out.read_text())
    assert doc["torn"] is True and doc["error"] in err and "ecopilot recover" in doc["error"]
    assert cli_main(["rec", "info", str(files["in-progress"]), "--json", "-"]) == 0   # finished by close()
    assert json.loads(capsys.readouterr().out)["torn"] is False


def test_reader_raises_input_error_subclass_for_torn_files(tmp_path):
    files = _bad_files(tmp_path)
    files.pop("_writer").close()   # closing finishes live.mcap: it becomes a complete file
    with pytest.raises(reader.TornRecordingError, match="ecopilot recover") as exc:
        reader.topics(files["torn"])
    assert isinstance(exc.value, InputError)
    for fn in (reader.topics, lambda p: list(reader.iter_messages(p)), reader.metadata, reader.attachments,
               lambda p: reader.topic_arrays(p, "vehicle/state")):
        with pytest.raises(reader.TornRecordingError):
            fn(files["torn"])
        with pytest.raises(reader.NotRecordingError, match="not an MCAP"):
            fn(files["random"])
    assert reader.topics(files["in-progress"])[_key("vehicle/state")] == 197


def test_corrupt_chunk_inside_a_complete_file_is_an_input_error(tmp_path):
    p = tmp_path / "c.mcap"
    write_session(p)
    data = bytearray(p.read_bytes())
    # flip bytes in the middle of the first chunk's compressed data (footer and summary intact)
    with open(p, "rb") as f:
        summary = make_reader(f).get_summary()
    ci = summary.chunk_indexes[0]
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid:mid + 16] = bytes(16)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(reader.RecordingError, match="ecopilot recover"):
        list(reader.iter_messages(bad))


# ------------------------------------------------------------------ rec info
def test_rec_info_rates_gaps_drops_trials_safety(finished, capsys):
    from services.recorder.tools import info

    rep = info(finished)
    vs, dr = rep["topics"][_key("vehicle/state")], rep["topics"][_key("driver/input")]
    assert vs["messages"] == 197 and vs["gaps"] == 3 and vs["resets"] == 0
    assert vs["rate_hz"] == pytest.approx(100.0)            # seq 1..200 over 1.99 s of stamps
    assert vs["receive_rate_hz"] == pytest.approx(196 / 1.99)
    assert vs["drop_ratio"] == pytest.approx(3 / 200)
    assert dr["messages"] == 98 and dr["gaps"] == 2 and dr["rate_hz"] == pytest.approx(50.0)
    # each gap is also stated where it happened: one marker message per gap on recorder/gap
    markers = rep["topics"][_key("recorder/gap")]["messages"]
    assert rep["gaps_total"] == 5 and markers == 2 and rep["messages"] == 303 + markers
    assert rep["duration_s"] == pytest.approx(1.99)    # first receive at 1 ms, last at 1991 ms
    assert [m["command"] for m in rep["trial_markers"]] == ["START_TRIAL", "STOP_TRIAL"]
    (trial,) = rep["trials"]
    assert trial["trial"] == 4 and trial["stopped"] and trial["duration_s"] == pytest.approx(1.0)
    assert rep["safety_events"]["by_kind"] == {"STALE_INPUT": 1, "TORQUE_LIMIT": 1}
    # drop counters: the last report of each health/latency topic (ServiceHealth.dropped: 0 here)
    health = rep["drop_counters"][_key("health/udp-adapter")]
    assert health["sequence_gaps"] == 7 and health["dropped"] == 0
    assert rep["drop_counters"][_key("metrics/latency")]["lost"] == 5
    assert rep["torn"] is False and rep["metadata"] == ["session", "gap_1", "gap_2", "recorder"]
    assert [a["name"] for a in rep["attachments"]] == ["profile.toml"]
    # the CLI: text and --json
    assert cli_main(["rec", "info", str(finished), "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(rep))
    assert cli_main(["rec", "info", str(finished)]) == 0
    text = capsys.readouterr().out
    assert "trial 4 P07/shared: 1.000 s, stopped" in text and "dropped=0" in text and "lost=5" in text


def test_rec_info_reads_a_drop_field_when_the_schema_has_one(monkeypatch):
    """When the adapter's health gains a field counting drops (e.g. dropped datagrams), info reports it."""
    from services.recorder import tools

    h = health_pb2.ServiceHealth(service="udp-adapter", sequence_gaps=2)
    assert tools._drop_counters(h, "udp-adapter", 0.0)["dropped"] == 0
    assert tools._drop_counters(metrics_pb2.MetricsLive(), "x", 0.0).get("dropped") is None  # no such field
    lat = metrics_pb2.LatencyStats(lost=9)
    assert tools._drop_counters(lat, "udp-adapter", 0.0)["lost"] == 9
    names = [fd.name for fd in health_pb2.ServiceHealth.DESCRIPTOR.fields if tools.DROP_FIELD.search(fd.name)]
    assert "dropped" in names
    for n in names:   # every drop-like field is reported by value
        setattr(h, n, 11)
        assert tools._drop_counters(h, "udp-adapter", 0.0)[n] == 11


def test_rec_info_on_the_committed_sample():
    from services.recorder.tools import info

    rep = info(SAMPLE)
    for t in ("vehicle/state", "driver/input", "assist/command", "assist/applied", "road/preview"):
        top = rep["topics"][f"ecopilot/demo/{t}"]
        assert top["messages"] == 1000 and top["gaps"] == 0
        assert 900 < top["rate_hz"] < 1100     # lockstep demo: about 1 kHz of wall time
    assert rep["raw_channels"] == []


# ------------------------------------------------------------------ rec export
def test_rec_export_csv_per_topic_with_units_and_trial_window(finished, tmp_path):
    out = tmp_path / "csv"
    assert cli_main(["rec", "export", str(finished), "--format", "csv", "--out", str(out), "--trial", "4",
                     "--topics", "vehicle/state", "driver/input"]) == 0
    assert sorted(f.name for f in out.iterdir()) == ["driver_input.csv", "vehicle_state.csv"]
    with open(out / "vehicle_state.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    cols = list(rows[0])
    for c in ("log_time_ns", "publish_time_ns", "t[s]", "header.seq", "header.sim_time", "header.sender",
              "lateral_offset_cg[m]", "speed[m/s]", "aligning_torque[N m]", "lateral_acceleration[m/s^2]", "step"):
        assert c in cols, (c, cols)
    # trial 4: START received at 503 ms, STOP at 1503 ms -> states of steps 51 .. 150 (received at
    # k * 10 + 1 ms), of which 51 and 52 were lost
    steps = [int(r["step"]) for r in rows]
    assert steps[0] == 53 and steps[-1] == 150 and len(steps) == 98
    assert float(rows[0]["lateral_offset_cg[m]"]) == pytest.approx(0.001 * 53)
    assert rows[0]["header.sender"] == "vehicle"
    # never overwrites
    assert cli_main(["rec", "export", str(finished), "--out", str(out)]) == 2


def test_rec_export_parquet_read_by_pyarrow_and_merged_time_base(finished, tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "pq"
    assert cli_main(["rec", "export", str(finished), "--format", "parquet", "--out", str(out)]) == 0
    names = sorted(f.name for f in out.iterdir())
    assert names == ["driver_input.parquet", "health_udp-adapter.parquet", "metrics_latency.parquet",
                     "safety_event.parquet", "session_control.parquet", "vehicle_state.parquet"]
    t = pq.read_table(out / "vehicle_state.parquet")
    assert t.num_rows == 197 and t.schema.field("speed[m/s]").type == "double"
    assert t.column("step").to_pylist()[:52] == list(range(50)) + [53, 54]
    assert t.schema.metadata[b"ecopilot.topic"] == _key("vehicle/state").encode()
    ev = pq.read_table(out / "safety_event.parquet").to_pylist()
    assert [e["kind"] for e in ev] == ["TORQUE_LIMIT", "STALE_INPUT"]     # enums by name
    # merged on vehicle/state: driver torque is the latest driver sample at or before each state
    m = tmp_path / "merged"
    assert cli_main(["rec", "export", str(finished), "--format", "parquet", "--merged", "--out", str(m),
                     "--topics", "vehicle/state", "driver/input"]) == 0
    rows = pq.read_table(m / "merged.parquet").to_pylist()
    assert len(rows) == 197
    for r in rows:
        k = r["step"]
        # the driver sample of step k (even k) arrives 1 ms after the state of step k: never used early
        last_even = k - 1 if k % 2 else k - 2
        while 50 <= last_even <= 52:
            last_even -= 2          # driver samples 50 and 52 were lost too
        expect = None if last_even < 0 else pytest.approx(0.1 * last_even)
        assert r["driver/input/torque[N m]"] == expect, (k, r["driver/input/torque[N m]"])


# ------------------------------------------------------------------ rec trim
def test_rec_trim_keeps_schemas_metadata_attachments(finished, tmp_path, capsys):
    out = tmp_path / "cut.mcap"
    assert cli_main(["rec", "trim", str(finished), str(out), "--start", "0.5", "--end", "1.0"]) == 0
    with open(out, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(c.topic, m.log_time) for _s, c, m in r.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        atts = {a.name: a.data for a in r.iter_attachments()}
    with open(finished, "rb") as f:
        src = make_reader(f).get_summary()
    assert {s.name for s in summary.schemas.values()} == {s.name for s in src.schemas.values()}
    assert {c.topic for c in summary.channels.values()} == {c.topic for c in src.channels.values()}
    t0 = BASE + 1 * MS
    assert msgs and all(t0 + 500 * MS <= t < t0 + 1000 * MS for _c, t in msgs)
    vs = [t for c, t in msgs if c == _key("vehicle/state")]
    assert len(vs) == 47     # steps 50 .. 99 (received 501 .. 991 ms) less the lost 50, 51, 52
    # gap_<n>: the source's gap markers (services/recorder/writer.py) are kept too
    assert {n for n in meta if not n.startswith("gap_")} == {"session", "recorder", "trim"}
    assert meta["session"]["participant"] == "P07"
    assert meta["trim"]["source"] == str(finished) and meta["trim"]["messages"] == str(len(msgs))
    assert atts == {"profile.toml": b"[run]\nspeed = 18.0\n"}
    # the trimmed file is a finished recording the tools read back
    from services.recorder.tools import info

    assert info(out)["topics"][_key("vehicle/state")]["messages"] == 47
    # a trial window, bad windows, never overwrites
    tr = tmp_path / "trial.mcap"
    assert cli_main(["rec", "trim", str(finished), str(tr), "--trial", "4"]) == 0
    assert info(tr)["trials"][0]["stopped"]
    capsys.readouterr()
    for bad in (["--start", "1", "--end", "0.5"], ["--start", "-1"], ["--trial", "9"], ["--start", "nan"]):
        assert cli_main(["rec", "trim", str(finished), str(tmp_path / "x.mcap"), *bad]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "--" in err, (bad, err)
    assert not (tmp_path / "x.mcap").exists()
    assert cli_main(["rec", "trim", str(finished), str(out)]) == 2 and "never overwrites" in capsys.readouterr().err


# ------------------------------------------------------------------ a file the recorder process is writing
def test_file_of_a_running_recorder_is_refused_then_read_once_finished(tmp_path, capsys):
    """The real in-progress case: the recorder node has written (and flushed) data but not its footer."""
    import signal
    import subprocess
    import sys
    import threading

    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import wait_for_services, wait_matching
    from services.runtime.router import spawn_router
    from services.bus.typed import TypedPublisher

    rig = f"rt{os.getpid()}"
    router = spawn_router(rig=rig, lease_ms=1000)
    path = tmp_path / "live.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "services.recorder.node", "--rig", rig, "--router",
                             router.endpoint, "--path", str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    cv = threading.Condition()

    def read():
        for ln in proc.stdout:
            with cv:
                lines.append(ln)
                cv.notify_all()

    threading.Thread(target=read, daemon=True).start()
    s = open_session(router.endpoint)
    try:
        wait_for_services(s, rig, ["recorder"], timeout=20)
        pub = TypedPublisher(s, keys.vehicle_state(rig), vehicle_pb2.VehicleState, sender="vehicle")
        sc = TypedPublisher(s, keys.session_control(rig), session_pb2.SessionControl, sender="cli")
        wait_matching(pub, 10)
        wait_matching(sc, 10)
        for k in range(1, 101):
            pub.put(vehicle_pb2.VehicleState(speed=18.0, step=k))
        sc.put(session_pb2.SessionControl(command=session_pb2.SessionControl.NOTE, operator_note="mark"))
        with cv:   # the recorder itself says the NOTE (sent after the 100 states) is written and flushed
            assert cv.wait_for(lambda: any("command=NOTE" in ln for ln in lines), 20), lines
        assert path.stat().st_size > 0
        for argv in (["rec", "info", str(path)], ["metrics", str(path)]):
            assert cli_main(argv) == 2
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and "still being recorded" in err and "ecopilot recover" in err, err
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        s.close()
        router.stop()
    assert cli_main(["rec", "info", str(path), "--json", "-"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["topics"][keys.vehicle_state(rig)]["messages"] == 100 and rep["gaps_total"] == 0
    assert [m["command"] for m in rep["trial_markers"]] == ["NOTE"] and rep["trials"] == []


def test_a_misspelt_option_gets_the_sub_commands_usage(capsys):
    """``ecopilot session ... --nxt`` printed the top level's usage (newcomer trial)."""
    with pytest.raises(SystemExit) as exc:
        cli_main(["rec", "info", "--bogus", "x.mcap"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: ecopilot rec info" in err and "ecopilot rec info: error: unrecognized arguments: --bogus" in err


def test_an_option_is_never_taken_by_its_prefix(capsys):
    """``study identify --job 2`` ran as ``--jobs 2`` (newcomer trial)."""
    with pytest.raises(SystemExit):
        cli_main(["rec", "export", "x.mcap", "--form", "csv", "--out", "o"])
    assert "unrecognized arguments: --form csv" in capsys.readouterr().err


def test_rec_info_states_the_gap_markers_and_the_clock_offsets(tmp_path, capsys):
    """What a lab of several hosts needs from ``rec info``: each gap as the recorder stated it
    (topic, messages missing, receive silence, where), the messages missing by sequence number
    named as such, and the clock offsets measured at the trial's start (host, offset, bound)."""
    from services.bus.clock import OffsetEstimate, offsets_metadata
    from services.recorder.tools import info

    w = write_session(tmp_path / "lab.mcap", close=False)
    est = {"simulator": OffsetEstimate("simulator", -1_600_000.0, 900_000.0, 450_000.0, 8),
           "control": OffsetEstimate("control", 400_000.0, 700_000.0, 350_000.0, 8)}
    w.add_metadata("clock_offsets", offsets_metadata(est, "recording", BASE))
    w.close()
    rep = info(tmp_path / "lab.mcap")
    gaps = rep["gap_markers"]
    assert [(g["topic"], g["missing"]) for g in gaps] == [(_key("vehicle/state"), 3), (_key("driver/input"), 2)]
    assert gaps[0]["silent_s"] == pytest.approx(0.04) and gaps[0]["t_s"] == pytest.approx(0.530)
    assert rep["missing_stated"] == rep["gaps_total"] == 5
    clk = rep["clock_offsets"]
    assert clk["reference_host"] == "recording" and set(clk["hosts"]) == {"simulator", "control"}
    assert clk["hosts"]["simulator"] == {"offset_ms": -1.6, "error_ms": 0.45, "samples": 8}
    assert cli_main(["rec", "info", str(tmp_path / "lab.mcap")]) == 0
    text = capsys.readouterr().out
    assert "5 messages missing by sequence number (5 stated by gap markers)" in text, text
    assert "sequence gaps" not in text
    # at: where the messages resumed (the marker's log time); from: the last message before the hole
    assert f"gap: {_key('vehicle/state')} 3 missing, silent 0.040 s, at 0.530 s (from 0.490 s)" in text, text
    assert gaps[0]["from_s"] == pytest.approx(0.490) and gaps[0]["last_seq_before"] < gaps[0]["first_seq_after"]
    assert "clock offsets to recording: control +0.400 ms (+- 0.350), simulator -1.600 ms (+- 0.450)" in text, text
