"""Recorder benchmark (``ecopilot bench`` part): a tiny real run (router, recorder and publisher
processes) records everything, and the read-back that counts loss does see a missing message."""

from __future__ import annotations

import math

import pytest

from schemas import session_pb2, vehicle_pb2
from services.recorder.bench import bench_recorder, read_back
from services.recorder.writer import RecordingWriter

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

KEYS = ("recorder_msgs_per_s", "recorder_lost", "mcap_read_msgs_per_s", "mcap_decode_msgs_per_s",
        "recorder_publisher_msgs_per_s", "recorder_receive_msgs_per_s", "recorder_published")


def test_bench_recorder_tiny_run_zero_loss():
    n = 3000
    res = bench_recorder(count=n)
    assert set(KEYS) <= set(res)
    assert res["recorder_published"] == n
    assert res["recorder_lost"] == 0
    assert res["recorder_end_marker"] == 1          # the end marker made it: the stop cut nothing
    for k in KEYS:
        if k != "recorder_lost":
            assert isinstance(res[k], (int, float)) and math.isfinite(res[k]) and res[k] > 0, (k, res[k])
    assert res["recorder_file_bytes"] > n * 20       # n VehicleStates (~60 B each, compressed) are in it


def test_read_back_counts_a_missing_message(tmp_path):
    key, end_key = "ecopilot/rb/vehicle/state", "ecopilot/rb/session/control"
    path = tmp_path / "x.mcap"
    w = RecordingWriter(path)
    # 4 missing, 6 twice (published again with another stamp: the recorder keeps an identical
    # duplicate once, services/recorder/gaps.py), 11 outside 1..n
    for i, seq in enumerate([1, 2, 3, 5, 6, 6, 11]):
        m = vehicle_pb2.VehicleState(step=seq)
        m.header.seq, m.header.sender, m.header.stamp_ns = seq, "bench", 1_000 + seq + (i == 5)
        w.write(key, m.SerializeToString(), 1_000_000 + seq * 1000)
    w.close()
    rb = read_back(path, key, end_key, 6)
    assert rb["distinct"] == 5 and rb["decoded"] == 7 and rb["end_marker"] == 0
    # the two sequence gaps (4; 7-10) are stated in the file: one marker each on recorder/gap
    assert rb["counts"][key] == 7 and rb["counts"]["ecopilot/rb/recorder/gap"] == 2 and rb["total"] == 9
    assert abs(rb["log_span_s"] - 10e-6) < 1e-12

    path2 = tmp_path / "y.mcap"
    w = RecordingWriter(path2)
    c = session_pb2.SessionControl(command=session_pb2.SessionControl.STOP_TRIAL)
    c.header.seq, c.header.sender = 1, "bench"
    w.write(end_key, c.SerializeToString(), 5)
    w.close()
    assert read_back(path2, key, end_key, 6)["end_marker"] == 1
