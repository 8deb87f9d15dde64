"""Replay adapter: recordings from arrays, CSV and MCAP, paced playback."""

from __future__ import annotations

import numpy as np
import pytest

from services.adapters.contract import OutputFrame, Source
from services.adapters.replay import (
    ReplaySource, recording_from_arrays, recording_from_csv, recording_from_mcap,
)
from services.errors import InputError


class Clock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


def rec(n=11):
    t = np.linspace(0.0, 1.0, n)
    return recording_from_arrays(t, driver_torque=np.sin(t), curvature=0.01 * t, vehicle__speed=np.full(n, 18.0))


def test_recording_validation_names_field():
    with pytest.raises(InputError, match=r"t\[2\]"):
        recording_from_arrays([0, 1, 1], driver_torque=[0, 0, 0])
    with pytest.raises(InputError, match=r"driver_torque\[1\] = nan"):
        recording_from_arrays([0, 1], driver_torque=[0, np.nan])
    with pytest.raises(InputError, match="bogus"):
        recording_from_arrays([0, 1], driver_torque=[0, 0], bogus=[1, 2])
    with pytest.raises(InputError, match="needs a driver_torque"):
        recording_from_arrays([0, 1], curvature=[0, 0])


def test_playback_paced_by_clock_sample_and_hold():
    clk = Clock()
    src = ReplaySource(rec(), clock=clk)
    assert isinstance(src, Source) and src.has_road and src.has_vehicle
    src.open()
    f = src.read(0.0)
    assert f.t == 0.0 and f.driver_torque == 0.0 and f.vehicle["speed"] == 18.0
    assert src.read(0.0) is None  # nothing new before 0.1 s
    clk.t += 0.35
    f = src.read(0.0)
    assert f.t == pytest.approx(0.3) and f.driver_torque == pytest.approx(np.sin(0.3))
    assert f.curvature == pytest.approx(0.003)
    clk.t += 10.0
    f = src.read(0.0)
    assert f.t == pytest.approx(1.0) and src.finished
    assert src.read(0.0) is None
    src.write(OutputFrame(torque=0.5, t=clk.t))
    assert src.applied_torque == [0.5]


def test_speed_and_loop():
    clk = Clock()
    src = ReplaySource(rec(), speed=2.0, loop=True, clock=clk)
    src.open()
    src.read(0.0)
    clk.t += 0.25
    assert src.read(0.0).t == pytest.approx(0.5)
    clk.t += 0.52  # 1.54 s of recording at 2x: past the end, into the second lap
    assert src.read(0.0).seq == 11  # the end of lap 1 first
    f = src.read(0.0)  # then lap 2 (lap length 1.1 s: the recording plus one sample period)
    assert f.seq == 11 + 5 and f.t == pytest.approx(0.4) and not src.finished
    with pytest.raises(InputError, match="replay.speed"):
        ReplaySource(rec(), speed=0.0)


def test_real_time_read_waits_for_next_sample():
    import time
    src = ReplaySource(rec(n=3))  # samples at 0, 0.5, 1.0 s
    src.open()
    assert src.read(0.0).seq == 1
    t0 = time.monotonic()
    f = src.read(2.0)
    assert f.seq == 2 and 0.45 <= time.monotonic() - t0 < 1.0


def test_csv(tmp_path):
    p = tmp_path / "p07.csv"
    p.write_text("# participant P07\nt,driver_torque,curvature,angle\n0,0.1,0.001,0.01\n0.01,0.2,0.002,0.02\n")
    r = recording_from_csv(p)
    assert r.channels["angle"].tolist() == [0.01, 0.02]
    p.write_text("t,driver_torque\n0,0.1\n0.01,abc\n")
    with pytest.raises(InputError, match=r"p07.csv:3: column driver_torque = 'abc'"):
        recording_from_csv(p)
    with pytest.raises(InputError, match="does not exist"):
        recording_from_csv(tmp_path / "none.csv")


def test_mcap(tmp_path):
    from mcap.writer import Writer
    from google.protobuf import descriptor_pb2

    from schemas import driver_pb2, vehicle_pb2

    def fds(msg_cls):
        s = descriptor_pb2.FileDescriptorSet()
        msg_cls.DESCRIPTOR.file.CopyToProto(s.file.add())
        return s.SerializeToString()

    p = tmp_path / "trial.mcap"
    with p.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sd = w.register_schema("ecopilot.v1.DriverInput", "protobuf", fds(driver_pb2.DriverInput))
        sr = w.register_schema("ecopilot.v1.RoadPreview", "protobuf", fds(vehicle_pb2.RoadPreview))
        cd = w.register_channel("ecopilot/rig1/driver/input", "protobuf", sd)
        cr = w.register_channel("ecopilot/rig1/road/preview", "protobuf", sr)
        for k in range(20):
            ns = 1_000_000_000 + k * 10_000_000
            w.add_message(cr, ns, vehicle_pb2.RoadPreview(curvature=0.001 * k, s=k * 0.18).SerializeToString(), ns)
            w.add_message(cd, ns + 1, driver_pb2.DriverInput(torque=0.1 * k, angle=0.01 * k).SerializeToString(), ns)
        w.finish()
    r = recording_from_mcap(p)
    assert len(r.t) == 20 and r.duration == pytest.approx(0.19)
    assert r.channels["driver_torque"][5] == pytest.approx(0.5)
    assert r.channels["curvature"][5] == pytest.approx(0.005)
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(InputError):
        recording_from_mcap(tmp_path / "bad.mcap")
