"""Adapter process: a steering source wired to the bus through the safety supervisor.

``python -m services.adapters.node --rig RIG --router EP --source udp|wheel|fake-wheel|replay [options]``

Each control step (``--rate`` Hz, default 1000; a UDP source steps on every datagram):

1. read the source (:mod:`services.adapters.contract`): driver torque, angle, rate, road,
   vehicle state;
2. publish ``driver/input``, ``road/preview`` (when the source has a road) and ``vehicle/state``
   (when it has its own vehicle; ``step`` = the source sample number);
3. step the :class:`~services.adapters.safety.SafetySupervisor` with the latest
   ``assist/command`` (received on zenoh's thread, stamped on receipt with ``time.monotonic()``);
4. write the bounded torque to the source, publish ``assist/applied`` and every supervisor
   event on ``safety/event``;
5. once a second publish ``metrics/latency`` (``LatencyStats`` of the latency probe: round trip
   from the source-sample publication to the assistance command answering it, p50/p99/max/mean
   over the last 2000) and update ``health/<service>`` (counters, mode, rejected datagrams and
   commands, event counts in ``detail``).

The assistance's liveliness token (``alive/<--assistance>``) disappearing starts the fade at
once (about 10 ms after a kill instead of the 20 ms watchdog); the token back is a restarted
assistance (``SERVICE_RESTART``), accepted from its seq 1 and ramped in from zero. A ``SafetyCommand``
``EMERGENCY_STOP`` on ``safety/command`` latches the e-stop and ``RELEASE`` clears it; the
supervisor reports both as ``SafetyEvent`` (``EMERGENCY_STOP``, ``RESUMED`` with
``source = "command"``) on ``safety/event``. The adapter does not act on ``safety/event``.

Health and liveliness follow the control loop, not a thread: the loop stamps a heartbeat at
every step and publishes ``health/<service>`` itself; a watchdog thread withdraws the adapter's
liveliness token ``alive/<service>`` and publishes ``DEGRADED`` (``detail`` starting with
``loop stalled``) when the heartbeat is older than :data:`LOOP_STALL_S` (a blocking call, a
deadlock), and declares the token again when the loop beats again. A stopped process (SIGSTOP)
publishes nothing and its token goes with the session lease (:data:`SESSION_LEASE_MS`).

Prints ``ecopilot-adapter ready service=<name> source=<kind> [udp=<host>:<port>] sched=<report>`` once the
source is open and the bus declared. Stops on SIGTERM/SIGINT with zero torque; a wheel source also
zeroes and erases its effect on SIGHUP/SIGQUIT (:func:`~services.adapters.wheel.install_exit_guards`).
Configuration tables read from ``--profile`` (e.g. ``deploy/lab.toml``): ``[adapter]``,
``[safety]``, ``[wheel]``; command-line options override them.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from typing import Any

from ..errors import EcopilotError, InputError
from ..tomlio import read_toml
from .contract import InputFrame, OutputFrame
from .latency import LatencyProbe, LatencyStats
from .safety import SafetyConfig, SafetyEvent, SafetyOutput, SafetySupervisor

log = logging.getLogger("ecopilot.adapter")

SOURCES = ("udp", "wheel", "fake-wheel", "replay")
#: Heartbeat age [s] beyond which the control loop counts as stalled (token withdrawn, DEGRADED).
LOOP_STALL_S = 0.2
#: zenoh session lease of the adapter [ms]: a stopped (SIGSTOP) adapter's token goes within it.
SESSION_LEASE_MS = 1000
#: the latency probe's statistics cover the round trips answered in the last this many seconds:
#: a loop whose commands stopped answering shows none (the console says so), not its last ones
LATENCY_MAX_AGE_S = 2.0


def load_tables(profile: str | None) -> dict[str, Any]:
    """The ``[adapter]``, ``[safety]`` and ``[wheel]`` tables of a profile (empty without one)."""
    if not profile:
        return {}
    data = read_toml(profile, "--profile")
    return {k: data.get(k, {}) for k in ("adapter", "safety", "wheel")}


def apply_sched(args: argparse.Namespace, ad: dict[str, Any]) -> str:
    """Apply ``--rt-priority``/``--cpus`` (else ``adapter.rt_priority``/``adapter.cpus``) to this process.

    Called before the session opens, so zenoh's threads inherit it. The adapter is the process whose
    output reaches the wheel: on a lab PC it should run ``SCHED_FIFO`` so that a busy neighbour cannot
    delay a fade (REFERENCE section 7: p99 2.0-2.5 ms untuned, 0.6-0.7 ms with SCHED_FIFO). What
    the OS refuses is reported (``fifo-refused(PermissionError)``), never fatal: the supervisor's
    bounds do not depend on it, only how late a fade can be.

    Returns
    -------
    str
        The report of :func:`services.runtime.sched.apply` (``"default"``, ``"fifo:50"``, ...).
    """
    from services.runtime.sched import apply, parse_cpus

    prio = args.rt_priority if args.rt_priority is not None else ad.get("rt_priority", 0)
    field = "--rt-priority" if args.rt_priority is not None else "adapter.rt_priority"
    if isinstance(prio, bool) or not isinstance(prio, int) or not (prio == 0 or 1 <= prio <= 99):
        raise InputError(f"{field} must be an integer in 1..99 (or 0: default scheduling), got {prio!r}")
    cpus = args.cpus if args.cpus is not None else ad.get("cpus")
    if cpus is not None and not isinstance(cpus, str):
        cpus = ",".join(str(c) for c in cpus) if isinstance(cpus, list) else str(cpus)
    return apply(prio, parse_cpus(cpus), 0)


def build_source(kind: str, args: argparse.Namespace, tables: dict[str, Any]):
    """Instantiate the source named ``kind`` from options and profile tables."""
    ad = tables.get("adapter", {})
    if kind == "udp":
        from .udp import ChannelMap, UdpSource

        cmap = ChannelMap.from_toml(args.channel_map or ad.get("channel_map", "deploy/udp_channels.toml"))
        return UdpSource(cmap, listen=args.udp_listen or ad.get("udp_listen", "127.0.0.1:0"),
                         send_to=args.udp_send_to or ad.get("udp_send_to"))
    if kind in ("wheel", "fake-wheel"):
        from .wheel import WheelCalibration, WheelSource, open_evdev

        wt = dict(tables.get("wheel", {}))
        cal = WheelCalibration.from_mapping(wt)
        if kind == "wheel":
            device = args.wheel_device or wt.get("device")
            if not device:
                raise InputError("wheel.device: give --wheel-device /dev/input/eventN or [wheel] device")
            dev = open_evdev(device)
        else:
            from .wheel_fake import FakeFFDevice, RemoteFFDevice

            sock = getattr(args, "fake_wheel_socket", None)
            dev = RemoteFFDevice(sock) if sock else FakeFFDevice(log_path=args.fake_wheel_log)
        return WheelSource(dev, cal)
    if kind == "replay":
        from .replay import ReplaySource, recording_from_csv, recording_from_mcap

        path = args.replay or ad.get("replay")
        if not path:
            raise InputError("replay: give --replay FILE (.csv or .mcap)")
        rec = recording_from_mcap(path) if str(path).endswith(".mcap") else recording_from_csv(path)
        return ReplaySource(rec, speed=args.replay_speed, loop=args.replay_loop)
    raise InputError(f"--source {kind!r} is not one of {', '.join(SOURCES)}")


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 0.0


def event_message(ev: SafetyEvent):
    """``ecopilot.v1.SafetyEvent`` for a supervisor event.

    Every kind of :data:`~services.adapters.safety.EVENT_KINDS` is a value of
    ``SafetyEvent.Kind`` (checked by the tests); a name the schema does not know would go out as
    ``KIND_UNSPECIFIED`` with the name at the start of ``reason`` rather than be dropped.
    Non-finite ``value``/``limit`` (not applicable) are sent as 0.
    """
    from schemas import safety_pb2

    names = safety_pb2.SafetyEvent.Kind.keys()
    known = ev.kind in names and ev.kind != "KIND_UNSPECIFIED"
    kind = safety_pb2.SafetyEvent.Kind.Value(ev.kind) if known else safety_pb2.SafetyEvent.KIND_UNSPECIFIED
    reason = ev.reason if known else f"{ev.kind}: {ev.reason}"
    return safety_pb2.SafetyEvent(kind=kind, reason=reason, source=ev.source,
                                  value=_finite(ev.value), limit=_finite(ev.limit))


def latency_message(st: LatencyStats):
    """``ecopilot.v1.LatencyStats`` (milliseconds) for the probe's statistics (zeros when empty)."""
    from schemas import metrics_pb2

    def ms(x: float) -> float:
        return _finite(x) * 1e3 if st.count else 0.0

    return metrics_pb2.LatencyStats(p50_ms=ms(st.p50), p99_ms=ms(st.p99), max_ms=ms(st.max),
                                    mean_ms=ms(st.mean), samples=st.count, lost=st.unanswered,
                                    window_s=_finite(st.span))


class AdapterNode:
    """The wiring (used by :func:`main`); the bus objects are created in :meth:`start`."""

    def __init__(self, source, supervisor: SafetySupervisor, *, rig: str, service: str,
                 assistance: str, rate: float) -> None:
        self.src = source
        self.sup = supervisor
        self.rig, self.service, self.assistance = rig, service, assistance
        self.period = 1.0 / rate
        self.probe = LatencyProbe(max_age=LATENCY_MAX_AGE_S)
        self.lock = threading.Lock()
        self.steps = 0
        self.frames = 0
        self.out_seq = 0
        self.bad_commands = 0
        self.last_frame: InputFrame | None = None
        self.heartbeat = time.monotonic()  # stamped by the control loop at every step
        self.loop_stalls = 0
        self._health_lock = threading.Lock()
        self._watch_stop = threading.Event()

    # ---------------------------------------------------------------- bus callbacks
    def on_assist(self, msg, key, recv_ns) -> None:
        now = time.monotonic()
        with self.lock:
            self.sup.on_assist(msg.torque, now, msg.header.seq)
            if self.src.has_vehicle and msg.step:
                self.probe.received(int(msg.step), now)
            else:
                self.probe.received(None, now)

    def on_command(self, msg, key, recv_ns) -> None:
        """A ``SafetyCommand``: latch or release the e-stop (reported by the supervisor's events)."""
        from schemas import safety_pb2

        who = msg.operator or msg.header.sender
        reason = f"{who} ({msg.header.sender}): {msg.reason}" if msg.reason else f"{who} ({msg.header.sender})"
        with self.lock:
            if msg.command == safety_pb2.SafetyCommand.EMERGENCY_STOP:
                self.sup.emergency_stop(reason=reason)
                return
            if msg.command == safety_pb2.SafetyCommand.RELEASE:
                self.sup.clear_emergency_stop(reason=reason)
                return
            self.bad_commands += 1
        log.warning("%s: command %d from %s ignored (neither EMERGENCY_STOP nor RELEASE)",
                    key, msg.command, msg.header.sender)

    def on_alive(self, name: str, up: bool) -> None:
        """Liveliness of the assistance: gone starts the fade at once (STALE_INPUT); back (after
        gone) re-engages through a ramp from zero, recorded as SERVICE_RESTART when its commands
        number from 1 again (a restarted process), not when they go on (a lapse)."""
        if name != self.assistance:
            return
        with self.lock:
            if up:
                self.sup.assist_alive(time.monotonic(), f"{name} liveliness token back")
            else:
                self.sup.assist_lost(time.monotonic(), f"{name} liveliness token gone")

    # ---------------------------------------------------------------- run
    def start(self, router: list[str]) -> None:
        from schemas import assist_pb2, driver_pb2, health_pb2, metrics_pb2, safety_pb2, vehicle_pb2
        from services.bus import keys
        from services.bus.config import open_session
        from services.bus.liveliness import AliveMonitor, declare_alive
        from services.runtime.service import HealthReporter
        from services.bus.typed import TypedPublisher, TypedSubscriber

        self.session = s = open_session(router, lease_ms=SESSION_LEASE_MS)
        sv = self.service
        self.pub_driver = TypedPublisher(s, keys.driver_input(self.rig), driver_pb2.DriverInput, sender=sv)
        self.pub_road = TypedPublisher(s, keys.road_preview(self.rig), vehicle_pb2.RoadPreview, sender=sv)
        self.pub_vehicle = TypedPublisher(s, keys.vehicle_state(self.rig), vehicle_pb2.VehicleState, sender=sv)
        self.pub_applied = TypedPublisher(s, keys.assist_applied(self.rig), assist_pb2.AssistApplied, sender=sv)
        self.pub_event = TypedPublisher(s, keys.safety_event(self.rig), safety_pb2.SafetyEvent, sender=sv)
        self.pub_latency = TypedPublisher(s, keys.metrics_latency(self.rig), metrics_pb2.LatencyStats, sender=sv)
        self.sub_assist = TypedSubscriber(s, keys.assist_command(self.rig), assist_pb2.AssistCommand,
                                          self.on_assist)
        self.sub_command = TypedSubscriber(s, keys.safety_command(self.rig), safety_pb2.SafetyCommand,
                                           self.on_command)
        self.alive = AliveMonitor(s, self.rig, self.on_alive)
        self.health = HealthReporter(s, self.rig, sv)
        self.token = declare_alive(s, self.rig, sv)
        self.src.open()
        self.health.msg.state = health_pb2.ServiceHealth.READY  # published by the loop (no thread)

    def publish_frame(self, f: InputFrame, now: float) -> None:
        from schemas import driver_pb2, vehicle_pb2

        # registered before publishing: the answer may arrive before put() returns
        with self.lock:
            self.probe.sent(f.seq if self.src.has_vehicle else self.pub_driver.seq + 1, now)
        self.pub_driver.put(driver_pb2.DriverInput(torque=f.driver_torque, angle=f.angle, rate=f.rate),
                            sim_time=f.t)
        if f.curvature is not None:
            self.pub_road.put(vehicle_pb2.RoadPreview(
                curvature=f.curvature, preview_distances=list(f.preview_distances),
                curvatures_ahead=list(f.curvatures_ahead), s=f.s), sim_time=f.t)
        if self.src.has_vehicle:
            self.pub_vehicle.put(vehicle_pb2.VehicleState(
                steering_angle=f.angle, steering_rate=f.rate, step=f.seq, s=f.s, **f.vehicle), sim_time=f.t)

    def step(self, frame: InputFrame | None) -> SafetyOutput:
        from schemas import assist_pb2

        now = time.monotonic()
        if frame is not None:
            self.frames += 1
            self.last_frame = frame
            with self.lock:
                self.sup.on_driver(frame.driver_torque, now, frame.seq)
                ay = frame.vehicle.get("lateral_acceleration")
                if ay is not None:
                    self.sup.on_vehicle(ay, now, frame.seq)
        with self.lock:
            out = self.sup.step(now)
        self.out_seq += 1
        # the wheel first, then the bus: a put that waits (blocking congestion control towards a
        # peer that stopped reading) never delays the torque of this step
        self.src.write(OutputFrame(torque=out.torque, t=now, mode=out.mode, seq=self.out_seq))
        if frame is not None:
            self.publish_frame(frame, now)
        self.steps += 1
        # one AssistApplied per source sample (the torque applied after it); a step without a new
        # sample publishes only when the supervisor acted, stamped with the last sample it follows
        # (never step 0 / time 0, which subscribers would join to the wrong sample)
        last = frame or self.last_frame
        if frame is not None or (out.events and last is not None):
            self.pub_applied.put(assist_pb2.AssistApplied(
                torque=out.torque, requested_torque=out.requested, magnitude_limited=out.magnitude_limited,
                rate_limited=out.rate_limited, cut=out.cut, step=last.seq), sim_time=last.t)
        for ev in out.events:
            self.pub_event.put(event_message(ev))
        return out

    def publish_latency(self) -> None:
        """Publish the latency probe's statistics on ``metrics/latency``."""
        with self.lock:
            st = self.probe.stats(time.monotonic())
        f = self.last_frame
        self.pub_latency.put(latency_message(st), sim_time=f.t if f is not None else 0.0)

    def update_health(self) -> None:
        from schemas import health_pb2

        with self.lock:
            counters = {k: v for k, v in self.sup.counters.items() if v}
            mode = self.sup.mode
            bad_commands = self.bad_commands
        m = self.health.msg
        subs = (self.sub_assist.stats, self.sub_command.stats)
        m.received = self.frames + sum(st.received for st in subs)
        m.published = self.pub_driver.seq + self.pub_applied.seq
        m.decode_errors = sum(st.decode_errors for st in subs)
        m.non_finite = sum(st.non_finite for st in subs)
        m.sequence_gaps = self.sub_assist.stats.sequence_gaps
        codec = getattr(self.src, "codec", None)
        bad = sum(codec.rejected.values()) if codec is not None else 0
        m.dropped = getattr(self.src, "dropped", 0)   # source samples never published (UdpSource)
        m.state = health_pb2.ServiceHealth.READY if mode == "active" else health_pb2.ServiceHealth.DEGRADED
        drops = getattr(self.src, "drop_counts", None)
        drops = f" dropped={drops()}" if drops is not None else ""
        m.detail = f"mode={mode} bad_datagrams={bad} bad_commands={bad_commands} events={counters}{drops}"

    def publish_health(self) -> None:
        """Update and publish ``health/<service>`` (from the loop; the watchdog when it stalls)."""
        with self._health_lock:
            self.update_health()
            self.health.publish()

    def watch_loop(self, stall: float = LOOP_STALL_S, poll: float = 0.02) -> None:
        """Watchdog (own thread): liveliness and health follow the loop's heartbeat.

        Heartbeat older than ``stall`` [s]: undeclare ``alive/<service>``, publish ``DEGRADED``
        with ``detail = "loop stalled <ms> ms; ..."``. Heartbeat fresh again: declare the token,
        publish the loop's health.
        """
        from schemas import health_pb2
        from services.bus.liveliness import declare_alive

        stalled = False
        woke = time.monotonic()
        while not self._watch_stop.wait(poll):
            now = time.monotonic()
            late, woke = now - woke > stall, now
            age = now - self.heartbeat
            try:
                if not stalled and age > stall and not late:
                    # (late: this thread did not run either, the whole process was stopped; the
                    # loop gets one poll to beat before it counts as stalled)
                    stalled = True
                    self.loop_stalls += 1
                    tok, self.token = self.token, None
                    if tok is not None:
                        tok.undeclare()
                    log.error("control loop stalled for %.0f ms: liveliness withdrawn", age * 1e3)
                    with self._health_lock:
                        self.update_health()
                        m = self.health.msg
                        m.state = health_pb2.ServiceHealth.DEGRADED
                        m.detail = f"loop stalled {age * 1e3:.0f} ms; stalls={self.loop_stalls} {m.detail}"
                        self.health.publish()
                elif stalled and age <= stall:
                    stalled = False
                    if not self._watch_stop.is_set():
                        self.token = declare_alive(self.session, self.rig, self.service)
                        log.warning("control loop beats again: liveliness declared")
                        self.publish_health()
            except Exception as exc:  # the bus may be closing; keep watching
                log.error("loop watchdog: %s", exc)

    def run(self, stop: threading.Event) -> None:
        event_driven = getattr(self.src, "name", "") == "udp"
        next_t = time.monotonic() + self.period
        next_health = time.monotonic() + 1.0
        self.heartbeat = time.monotonic()
        self.publish_health()  # READY at once, then once a second from this loop
        threading.Thread(target=self.watch_loop, name="loop-watchdog", daemon=True).start()
        while not stop.is_set():
            self.heartbeat = time.monotonic()
            frame = self.src.read(max(0.0, next_t - time.monotonic()))
            if frame is not None:
                try:
                    frame.check()
                except InputError as exc:
                    log.warning("source frame ignored: %s", exc)
                    frame = None
            self.step(frame)
            now = time.monotonic()
            if now >= next_health:
                self.publish_health()
                self.publish_latency()
                next_health = now + 1.0
            if now >= next_t:
                next_t = max(next_t + self.period, now)  # late: no burst to catch up
            elif not event_driven:
                # sleep to ~0.2 ms before the tick, then spin (REFERENCE section 7)
                while True:
                    left = next_t - time.monotonic()
                    if left <= 0:
                        break
                    if left > 2e-4:
                        time.sleep(left - 2e-4)
                next_t += self.period
            if getattr(self.src, "finished", False):
                break

    def stop(self) -> None:
        """Zero torque at the source, report, close (bus closed by the caller via ``leave``)."""
        self._watch_stop.set()
        try:
            self.src.write(OutputFrame(torque=0.0, t=time.monotonic(), mode="estop"))
        except Exception:
            pass
        self.src.close()
        try:
            self.publish_latency()
            self.update_health()
            self.health.msg.state = 4  # STOPPING
            self.health.publish()
            self.health.stop()
        except Exception:
            pass


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.adapters.node", description=__doc__.splitlines()[0])
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The adapter's options (shared by ``python -m services.adapters.node`` and ``ecopilot adapter``)."""
    p.add_argument("--rig", required=True)
    p.add_argument("--router", required=True, action="append")
    p.add_argument("--source", choices=SOURCES, default=None)
    p.add_argument("--service", default=None, help="service name (default <source>-adapter)")
    p.add_argument("--assistance", default="assistance", help="service name of the assistance (liveliness)")
    p.add_argument("--profile", default=None, help="TOML profile with [adapter], [safety], [wheel] tables")
    p.add_argument("--rate", type=float, default=None, help="control rate [Hz] (default 1000)")
    p.add_argument("--channel-map", default=None)
    p.add_argument("--udp-listen", default=None, help="host:port (default 127.0.0.1:0)")
    p.add_argument("--udp-send-to", default=None, help="host:port of the simulator (default: reply to sender)")
    p.add_argument("--wheel-device", default=None)
    p.add_argument("--fake-wheel-log", default=None)
    p.add_argument("--fake-wheel-socket", default=None,
                   help="fake-wheel: connect to a FakeFFServer on this Unix socket (device observed outside)")
    p.add_argument("--replay", default=None)
    p.add_argument("--replay-speed", type=float, default=1.0)
    p.add_argument("--replay-loop", action="store_true")
    p.add_argument("--torque-cap", type=float, default=None, help="override safety.torque_cap [N m]")
    p.add_argument("--rt-priority", type=int, default=None,
                   help="SCHED_FIFO priority 1..99 for the adapter (default adapter.rt_priority, else 0 = "
                        "default scheduling); refused = reported in the ready line, not fatal")
    p.add_argument("--cpus", default=None, help="pin the adapter to these CPUs, e.g. 1 (default adapter.cpus)")


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """Run the adapter until SIGTERM/SIGINT (or the end of a replay); leaves with ``os._exit``."""
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    from services.runtime import service as runtime

    sys.setswitchinterval(1e-4)
    stop = runtime.stop_event()
    try:
        tables = load_tables(args.profile)
        ad = tables.get("adapter", {})
        kind = args.source or ad.get("source", "udp")
        safety = dict(tables.get("safety", {}))
        if args.torque_cap is not None:
            safety["torque_cap"] = args.torque_cap
        rate = float(args.rate or ad.get("rate", 1000.0))
        if not 1.0 <= rate <= 2000.0:
            raise InputError(f"adapter.rate must be in [1, 2000] Hz, got {rate!r}")
        sched = apply_sched(args, ad)
        # stamps are taken with time.monotonic() on receipt: the future check reads the same clock
        sup = SafetySupervisor(SafetyConfig.from_mapping(safety), period=1.0 / rate, clock=time.monotonic)
        src = build_source(kind, args, tables)
        cal = getattr(src, "cal", None)
        if cal is not None and 1.0 / rate > cal.keepalive:  # the loop is what refreshes the effect
            raise InputError(f"adapter.rate must be >= 1 / wheel.keepalive = {1.0 / cal.keepalive:g} Hz "
                             f"for a wheel source, got {rate!r}")
        node = AdapterNode(src, sup, rig=args.rig, service=args.service or f"{kind.replace('fake-', '')}-adapter",
                           assistance=args.assistance, rate=rate)
        node.start(args.router)
    except EcopilotError as exc:
        print(f"adapter: error: {exc}", file=sys.stderr, flush=True)
        return 2
    if kind in ("wheel", "fake-wheel"):
        from .wheel import install_exit_guards

        install_exit_guards(src)
        stop = runtime.stop_event()  # our SIGTERM/SIGINT: stop the loop cleanly (atexit also zeroes)
    extra = ""
    if kind == "udp":
        h, pt = src.address
        extra = f" udp={h}:{pt}"
    print(f"ecopilot-adapter ready service={node.service} source={kind}{extra} sched={sched}", flush=True)
    try:
        node.run(stop)
    finally:
        node.stop()
    runtime.leave(0, node.token, node.session)
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
