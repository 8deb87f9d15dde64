#!/usr/bin/env python3
"""Reference simulator side of the ecopilot UDP adapter (format version 1). Adapt it to your simulator.

This is an example of the datagram format, not a simulator: its toy vehicle keeps lane offset
and heading at 0 and its driver torque ignores the road. For realistic tests (a vehicle on a
track driven by a virtual participant, real-time at up to 1 kHz, its own torque watchdog, a
log of the torque applied at the column) use labsim: ``python -m services.labsim --adapter
127.0.0.1:8192`` (services/labsim/README.md). ``deploy/udp_example.c`` is the same codec in C.

Standard library only, so it can be copied next to a simulator plug-in. It

* reads the same channel map as the adapter (``deploy/udp_channels.toml``),
* sends one datagram of float64 channels per step (``--rate`` Hz, up to 1 kHz) to the adapter,
* receives the adapter's datagrams (assistance torque after the safety supervisor) and applies
  them to a toy steering/vehicle model (replace ``ToyVehicle`` with your simulator's API:
  read its channels in ``channels()``, add the received torque to the steering column in ``apply()``),
* prints ``READY <port>`` once its socket is bound, and at the end one ``DONE <json>`` line
  with counters (sent, received, rejected, last and max torque).

Datagram (little-endian): magic b"ECPL", uint16 version = 1, uint16 direction (0 sim->adapter,
1 adapter->sim), uint64 sequence, uint32 channel count, uint32 reserved, then count float64.

Example::

    python deploy/udp_reference_sim.py --adapter 127.0.0.1:8192 --rate 1000 --duration 10

Test options: ``--malformed N`` first sends N datagrams of each malformed kind (short, long,
version, nan); ``--torque-log FILE`` writes ``monotonic_s,torque`` for each received datagram;
``--send-log FILE`` writes ``monotonic_s`` for each datagram sent (when this loop itself ran);
``--stop-after-received N`` ends once N adapter datagrams arrived.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import socket
import struct
import sys
import time
import tomllib
from pathlib import Path

MAGIC = b"ECPL"
VERSION = 1
HEADER = struct.Struct("<4sHHQII")


def encode(seq: int, values, direction: int = 0, version: int = VERSION) -> bytes:
    return HEADER.pack(MAGIC, version, direction, seq, len(values), 0) + struct.pack(f"<{len(values)}d", *values)


class ToyVehicle:
    """A stand-in for the simulator: a steering column driven by a scripted driver and the assistance."""

    def __init__(self) -> None:
        self.t = 0.0
        self.angle = 0.0
        self.rate = 0.0
        self.assist = 0.0
        self.s = 0.0
        self.speed = 18.0

    def step(self, dt: float) -> None:
        self.t += dt
        driver = self.driver_torque()
        # column: I a'' = T_d + T_a - B a' - K a   (I = 0.05 kg m^2, B = 0.6, K = 2 N m/rad)
        acc = (driver + self.assist - 0.6 * self.rate - 2.0 * self.angle) / 0.05
        self.rate += acc * dt
        self.angle += self.rate * dt
        self.s += self.speed * dt

    def driver_torque(self) -> float:
        return 0.5 * math.sin(2 * math.pi * 0.2 * self.t)

    def curvature_at(self, s: float) -> float:
        return 0.005 * math.sin(2 * math.pi * s / 400.0)

    def channels(self) -> dict:
        """SI values by contract field (the simulator's own units would be converted by the map's scale)."""
        ay = self.speed**2 * self.curvature_at(self.s)
        return {
            "t": self.t, "driver_torque": self.driver_torque(), "angle": self.angle, "rate": self.rate,
            "curvature": self.curvature_at(self.s), "s": self.s, "vehicle.speed": self.speed,
            "vehicle.yaw_rate": self.speed * self.curvature_at(self.s), "vehicle.lateral_acceleration": ay,
            "vehicle.lateral_offset_cg": 0.0, "vehicle.heading_error": 0.0,
            "vehicle.slip_angle": 0.0, "vehicle.lateral_offset": 0.0,
        }

    def apply(self, torque: float) -> None:
        self.assist = torque


def load_map(path: Path):
    data = tomllib.loads(path.read_text())
    return data["sim_to_adapter"]["channels"], data["adapter_to_sim"]["channels"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default=str(Path(__file__).with_name("udp_channels.toml")))
    ap.add_argument("--adapter", required=True, help="host:port of the ecopilot UDP adapter")
    ap.add_argument("--listen", default="127.0.0.1:0", help="host:port to bind (0: any free port)")
    ap.add_argument("--rate", type=float, default=1000.0, help="datagrams per second (<= 1000)")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds to run")
    ap.add_argument("--malformed", type=int, default=0, help="send N malformed datagrams of each kind first")
    ap.add_argument("--torque-log", default=None, help="write monotonic_s,torque per received datagram")
    ap.add_argument("--send-log", default=None, help="write monotonic_s per datagram sent")
    ap.add_argument("--stop-after-received", type=int, default=0)
    a = ap.parse_args(argv)
    ins, outs = load_map(Path(a.map))
    host, _, port = a.adapter.rpartition(":")
    adapter = (host, int(port))
    lh, _, lp = a.listen.rpartition(":")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((lh, int(lp)))
    sock.setblocking(False)
    print(f"READY {sock.getsockname()[1]}", flush=True)

    veh = ToyVehicle()
    seq = 0
    n_in = len(ins)
    torque_idx = next(i for i, c in enumerate(outs) if c["field"] == "torque")
    scale = [float(c.get("scale", 1.0)) for c in ins]
    offset = [float(c.get("offset", 0.0)) for c in ins]
    ahead = {i: float(c.get("distance", 0.0)) for i, c in enumerate(ins) if c["field"] == "curvature_ahead"}

    def raw_values():
        si = veh.channels()
        vals = []
        for i, c in enumerate(ins):
            v = veh.curvature_at(veh.s + ahead[i]) if i in ahead else si.get(c["field"], 0.0)
            vals.append((v - offset[i]) / scale[i])
        return vals

    if a.malformed:
        good = raw_values()
        for _ in range(a.malformed):
            seq += 1
            sock.sendto(encode(seq, good)[:10], adapter)                      # short
            seq += 1
            sock.sendto(encode(seq, good) + b"\0" * 8, adapter)               # long
            seq += 1
            sock.sendto(encode(seq, good, version=VERSION + 1), adapter)      # wrong version
            seq += 1
            sock.sendto(encode(seq, [math.nan] + good[1:]), adapter)          # NaN

    log = open(a.torque_log, "w") if a.torque_log else None
    send_log = open(a.send_log, "w", buffering=1) if a.send_log else None   # line by line: read live
    received = rejected = 0
    last_torque, max_torque = 0.0, 0.0
    period = 1.0 / min(max(a.rate, 1.0), 1000.0)
    t_end = time.monotonic() + a.duration
    next_t = time.monotonic()
    while time.monotonic() < t_end:
        veh.step(period)
        seq += 1
        try:
            sock.sendto(encode(seq, raw_values()), adapter)
        except OSError:
            pass
        if send_log:
            send_log.write(f"{time.monotonic():.6f}\n")
        next_t += period
        while True:
            left = next_t - time.monotonic()
            r, _, _ = select.select([sock], [], [], max(0.0, left))
            if not r:
                break
            try:
                data, _ = sock.recvfrom(65536)
            except BlockingIOError:
                continue
            now = time.monotonic()
            ok = len(data) >= HEADER.size
            if ok:
                magic, ver, direction, _, count, _ = HEADER.unpack_from(data)
                ok = (magic == MAGIC and ver == VERSION and direction == 1 and count == len(outs)
                      and len(data) == HEADER.size + 8 * count)
            if not ok:
                rejected += 1
                continue
            vals = struct.unpack_from(f"<{len(outs)}d", data, HEADER.size)
            c = outs[torque_idx]
            torque = float(c.get("scale", 1.0)) * vals[torque_idx] + float(c.get("offset", 0.0))
            if not math.isfinite(torque):
                rejected += 1
                continue
            received += 1
            veh.apply(torque)
            last_torque = torque
            max_torque = max(max_torque, abs(torque))
            if log:
                log.write(f"{now:.6f},{torque:.9g}\n")
        if a.stop_after_received and received >= a.stop_after_received:
            break
    if log:
        log.close()
    if send_log:
        send_log.close()
    print("DONE " + json.dumps({"sent": seq, "received": received, "rejected": rejected,
                                "last_torque": last_torque, "max_abs_torque": max_torque,
                                "channels": n_in}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
