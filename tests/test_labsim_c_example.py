"""deploy/udp_example.c, compiled with the system compiler, speaks the same datagrams as the Python
codec: the format is language-neutral for a simulator plug-in."""

from __future__ import annotations

import math
import shutil
import struct
import subprocess
import threading
from pathlib import Path

import pytest

from services.adapters.contract import OutputFrame
from services.adapters.udp import ADAPTER_TO_SIM, ChannelMap, UdpCodec, UdpSource, encode

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "deploy" / "udp_example.c"
MAP = REPO / "deploy" / "udp_channels.toml"


@pytest.fixture(scope="module")
def exe(tmp_path_factory):
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler 'cc' on this machine")
    out = tmp_path_factory.mktemp("c") / "udp_example"
    r = subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-o", str(out), str(SRC)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return str(out)


def _c(exe, *args) -> str:
    r = subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=10)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


VALUES = [12.345, -1.25, 0.0314159, -0.5, 0.0123, 0.004, -0.002, 123.5, 18.0, 0.2, -1.7, 0.05, -0.0031,
          0.0042, 0.061]


def test_c_encode_is_byte_identical_and_decodes_in_the_adapter_codec(exe):
    cmap = ChannelMap.from_toml(MAP)
    assert len(VALUES) == len(cmap.inputs)
    data = bytes.fromhex(_c(exe, "encode", 42, *(repr(v) for v in VALUES)))
    assert data == encode(42, VALUES)
    f = UdpCodec(cmap).decode(data)
    assert f is not None and f.seq == 42
    assert (f.t, f.driver_torque, f.angle, f.curvature) == (VALUES[0], VALUES[1], VALUES[2], VALUES[4])
    assert f.vehicle["lateral_offset_cg"] == VALUES[11]


def test_c_decodes_the_adapter_output_and_rejects_malformed(exe):
    cmap = ChannelMap.from_toml(MAP)
    codec = UdpCodec(cmap)
    n = len(cmap.outputs)
    for tq in (1.2345678901234567, -3.0, 0.0):
        data = codec.encode_output(OutputFrame(torque=tq, t=101.25, mode="active", seq=9))
        seq, *vals = _c(exe, "decode", n, data.hex()).split()
        assert seq == f"seq={codec._out_seq}"
        assert [float(v) for v in vals] == [tq, 101.25, 0.0, 9.0]
    good = codec.encode_output(OutputFrame(torque=0.5, t=1.0, mode="cut", seq=3))
    cases = {
        "short": (good[:20], -1),
        "magic": (b"XXXX" + good[4:], -2),
        "version": (good[:4] + struct.pack("<H", 2) + good[6:], -3),
        "direction": (encode(1, [0.5, 1.0, 1.0, 3.0]), -4),
        "count": (encode(1, [0.5, 1.0, 1.0], ADAPTER_TO_SIM), -5),
        "long": (good + b"\0" * 8, -6),
        "nan": (encode(1, [math.nan, 1.0, 1.0, 3.0], ADAPTER_TO_SIM), -7),
    }
    for name, (data, code) in cases.items():
        assert _c(exe, "decode", n, data.hex()) == f"error={code}", name


def test_c_exchanges_datagrams_with_the_adapter_source_over_udp(exe):
    """The C program sends one datagram to a real UdpSource and decodes its torque reply."""
    src = UdpSource(ChannelMap.from_toml(MAP), listen="127.0.0.1:0")
    src.open()
    try:
        port = src.address[1]
        out: list[str] = []
        t = threading.Thread(target=lambda: out.append(_c(exe, "exchange", "127.0.0.1", port, 5,
                                                          *(repr(v) for v in VALUES))))
        t.start()
        f = src.read(5.0)
        assert f is not None and f.seq == 5 and f.driver_torque == VALUES[1]
        src.write(OutputFrame(torque=-0.75, t=2.5, mode="active", seq=11))
        t.join(10)
        assert out and out[0].split() == ["seq=1", "-0.75", "2.5", "0", "11"]
    finally:
        src.close()
