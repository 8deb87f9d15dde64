"""Schemas: generated code matches the .proto files (pinned protoc), every topic message has the
header, and the key table in schemas/README.md agrees with services/bus/keys.py."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

from services.bus import keys
from services.errors import InputError

REPO = Path(__file__).resolve().parents[1]
SCHEMAS = REPO / "schemas"
PROTOS = sorted(SCHEMAS.glob("*.proto"))
PINNED_GRPCIO_TOOLS = "1.86.0"


def test_protos_exist_and_use_the_package():
    assert len(PROTOS) >= 10
    for proto in PROTOS:
        text = proto.read_text()
        assert 'syntax = "proto3";' in text, proto
        assert "package ecopilot.v1;" in text, proto


def test_generated_code_has_no_drift(tmp_path):
    from importlib.metadata import version

    assert version("grpcio-tools") == PINNED_GRPCIO_TOOLS, "install the pinned grpcio-tools"
    out = tmp_path / "gen"
    out.mkdir()
    cmd = [sys.executable, "-m", "grpc_tools.protoc", "-I", str(REPO),
           f"--python_out={out}", f"--pyi_out={out}", *[str(p.relative_to(REPO)) for p in PROTOS]]
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    generated = sorted((out / "schemas").iterdir())
    committed = sorted(p for p in SCHEMAS.iterdir() if p.name.endswith(("_pb2.py", "_pb2.pyi")))
    assert [p.name for p in generated] == [p.name for p in committed]
    for gen in generated:
        assert gen.read_bytes() == (SCHEMAS / gen.name).read_bytes(), f"{gen.name} drifted: regenerate"


def test_every_proto_has_an_importable_module():
    for proto in PROTOS:
        module = importlib.import_module(f"schemas.{proto.stem}_pb2")
        assert module.DESCRIPTOR.package == "ecopilot.v1"


def _all_message_classes():
    for proto in PROTOS:
        module = importlib.import_module(f"schemas.{proto.stem}_pb2")
        for name in module.DESCRIPTOR.message_types_by_name:
            yield getattr(module, name)


def test_topic_messages_start_with_the_header():
    from schemas import header_pb2

    names = set()
    for cls in _all_message_classes():
        names.add(cls.DESCRIPTOR.name)
        if cls.DESCRIPTOR.name in ("Header", "Indicators"):
            continue
        field = cls.DESCRIPTOR.fields_by_number[1]
        assert field.name == "header", cls.DESCRIPTOR.full_name
        assert field.message_type is header_pb2.Header.DESCRIPTOR
    for required in ("VehicleState", "RoadPreview", "DriverInput", "AssistCommand", "AssistApplied",
                     "SafetyEvent", "MetricsLive", "TrialSummary", "IdentifiedModel", "IdentRequest",
                     "IdentReply", "SessionControl", "ClockTick", "ServiceHealth", "SafetyCommand",
                     "LatencyStats"):
        assert required in names


def test_vehicle_state_round_trip():
    from schemas import vehicle_pb2

    fields = ["slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle",
              "steering_rate", "lateral_offset_cg", "lateral_acceleration", "aligning_torque",
              "speed", "s"]
    msg = vehicle_pb2.VehicleState(step=7, **{f: 0.1 * (i + 1) for i, f in enumerate(fields)})
    msg.header.seq, msg.header.stamp_ns, msg.header.sim_time, msg.header.sender = 5, 1_700_000_000_000_000_000, 1.25, "vehicle"
    back = vehicle_pb2.VehicleState.FromString(msg.SerializeToString())
    assert back == msg
    assert back.header.stamp_ns == 1_700_000_000_000_000_000
    assert [getattr(back, f) for f in fields] == pytest.approx([0.1 * (i + 1) for i in range(len(fields))])


def _readme_rows():
    rows = []
    for line in (SCHEMAS / "README.md").read_text().splitlines():
        m = re.match(r"^\| `(ecopilot/[^`]+)`[^|]*\| ([^|]+)\|", line)
        if m:
            rows.append((m.group(1), m.group(2)))
    return rows


def test_key_table_matches_keys_module():
    rows = dict(_readme_rows())
    rig = "rigA"
    documented = {k.replace("<rig>", rig) for k in rows}
    built = {keys.road_preview(rig), keys.vehicle_state(rig), keys.driver_input(rig),
             keys.assist_command(rig), keys.assist_applied(rig), keys.safety_event(rig),
             keys.safety_command(rig), keys.metrics_live(rig), keys.metrics_trial(rig),
             keys.metrics_latency(rig), keys.ident_model(rig),
             keys.ident_run(rig), keys.session_control(rig), keys.clock_tick(rig),
             keys.health(rig, "<service>".strip("<>")).replace("/service", "/<service>"),
             keys.alive(rig, "service").replace("/service", "/<service>"),
             keys.received(rig, "service").replace("/service", "/<service>")}
    assert documented == built
    # the message type named in the table is the one keys.message_type returns
    for key, cell in rows.items():
        concrete = key.replace("<rig>", rig).replace("<service>", "vehicle")
        cls = keys.message_type(concrete)
        if cls is None:
            assert "ident/run" in key or "alive/" in key or "received/" in key, key
            continue
        assert f"`{cls.DESCRIPTOR.name}`" in cell, (key, cell)


def test_safety_enums_are_append_only():
    """Recorded numbers keep their meaning: values are only ever added, never renumbered."""
    from schemas import safety_pb2

    kinds = {"KIND_UNSPECIFIED": 0, "TORQUE_LIMIT": 1, "RATE_LIMIT": 2, "DRIVER_OVERRIDE": 3, "STALE_INPUT": 4,
             "NON_FINITE_INPUT": 5, "BAD_MESSAGE": 6, "SERVICE_RESTART": 7, "EMERGENCY_STOP": 8, "RESUMED": 9,
             "LATERAL_ACCELERATION": 10, "LATERAL_JERK": 11}
    assert dict(safety_pb2.SafetyEvent.Kind.items()) == kinds
    assert dict(safety_pb2.SafetyCommand.Command.items()) == {"COMMAND_UNSPECIFIED": 0, "EMERGENCY_STOP": 1,
                                                              "RELEASE": 2}
    fields = {f.name: f.number for f in safety_pb2.SafetyCommand.DESCRIPTOR.fields}
    assert fields == {"header": 1, "command": 2, "reason": 3, "operator": 4}


def test_recorder_writes_the_new_topics_with_their_types(tmp_path):
    """safety/command and metrics/latency reach typed MCAP channels through keys.message_type."""
    from schemas import metrics_pb2, safety_pb2
    from services.bus.typed import make_header_fields
    from services.recorder.reader import iter_messages, topics
    from services.recorder.writer import RecordingWriter

    rig = "rigA"
    assert keys.message_type(keys.safety_command(rig)) is safety_pb2.SafetyCommand
    assert keys.message_type(keys.metrics_latency(rig)) is metrics_pb2.LatencyStats
    cmd = make_header_fields(safety_pb2.SafetyCommand(command=safety_pb2.SafetyCommand.EMERGENCY_STOP,
                                                      reason="key", operator="alice"), seq=1, sender="session")
    lat = make_header_fields(metrics_pb2.LatencyStats(p50_ms=0.4, p99_ms=1.2, max_ms=5.0, mean_ms=0.5,
                                                      samples=2000, lost=3, window_s=2.0), seq=1, sender="udp-adapter")
    path = tmp_path / "r.mcap"
    w = RecordingWriter(path)
    assert w.write(keys.safety_command(rig), cmd.SerializeToString(), 1)
    assert w.write(keys.metrics_latency(rig), lat.SerializeToString(), 2)
    # a SafetyEvent sent on the command topic is not taken for a command: raw channel
    ev = make_header_fields(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.EMERGENCY_STOP, reason="x",
                                                   source="estop"), seq=2, sender="old")
    assert not w.write(keys.safety_command(rig), ev.SerializeToString(), 3)
    stats = w.close()
    assert stats.topics[keys.safety_command(rig)].raw == 1
    recs = [(r.topic, r.message) for r in iter_messages(path)]
    assert recs == [(keys.safety_command(rig), cmd), (keys.metrics_latency(rig), lat)]
    assert topics(path)[keys.raw_channel(keys.safety_command(rig))] == 1


def test_bad_key_chunks_raise_input_error():
    with pytest.raises(InputError, match="rig"):
        keys.vehicle_state("a/b")
    with pytest.raises(InputError, match="service"):
        keys.alive("sim", "")
    with pytest.raises(InputError, match="key"):
        keys.split("other/sim/x")
    assert keys.message_type("ecopilot/sim/nothing") is None
    assert keys.service_name(keys.alive("sim", "vehicle")) == "vehicle"
