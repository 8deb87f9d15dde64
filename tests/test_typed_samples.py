"""Typed samples (issue 15, items 5 and 7): every sample names its type in its zenoh encoding
(``application/protobuf;ecopilot.v1.<Type>``); a subscriber or the recorder that gets another type
on a key counts it and does not decode it as the key's type (the recorder keeps it on
``<key>/raw``), even when both types have the same field layout; a foreign client that generates
its own Python from ``schemas/*.proto`` decodes every sample of ``ecopilot up --profile
deploy/sim.toml`` by its encoding alone; ``ecopilot replay --rate max`` waits until a recorder has
every message before it exits, and says what it sent and what was confirmed.

Real router and recorder processes, free ports, readiness from what the other process says it has
(liveliness, matching status, the recorder's "recorded session_control" line, its received/ query).
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from schemas import assist_pb2, driver_pb2, metrics_pb2, session_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import wait_for_services, wait_matching
from services.runtime.router import spawn_router
from services.bus.typed import (TypedPublisher, TypedSubscriber, all_finite, class_of_encoding, decode,
                                encoding_name, non_finite_fields, type_name_of_encoding)
from services.recorder.writer import RecordingWriter

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]
RIG = f"ty{os.getpid()}"


@pytest.fixture(scope="module")
def router():
    r = spawn_router(rig=RIG, lease_ms=1000)
    yield r
    assert r.stop() == 0


def _driver_input(seq: int, torque: float) -> driver_pb2.DriverInput:
    m = driver_pb2.DriverInput(torque=torque, angle=0.3, rate=-0.1)
    m.header.seq, m.header.sender, m.header.stamp_ns = seq, "driver", 1_700_000_000_000_000_000 + seq
    return m


# ------------------------------------------------------------------ non-finite fields of a message with maps
def _map_message_type():
    """``message Tuned { map<string, double> gains = 1; map<string, Gain> parts = 2; double offset = 3; }``
    with ``message Gain { double k = 1; }``, built at run time (no shipped schema has a map yet)."""
    from google.protobuf import descriptor_pb2 as dp, descriptor_pool, message_factory

    F = dp.FieldDescriptorProto
    f = dp.FileDescriptorProto(name="maptest.proto", package="maptest", syntax="proto3")
    f.message_type.add(name="Gain").field.add(name="k", number=1, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
    t = f.message_type.add(name="Tuned")
    for number, (field, value) in enumerate((("gains", {"type": F.TYPE_DOUBLE}),
                                             ("parts", {"type": F.TYPE_MESSAGE, "type_name": ".maptest.Gain"})), 1):
        entry = t.nested_type.add(name=field.capitalize() + "Entry")
        entry.options.map_entry = True
        entry.field.add(name="key", number=1, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
        entry.field.add(name="value", number=2, label=F.LABEL_OPTIONAL, **value)
        t.field.add(name=field, number=number, type=F.TYPE_MESSAGE, label=F.LABEL_REPEATED,
                    type_name=f".maptest.Tuned.{entry.name}")
    t.field.add(name="offset", number=3, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("maptest.Tuned"))


def test_non_finite_fields_names_map_entries_by_key():
    tuned = _map_message_type()
    m = tuned(offset=1.0)
    m.gains["a"], m.gains["b"] = 1.0, float("nan")
    m.parts["x"].k, m.parts["y"].k = float("inf"), 2.0
    assert m.DESCRIPTOR.fields_by_name["gains"].message_type.GetOptions().map_entry   # really a map field
    assert sorted(non_finite_fields(m)) == ["gains['b']", "parts['x'].k"]
    assert not all_finite(m)
    m.gains["b"], m.parts["x"].k, m.offset = 0.5, 0.0, float("-inf")
    assert non_finite_fields(m) == ["offset"] and not all_finite(m)
    m.offset = 0.0
    assert non_finite_fields(m) == [] and all_finite(m)


# ------------------------------------------------------------------ the layouts that fooled the strict decode
def test_same_layout_types_decode_as_each_other_without_the_encoding():
    """Why the encoding is needed: these payloads pass the strict decode of the wrong type."""
    d = _driver_input(1, 2.5)
    as_cmd = decode(assist_pb2.AssistCommand, d.SerializeToString())   # no error: torque, ff, fb
    assert as_cmd.torque == 2.5 and as_cmd.feedforward_torque == 0.3
    t = metrics_pb2.TrialSummary(samples=7, start_time=1.0)
    t.header.seq = 1
    assert decode(metrics_pb2.MetricsLive, t.SerializeToString()).samples == 7
    assert encoding_name(assist_pb2.AssistCommand) == "application/protobuf;ecopilot.v1.AssistCommand"
    assert class_of_encoding("application/protobuf;ecopilot.v1.DriverInput") is driver_pb2.DriverInput
    assert class_of_encoding("application/protobuf;ecopilot.v1.Nope") is None
    assert type_name_of_encoding("zenoh/bytes") is None and class_of_encoding("text/plain;x.y") is None


def test_key_table_encoding_column_is_the_encoding_publishers_set():
    """schemas/README.md: the encoding column of every typed row is encoding_name of its type."""
    rows = 0
    for line in (REPO / "schemas" / "README.md").read_text().splitlines():
        m = re.match(r"^\| `(ecopilot/<rig>/[^`]+)`[^|]*\|[^|]+\| ([^|]+)\|", line)
        if not m:
            continue
        cls = keys.message_type(m.group(1).replace("<rig>", "r").replace("<service>", "vehicle"))
        if cls is not None:
            assert m.group(2).strip() == f"`{encoding_name(cls)}`", line
            rows += 1
    assert rows == len(keys.TOPICS) + len(keys.SERVICE_TOPICS)


def test_subscriber_counts_another_type_on_its_key_and_does_not_decode_it(router):
    """A DriverInput published on assist/command (same layout as AssistCommand) used to reach the
    assistance consumer as a command of the driver's torque; now it is counted and dropped."""
    a = open_session(router.endpoint)
    b = open_session(router.endpoint)
    try:
        key = keys.assist_command(RIG)
        sub = TypedSubscriber(b, key, assist_pb2.AssistCommand)
        wrong = TypedPublisher(a, key, driver_pb2.DriverInput, sender="impostor")
        right = TypedPublisher(a, key, assist_pb2.AssistCommand, sender="assistance")
        wait_matching(wrong, 10)
        wait_matching(right, 10)
        wrong.put(driver_pb2.DriverInput(torque=9.0, angle=0.1, rate=0.2))
        right.put(assist_pb2.AssistCommand(torque=0.5, step=1))
        got = sub.recv(timeout=10)            # the publishers share a session: in order
        assert got.torque == 0.5 and got.header.sender == "assistance"
        assert sub.stats.received == 2 and sub.stats.delivered == 1
        assert sub.stats.wrong_type == 1 and sub.stats.decode_errors == 1 and sub.stats.untyped == 0
        assert "ecopilot.v1.DriverInput" in sub.stats.last_error
        # a foreign publisher that names no type is still decoded (strictly), and counted
        raw = a.declare_publisher(key)
        wait_matching(raw, 10)
        ok = assist_pb2.AssistCommand(torque=0.25, step=2)
        ok.header.seq, ok.header.sender = 2, "assistance"
        raw.put(ok.SerializeToString())
        assert sub.recv(timeout=10).torque == 0.25
        assert sub.stats.untyped == 1 and sub.stats.delivered == 2
        raw.undeclare()
        sub.undeclare()
    finally:
        a.close()
        b.close()


def test_writer_keeps_a_wrong_type_raw_and_types_an_unknown_key_by_its_encoding(tmp_path):
    path = tmp_path / "w.mcap"
    w = RecordingWriter(path)
    key = f"ecopilot/{RIG}/assist/command"
    d = _driver_input(1, 9.0).SerializeToString()
    base = 1_700_000_000_000_000_000
    assert w.write(key, d, base + 1) is True            # no encoding known: the old, fooled path
    assert w.write(key, d, base + 2, encoding_name(driver_pb2.DriverInput)) is False
    c = assist_pb2.AssistCommand(torque=0.5)
    c.header.seq, c.header.sender = 2, "assistance"
    assert w.write(key, c.SerializeToString(), base + 3, encoding_name(assist_pb2.AssistCommand)) is True
    new_key = f"ecopilot/{RIG}/labsim/state"           # not in the table: typed by its encoding
    s = vehicle_pb2.VehicleState(speed=12.0)
    s.header.seq = 1
    assert w.write(new_key, s.SerializeToString(), base + 4, encoding_name(vehicle_pb2.VehicleState)) is True
    stats = w.close()
    assert stats.topics[key].wrong_type == 1 and stats.topics[key].raw == 1 and stats.topics[key].messages == 2
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        dec = {(c.topic, m.log_time): p for _s, c, m, p in reader.iter_decoded_messages(topics=[key, new_key])}
    with open(path, "rb") as f:
        raw = [m.data for _s, _c, m in make_reader(f).iter_messages(topics=[keys.raw_channel(key)])]
    assert raw == [d]
    assert dec[(new_key, base + 4)].speed == 12.0


# ------------------------------------------------------------------ the recorder process
def _start_recorder(endpoint: str, rig: str, path: Path, name: str = "recorder") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.recorder.node", "--rig", rig, "--router", endpoint,
                             "--path", str(path), "--participant", "P01", "--name", name],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


class _Lines:
    """A process's stdout lines, read on a thread, to wait for what the process says."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str | None] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc) -> None:
        for line in proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self.lines.append(None)
            self._cv.notify_all()

    def wait_for(self, text: str, timeout: float) -> str:
        with self._cv:
            ok = self._cv.wait_for(lambda: any(ln is None or (ln and text in ln) for ln in self.lines), timeout)
            hit = [ln for ln in self.lines if ln is not None and text in ln]
        assert ok and hit, f"never printed {text!r} within {timeout} s: {self.lines}"
        return hit[0]

    def text(self) -> str:
        with self._cv:
            return "\n".join(ln for ln in self.lines if ln is not None)


def _stop(proc: subprocess.Popen, lines: _Lines) -> str:
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)
    err = proc.stderr.read()
    assert proc.returncode == 0, err
    lines.wait_for("ecopilot-recorder finished", 10)
    return lines.text()


def test_recorder_process_keeps_a_wrong_type_on_raw(router, tmp_path):
    path = tmp_path / "rec.mcap"
    proc = _start_recorder(router.endpoint, RIG, path)
    lines = _Lines(proc)
    s = open_session(router.endpoint)
    try:
        wait_for_services(s, RIG, ["recorder"], timeout=30)
        key = keys.assist_command(RIG)
        wrong = TypedPublisher(s, key, driver_pb2.DriverInput, sender="impostor")
        right = TypedPublisher(s, key, assist_pb2.AssistCommand, sender="assistance")
        mark = TypedPublisher(s, keys.session_control(RIG), session_pb2.SessionControl, sender="cli")
        for p in (wrong, right, mark):
            wait_matching(p, 10)
        payload = driver_pb2.DriverInput(torque=9.0, angle=0.1, rate=0.2)
        wrong.put(payload)
        right.put(assist_pb2.AssistCommand(torque=0.5, step=1))
        mark.put(session_pb2.SessionControl(command=session_pb2.SessionControl.NOTE, operator_note="end"))
        lines.wait_for("recorded session_control seq=1 sender=cli command=NOTE", 20)
        out = _stop(proc, lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        s.close()
    assert "wrong_type=1" in out, out
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        cmds = [d for _s, _c, _m, d in reader.iter_decoded_messages(topics=[key])]
    with open(path, "rb") as f:
        raw = [driver_pb2.DriverInput.FromString(m.data)
               for _s, _c, m in make_reader(f).iter_messages(topics=[keys.raw_channel(key)])]
    assert [c.torque for c in cmds] == [0.5]
    assert [(r.torque, r.header.sender) for r in raw] == [(9.0, "impostor")]


# ------------------------------------------------------------------ replay: the lost tail
def _big_recording(path: Path, rig: str, n: int) -> None:
    w = RecordingWriter(path, compression="none")
    key = keys.vehicle_state(rig)
    d_key = keys.driver_input(rig)
    base = 1_700_000_000_000_000_000
    for i in range(1, n + 1):
        m = vehicle_pb2.VehicleState(speed=18.0, s=0.18 * i, step=i, lateral_offset_cg=1e-3 * i)
        m.header.seq, m.header.sender, m.header.stamp_ns = i, "vehicle", base + i * 1_000_000
        w.write(key, m.SerializeToString(), base + i * 1_000_000)
        if i % 10 == 0:
            w.write(d_key, _driver_input(i // 10, 0.01 * i).SerializeToString(), base + i * 1_000_000 + 1)
    w.close()


def test_replay_rate_max_waits_until_a_second_recorder_has_every_message(router, tmp_path):
    """`ecopilot replay --rate max` as a process: when it exits, the recorder has written every
    message (it says so on its received/ queryable, and the file holds them all); the replay
    prints what it sent per topic and the recorder's confirmation."""
    rig = RIG + "rp"
    src = tmp_path / "src.mcap"
    n = 30000
    _big_recording(src, RIG, n)
    out_path = tmp_path / "second.mcap"
    rec = _start_recorder(router.endpoint, rig, out_path, name="recorder2")
    lines = _Lines(rec)
    s = open_session(router.endpoint)
    try:
        wait_for_services(s, rig, ["recorder2"], timeout=30)
        rp = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(src), "--rate", "max",
                             "--router", router.endpoint, "--rig", rig, "--json"],
                            capture_output=True, text=True, timeout=120, cwd=REPO)
        assert rp.returncode == 0, rp.stdout + rp.stderr
        # the replay process is gone: what the recorder has now is what it will ever have
        report = json.loads(rp.stdout.strip().splitlines()[-1])
        from services.recorder.replay import received_counts

        counts = received_counts(s, {rig})[f"{rig}/recorder2"]
        out = _stop(rec, lines)
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait()
        s.close()
    vkey, dkey = keys.vehicle_state(rig), keys.driver_input(rig)
    assert report["per_topic"] == {dkey: n // 10, vkey: n}
    assert report["confirmed"] and report["unconfirmed"] == {}
    assert f"sent {vkey} {n}" in rp.stdout and f"confirmed by {rig}/recorder2: {n + n // 10} of {n + n // 10}" in rp.stdout
    assert counts[vkey] == n and counts[dkey] == n // 10
    with open(out_path, "rb") as f:
        seqs = [m.sequence for _s, _c, m in make_reader(f).iter_messages(topics=[vkey])]
    assert seqs == list(range(1, n + 1)), f"recorded {len(seqs)} of {n}, last {seqs[-1:]}; {out}"


def test_replay_reports_what_no_recorder_confirmed(router, tmp_path):
    """No recorder on the target rig: the replay does not pretend it was delivered."""
    src = tmp_path / "small.mcap"
    _big_recording(src, RIG, 50)
    s = open_session(router.endpoint)
    try:
        from services.recorder.replay import replay

        rep = replay(src, s, rate=None, rig=RIG + "none", wait_s=0.2, confirm_timeout_s=1.0)
    finally:
        s.close()
    assert rep.messages == 55 and not rep.confirmed and rep.confirmers == {}
    assert sorted(rep.no_subscriber) == [keys.driver_input(RIG + "none"), keys.vehicle_state(RIG + "none")]


# ------------------------------------------------------------------ a foreign client on `ecopilot up`
FOREIGN = r'''
"""A foreign client: its own protoc output, no ecopilot code; decodes by the encoding alone."""
import json, subprocess, sys, tempfile, threading, time
from pathlib import Path

repo, endpoint, out_file = sys.argv[1], sys.argv[2], sys.argv[3]
gen = Path(tempfile.mkdtemp(prefix="foreign-"))
protos = sorted(str(p.relative_to(repo)) for p in Path(repo, "schemas").glob("*.proto"))
subprocess.run([sys.executable, "-m", "grpc_tools.protoc", "-I", repo, f"--python_out={gen}", *protos], check=True)
(gen / "schemas" / "__init__.py").write_text("")
sys.path.insert(0, str(gen))
import importlib
mods = [importlib.import_module("schemas." + Path(p).stem + "_pb2") for p in protos]
assert all(m.__file__.startswith(str(gen)) for m in mods), [m.__file__ for m in mods]
from google.protobuf import descriptor_pool, message_factory
from google.protobuf.unknown_fields import UnknownFieldSet
import zenoh

pool = descriptor_pool.Default()
classes = {}
def cls_of(encoding):
    head, _, name = str(encoding).partition(";")
    if head != "application/protobuf" or not name:
        return None
    if name not in classes:
        try:
            classes[name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        except KeyError:
            classes[name] = None
    return classes[name]

lock = threading.Lock()
counts, decoded, failed, per_key = {}, {}, [], {}
def on_sample(sample):
    enc = str(sample.encoding)
    key = str(sample.key_expr)
    with lock:
        counts[enc] = counts.get(enc, 0) + 1
        per_key.setdefault(key, set()).add(enc)
    cls = cls_of(enc)
    try:
        if cls is None:
            raise ValueError("no type in the encoding")
        msg = cls.FromString(sample.payload.to_bytes())
        if len(UnknownFieldSet(msg)):
            raise ValueError("unknown fields")
        with lock:
            decoded[enc] = decoded.get(enc, 0) + 1
    except Exception as exc:
        with lock:
            failed.append(f"{key} {enc}: {exc}")

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
s = zenoh.open(conf)
sub = s.declare_subscriber("ecopilot/**", on_sample)
print("foreign ready", flush=True)
for line in sys.stdin:           # the test says when to stop
    if line.strip() == "stop":
        break
sub.undeclare()
s.close()
with lock:
    Path(out_file).write_text(json.dumps({"counts": counts, "decoded": decoded, "failed": failed[:20],
                                          "n_failed": len(failed),
                                          "per_key": {k: sorted(v) for k, v in per_key.items()}}))
print("foreign done", flush=True)
'''


def _free_port() -> int:
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        return so.getsockname()[1]


def test_foreign_client_decodes_every_sample_of_ecopilot_up_sim_by_its_encoding(tmp_path):
    pytest.importorskip("grpc_tools")
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    text = (REPO / "deploy" / "sim.toml").read_text()
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["{endpoint}"]')
    text = text.replace('log_dir = "out/logs"', f'log_dir = "{tmp_path / "logs"}"')
    text = text.replace('"--out", "recordings"', f'"--out", "{tmp_path / "rec"}"')
    text = text.replace('"--port", "8765"', '"--port", "0"')
    assert endpoint in text and str(tmp_path / "rec") in text and '"--port", "0"' in text
    prof = tmp_path / "sim.toml"
    prof.write_text(text)
    script = tmp_path / "foreign.py"
    script.write_text(FOREIGN)
    result = tmp_path / "foreign.json"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}   # no ecopilot on its path
    up = None
    foreign = None
    try:
        # the foreign client first (it needs the router, which `up` starts: start `up`, then it)
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--profile", str(prof)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO)
        up_lines: list[str] = []
        for line in up.stderr:
            up_lines.append(line)
            if "router" in line and ("ready" in line or "listening" in line or "started" in line):
                break
        foreign = subprocess.Popen([sys.executable, str(script), str(REPO), endpoint, str(result)],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True, cwd=tmp_path, env=env)
        assert foreign.stdout.readline().strip() == "foreign ready", foreign.stderr.read()
        for line in up.stderr:
            up_lines.append(line)
            if "services up" in line:
                break
        assert any("services up" in x for x in up_lines), "".join(up_lines)
        # let the run go until the recorder has a good share of the lap (its own count, by query)
        s = open_session(endpoint)
        try:
            from services.recorder.replay import received_counts

            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                c = received_counts(s, {"sim"}).get("sim/recorder", {})
                if c.get(keys.vehicle_state("sim"), 0) >= 2000 and c.get(keys.metrics_live("sim"), 0) >= 1:
                    break
                time.sleep(0.2)
            else:
                raise AssertionError(f"the run did not get going: {c}")
        finally:
            s.close()
        foreign.stdin.write("stop\n")
        foreign.stdin.flush()
        assert foreign.wait(60) == 0, foreign.stderr.read()
        up.send_signal(signal.SIGTERM)
        rest = up.stderr.read()
        assert up.wait(60) == 0, rest
    finally:
        for p in (foreign, up):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    doc = json.loads(result.read_text())
    counts, decoded = doc["counts"], doc["decoded"]
    total = sum(counts.values())
    print("foreign client, samples per encoding:", json.dumps(counts, indent=1))
    assert doc["n_failed"] == 0 and decoded == counts, doc["failed"]
    assert total >= 5 * 2000
    for t in ("VehicleState", "RoadPreview", "DriverInput", "AssistCommand", "AssistApplied", "ServiceHealth",
              "MetricsLive"):
        assert counts.get(f"application/protobuf;ecopilot.v1.{t}", 0) > 0, (t, counts)
    # each key carries one type only, the one of the key table
    for key, encs in doc["per_key"].items():
        expected = keys.message_type(key)
        assert expected is not None and encs == [encoding_name(expected)], (key, encs)


def test_replay_names_a_recorder_that_does_not_confirm_and_exits_1(router, tmp_path):
    """A recorder that answers but never gets the messages: the replay waits until no progress for
    --confirm-timeout, names what is missing, and exits 1."""
    rig = RIG + "stuck"
    src = tmp_path / "small.mcap"
    _big_recording(src, RIG, 100)
    s = open_session(router.endpoint)
    asked = threading.Event()

    def on_query(query) -> None:
        query.reply(keys.received(rig, "stuck"), json.dumps({"service": "stuck", "received": {}}).encode())
        asked.set()

    qable = s.declare_queryable(keys.received(rig, "stuck"), on_query)
    sub = s.declare_subscriber(keys.all_topics(rig), lambda smp: None)   # matches, records nothing
    try:
        rp = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(src), "--rate", "max", "--router",
                             router.endpoint, "--rig", rig, "--confirm-timeout", "0.5", "--json"],
                            capture_output=True, text=True, timeout=120, cwd=REPO)
    finally:
        sub.undeclare()
        qable.undeclare()
        s.close()
    assert asked.is_set()
    assert rp.returncode == 1, rp.stdout + rp.stderr
    report = json.loads(rp.stdout.strip().splitlines()[-1])
    vkey, dkey = keys.vehicle_state(rig), keys.driver_input(rig)
    assert report["unconfirmed"] == {f"{rig}/stuck": {vkey: 100, dkey: 10}} and not report["confirmed"]
    assert f"NOT confirmed by {rig}/stuck: missing {dkey} 10, {vkey} 100" in rp.stdout
