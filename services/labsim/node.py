"""labsim process: the simulator stand-in on the UDP path (what a simulator plug-in does).

``python -m services.labsim --adapter HOST:PORT [--track T] [--participant P.toml] [--rate HZ] ...``

Each step ``k`` (``--rate`` 100 Hz to 1 kHz, wall clock; it sleeps until ~0.2 ms before the
deadline, then spins, REFERENCE section 7):

1. sends the channel map's ``[sim_to_adapter]`` channels of sample ``k`` (one datagram,
   sequence +1, starting at 1) to the adapter;
2. until the next deadline receives the adapter's datagrams (assistance torque after its safety
   supervisor) into its own :class:`~services.labsim.core.TorqueWatchdog`: no valid torque for
   ``--torque-timeout`` s (default 0.05) applies 0, and the torque is bounded by ``--max-torque``;
3. applies that torque, additively, to the steering column over the step (as SCANeR does with an
   external steering torque), logs the step and advances :class:`~services.labsim.core.LabSimCore`.

A step whose datagram leaves more than half a period after its deadline is counted late; more
than a period behind, the schedule restarts from now (no burst to catch up).

Signals: SIGTERM/SIGINT stop (summary written); SIGUSR1 scenario reset (the lap restarts, the
sequence goes on); SIGUSR2 simulator restart (the lap restarts and the sequence starts again at
1, as a restarted simulator does). ``--reset-after S`` resets the lap every S seconds.

Prints ``labsim ready udp=<host>:<port> adapter=<host>:<port> rate=<hz> ...`` once its socket is
bound, and at the end ``labsim done {json}`` (the summary, also written to ``--summary``).

``--log FILE.csv`` writes one row per step (flushed every 0.1 s)::

    seq,t_sim,t_mono,assist_torque,assist_received,rx_age,driver_torque,y_cg,curvature,s,late

``assist_torque`` is the torque applied at the simulator over the step [N m] (after the
watchdog and the bound), ``assist_received`` the last torque received (before them),
``rx_age`` the time since that torque arrived [s] (-1: none yet),
``t_mono`` the step's end on the monotonic clock [s], ``seq`` the datagram sequence of the step.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import signal
import socket
import sys
import time
from pathlib import Path

from ..adapters.udp import ChannelMap, parse_endpoint
from ..errors import EcopilotError, InputError
from ..road.tracks import get_track
from .core import LabSimCore, Participant, SimCodec, TorqueWatchdog, check_map
from .options import add_arguments

SPIN_S = 2e-4
LOG_HEADER = "seq,t_sim,t_mono,assist_torque,assist_received,rx_age,driver_torque,y_cg,curvature,s,late\n"


class LabSim:
    """The socket and clock around :class:`LabSimCore` (see module doc)."""

    def __init__(self, args: argparse.Namespace) -> None:
        if not 100.0 <= args.rate <= 1000.0:
            raise InputError(f"--rate must be in [100, 1000] Hz, got {args.rate!r}")
        for name in ("duration", "reset_after"):
            v = getattr(args, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"--{name.replace('_', '-')} must be >= 0, got {v!r}")
        self.args = args
        self.cmap = ChannelMap.from_toml(args.map)
        check_map(self.cmap)
        self.codec = SimCodec(self.cmap)
        self.participant = Participant.from_toml(args.participant) if args.participant else Participant()
        self.track = get_track(args.track)
        self.period = 1.0 / args.rate
        self.core = self._new_core()
        self.wd = TorqueWatchdog(args.torque_timeout, args.max_torque)
        self.adapter = parse_endpoint(args.adapter, "--adapter")
        self.listen = parse_endpoint(args.listen, "--listen")
        self.sock: socket.socket | None = None
        self.stop = False
        self.want_reset = False
        self.want_restart = False
        self.sent = self.received = self.late = self.resyncs = self.send_errors = 0
        self.restarts = self.resets = 0
        self.max_late = 0.0
        self.last_rx = 0.0

    def _new_core(self) -> LabSimCore:
        a = self.args
        return LabSimCore(self.track, a.speed, self.period, self.participant, delay=a.delay,
                          preview_distances=self.codec.preview_distances)

    def open(self) -> tuple[str, int]:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(self.listen)
        except OSError as exc:
            s.close()
            raise InputError(f"--listen {self.listen[0]}:{self.listen[1]} cannot be bound: {exc}") from None
        s.setblocking(False)
        self.sock = s
        return s.getsockname()[:2]

    def _drain(self) -> None:
        sock = self.sock
        while True:
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:      # ICMP port unreachable from a previous send: the adapter is not there
                return
            r = self.codec.decode_torque(data)
            if r is not None:
                self.received += 1
                self.last_rx = r[1]
                self.wd.received(r[1], time.monotonic())

    def run(self, log) -> None:
        period, sock, codec = self.period, self.sock, self.codec
        a = self.args
        n_end = int(round(a.duration / period)) if a.duration else 0
        n_reset = int(round(a.reset_after / period)) if a.reset_after else 0
        steps = 0
        next_t = time.monotonic()
        next_flush = next_t + 0.1
        every = getattr(a, "status_every", 0.0) or 0.0
        next_status = next_t + every if every > 0 else math.inf
        while not self.stop:
            if self.want_restart:
                self.want_restart = self.want_reset = False
                self.core = self._new_core()
                codec.restart()
                self.wd.reset()
                self.restarts += 1
            if self.want_reset or (n_reset and self.core.k >= n_reset):
                asked = self.want_reset
                self.want_reset = False
                self.core.reset()
                self.resets += 1
                if asked:   # the operator's reset (SIGUSR1): say it took effect
                    print(f"labsim scenario reset {self.resets} at t_sim {self.core.t:.2f} s: the lap restarts at "
                          f"s = 0", flush=True)
            core = self.core
            o = core.outputs()
            data = codec.encode(o)
            t_send = time.monotonic()
            lateness = t_send - next_t
            late = lateness > 0.5 * period
            if late:
                self.late += 1
                self.max_late = max(self.max_late, lateness)
            try:
                sock.sendto(data, self.adapter)
            except OSError:
                self.send_errors += 1
            self.sent += 1
            next_t += period
            if t_send > next_t:          # more than a period behind: restart the schedule
                next_t = t_send + period
                self.resyncs += 1
            while True:
                self._drain()
                left = next_t - time.monotonic()
                if left <= 0:
                    break
                if left > SPIN_S:
                    try:
                        select.select([sock], [], [], left - SPIN_S)
                    except InterruptedError:
                        pass
            now = time.monotonic()
            tq = self.wd.applied(now)
            if log is not None:
                age = now - self.wd.t_last if self.wd.t_last is not None else -1.0
                log.write(f"{codec.seq},{o['t']:.6f},{now:.6f},{tq:.9g},{self.last_rx:.9g},{age:.6f},"
                          f"{o['driver_torque']:.9g},{o['vehicle.lateral_offset_cg']:.9g},"
                          f"{o['curvature']:.9g},{o['s']:.4f},{int(late)}\n")
                if now >= next_flush:
                    log.flush()
                    next_flush = now + 0.1
            if now >= next_status:
                next_status = now + every
                age = now - self.wd.t_last if self.wd.t_last is not None else math.inf
                print(f"labsim t={core.t:.1f} s sent={self.sent} late={self.late} resyncs={self.resyncs} "
                      f"torque {tq:+.3f} N m (last datagram {age * 1e3:.0f} ms ago) laps={core.laps}", flush=True)
            core.step(tq)
            steps += 1
            if n_end and steps >= n_end:
                break

    def summary(self) -> dict:
        return {"sent": self.sent, "last_seq": self.codec.seq, "received": self.received,
                "rejected": self.codec.rejected, "late_steps": self.late, "max_late_ms": self.max_late * 1e3,
                "resyncs": self.resyncs, "send_errors": self.send_errors,
                "watchdog_trips": self.wd.trips, "torque_clipped": self.wd.clipped,
                "laps": self.core.laps, "resets": self.resets, "restarts": self.restarts,
                "t_sim": self.core.t, "rate": self.args.rate, "track": self.track.name,
                "participant": self.participant.name}


def run(args: argparse.Namespace) -> int:
    try:
        sim = LabSim(args)
        host, port = sim.open()
    except EcopilotError as exc:
        print(f"labsim: error: {exc}", file=sys.stderr, flush=True)
        return 2

    def on_stop(*_):
        sim.stop = True

    def on_reset(*_):
        sim.want_reset = True

    def on_restart(*_):
        sim.want_restart = True

    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGUSR1, on_reset)
    signal.signal(signal.SIGUSR2, on_restart)
    log = None
    if args.log:
        try:
            log = Path(args.log).open("w", encoding="utf-8", buffering=1 << 16)
        except OSError as exc:
            print(f"labsim: error: --log {args.log!r} cannot be written: {exc}", file=sys.stderr, flush=True)
            return 2
        log.write(LOG_HEADER)
    print(f"labsim ready udp={host}:{port} adapter={sim.adapter[0]}:{sim.adapter[1]} rate={args.rate:g} "
          f"track={sim.track.name} participant={sim.participant.name}", flush=True)
    try:
        sim.run(log)
    finally:
        if log is not None:
            log.close()
        summ = sim.summary()
        if args.summary:
            Path(args.summary).write_text(json.dumps(summ, indent=1) + "\n", encoding="utf-8")
        print("labsim done " + json.dumps(summ), flush=True)
        if sim.sock is not None:
            sim.sock.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.labsim", description=__doc__.splitlines()[0])
    add_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))
