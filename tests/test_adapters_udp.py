"""UDP simulator adapter: format, channel map, and a real exchange with the reference simulator process."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.adapters.contract import OutputFrame, Source
from services.adapters.udp import (
    HEADER_SIZE, ChannelMap, UdpCodec, UdpSource, encode,
)
from services.errors import InputError

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]
MAP = REPO / "deploy" / "udp_channels.toml"
SIM = REPO / "deploy" / "udp_reference_sim.py"


@pytest.fixture(scope="module")
def cmap() -> ChannelMap:
    return ChannelMap.from_toml(MAP)


def test_map_loads_and_describes_source(cmap):
    assert cmap.has_vehicle and cmap.has_road
    assert cmap.inputs[0].field == "t"
    assert [c.distance for c in cmap.inputs if c.field == "curvature_ahead"] == [10.0, 20.0]


@pytest.mark.parametrize("doc, match", [
    ({"format_version": 2}, "format_version"),
    ({"sim_to_adapter": {"channels": [{"field": "bogus"}]}, "adapter_to_sim": {"channels": [{"field": "torque"}]}},
     r"channels\[0\]: field = 'bogus'"),
    ({"sim_to_adapter": {"channels": [{"field": "t", "scale": 0}]}, "adapter_to_sim": {"channels": [{"field": "torque"}]}},
     "scale = 0"),
    ({"sim_to_adapter": {"channels": [{"field": "t"}, {"field": "curvature_ahead"}]},
      "adapter_to_sim": {"channels": [{"field": "torque"}]}}, "distance > 0"),
    ({"sim_to_adapter": {"channels": [{"field": "angle"}]}, "adapter_to_sim": {"channels": [{"field": "torque"}]}},
     "field = 't'"),
    ({"sim_to_adapter": {"channels": [{"field": "t"}, {"field": "t"}]},
      "adapter_to_sim": {"channels": [{"field": "torque"}]}}, "mapped twice"),
])
def test_map_errors_name_the_field(doc, match):
    with pytest.raises(InputError, match=match):
        ChannelMap.from_mapping(doc)


def test_codec_scale_offset_and_rejections(cmap):
    doc = {"sim_to_adapter": {"channels": [
        {"field": "t"}, {"field": "angle", "scale": math.pi / 180}, {"field": "driver_torque", "scale": -1.0},
        {"field": "vehicle.speed", "offset": 1.0}]},
        "adapter_to_sim": {"channels": [{"field": "torque", "scale": -1.0}, {"field": "mode"}]}}
    codec = UdpCodec(ChannelMap.from_mapping(doc))
    f = codec.decode(encode(1, [0.5, 90.0, 2.0, 17.0]))
    assert f.t == 0.5 and f.angle == pytest.approx(math.pi / 2) and f.driver_torque == -2.0
    assert f.vehicle == {"speed": 18.0}
    good = encode(2, [0.6, 0, 0, 0])
    assert codec.decode(good[:HEADER_SIZE - 1]) is None
    assert codec.decode(good[:-8]) is None
    assert codec.decode(good + b"\0") is None
    assert codec.decode(b"XXXX" + good[4:]) is None
    assert codec.decode(good[:4] + b"\x02\x00" + good[6:]) is None
    assert codec.decode(encode(2, [0.6, 0, 0])) is None
    assert codec.decode(encode(2, [0.6, math.inf, 0, 0])) is None
    assert codec.decode(encode(1, [0.6, 0, 0, 0])) is None  # older sequence
    assert codec.rejected == {"short": 2, "long": 1, "magic": 1, "version": 1, "direction": 0,
                              "count": 1, "non_finite": 1, "reordered": 1}
    assert codec.decode(good) is not None and codec.accepted == 2
    out = codec.encode_output(OutputFrame(torque=1.5, mode="assist_stale"))
    import struct
    vals = struct.unpack_from("<2d", out, HEADER_SIZE)
    assert vals == (-1.5, 1.0)


def test_codec_restarted_simulator_resyncs_reordered_still_rejected(cmap):
    """Issue 10: a restarted simulator (sequence back at 1 after 25000) was dropped for good
    ("sequence 1 <= last 25000"); it is a restart: counted and accepted. A datagram a few
    sequence numbers behind is a reordered one and stays rejected."""
    codec = UdpCodec(cmap)
    n = len(cmap.inputs)
    vals = [0.0] * n
    for seq in range(24990, 25001):
        assert codec.decode(encode(seq, vals)) is not None
    assert codec.decode(encode(25000 - 3, vals)) is None  # reordered, inside the window
    assert codec.decode(encode(25000, vals)) is None      # duplicate
    assert codec.rejected["reordered"] == 2 and codec.restarts == 0
    f = codec.decode(encode(1, vals))                     # the simulator restarted
    assert f is not None and f.seq == 1
    assert codec.restarts == 1 and codec.last_restart == (1, 25000)
    for seq in range(2, 50):                              # and its stream goes on
        assert codec.decode(encode(seq, vals)) is not None
    assert codec.rejected["reordered"] == 2
    # a restart whose first datagrams were lost (back at 7, far below 25000 earlier) also resyncs
    codec2 = UdpCodec(cmap)
    assert codec2.decode(encode(25000, vals)) is not None
    assert codec2.decode(encode(7, vals)) is not None and codec2.restarts == 1
    # a wrapped 64-bit counter is a restart too, not a permanent lock-out
    codec3 = UdpCodec(cmap)
    assert codec3.decode(encode(2**64 - 1, vals)) is not None
    assert codec3.decode(encode(1, vals)) is not None and codec3.restarts == 1
    assert codec3.decode(encode(2, vals)) is not None


def _start_sim(args, tmp_path):
    proc = subprocess.Popen([sys.executable, str(SIM), *args], stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.startswith("READY "), line
    return proc


def _drive(src: UdpSource, until, timeout: float = 10.0):
    """Read frames and answer each with a torque (echo of the frame time) until ``until(frames)``."""
    frames = []
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and not until(frames):
        f = src.read(0.05)
        if f is not None:
            frames.append(f)
            src.write(OutputFrame(torque=0.25, t=time.monotonic(), seq=len(frames)))
    return frames


def test_exchange_with_reference_simulator_process(cmap, tmp_path):
    src = UdpSource(cmap, listen="127.0.0.1:0")
    assert isinstance(src, Source)
    src.open()
    port = src.address[1]
    proc = _start_sim(["--adapter", f"127.0.0.1:{port}", "--rate", "1000", "--duration", "8",
                       "--malformed", "3", "--stop-after-received", "300"], tmp_path)
    try:
        frames = _drive(src, lambda fr: proc.poll() is not None)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        src.close()
    done = json.loads(out.strip().splitlines()[-1].removeprefix("DONE "))
    assert done["received"] >= 300 and done["rejected"] == 0
    assert done["last_torque"] == 0.25
    assert len(frames) >= 250
    # the simulator's values arrive in SI: its scripted driver torque is 0.5 sin(2 pi 0.2 t)
    for f in frames[-20:]:
        assert f.driver_torque == pytest.approx(0.5 * math.sin(2 * math.pi * 0.2 * f.t), abs=1e-9)
        assert f.vehicle["speed"] == 18.0 and len(f.curvatures_ahead) == 2
    ts = [f.t for f in frames]
    assert ts == sorted(ts)
    # every malformed kind counted exactly, nothing else lost
    rej = src.codec.rejected
    assert (rej["short"], rej["long"], rej["version"], rej["non_finite"]) == (3, 3, 3, 3)
    assert rej["reordered"] == 0 and rej["magic"] == 0


def test_rate_close_to_1khz(cmap, tmp_path):
    src = UdpSource(cmap, listen="127.0.0.1:0")
    src.open()
    proc = _start_sim(["--adapter", f"127.0.0.1:{src.address[1]}", "--rate", "1000", "--duration", "1.0"],
                      tmp_path)
    try:
        frames = _drive(src, lambda fr: proc.poll() is not None)
        proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        src.close()
    # all datagrams decoded (read() keeps the newest of a burst; accepted counts every one)
    assert src.codec.accepted >= 800
    assert sum(src.codec.rejected.values()) == 0
    assert frames[-1].t == pytest.approx(src.codec.accepted * 1e-3, rel=1e-6)


def test_bad_endpoint_is_input_error(cmap):
    with pytest.raises(InputError, match="udp.listen"):
        UdpSource(cmap, listen="localhost")
