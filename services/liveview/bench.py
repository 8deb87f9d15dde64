"""Live view throughput check: the loop topics at 1 kHz through the bridge to a WebSocket client.

``python -m services.liveview.bench [--seconds 10] [--rate 1000]`` (JSON on stdout), or
``bench_liveview(quick)`` for ``ecopilot bench``. Starts a router and the bridge process, connects
:class:`services.liveview.wsclient.FoxgloveWSClient` subscribed to five loop topics, publishes
them at ``rate`` Hz each with BLOCK for ``seconds`` and reports:

- ``liveview_published``, ``liveview_delivered`` (messages the client got), ``liveview_lost``;
- ``liveview_cpu_pct``: the bridge process's CPU over the run [% of one core];
- ``liveview_latency_p50_ms``, ``liveview_latency_p99_ms``: client arrival minus the bridge's
  receive stamp (the message log time), both wall clock on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def bench_liveview(quick: bool = False, seconds: float | None = None, rate: float = 1000.0) -> dict:
    from schemas import assist_pb2, clock_pb2, driver_pb2, vehicle_pb2
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import wait_for_services, wait_matching
    from services.runtime.router import spawn_router
    from services.bus.typed import TypedPublisher

    from .wsclient import FoxgloveWSClient, MessageData

    seconds = float(seconds or (3.0 if quick else 10.0))
    rig = f"lvb{os.getpid()}"
    topics = {"vehicle/state": vehicle_pb2.VehicleState, "driver/input": driver_pb2.DriverInput,
              "assist/command": assist_pb2.AssistCommand, "assist/applied": assist_pb2.AssistApplied,
              "road/preview": vehicle_pb2.RoadPreview}
    router = spawn_router(lease_ms=1000)
    bridge = session = cli = None
    try:
        bridge = subprocess.Popen([sys.executable, "-m", "services.liveview.node", "--rig", rig, "--router",
                                   router.endpoint, "--port", "0"], stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True)
        line = bridge.stdout.readline()  # the ready line (or EOF if it failed)
        if "port=" not in line:
            raise RuntimeError(f"liveview printed no ready line (exit {bridge.poll()})")
        port = int(line.split("port=")[1].split()[0])
        session = open_session(router.endpoint, lease_ms=1000)
        wait_for_services(session, rig, ["liveview"], 20)
        cli = FoxgloveWSClient(f"ws://127.0.0.1:{port}")
        wanted = {f"ecopilot/{rig}/{t}" for t in topics}
        deadline = time.monotonic() + 20
        while not wanted <= {c["topic"] for c in cli.channels.values()}:
            if time.monotonic() > deadline:
                raise RuntimeError("liveview did not advertise the loop topics")
            cli.next_event(timeout=5)
        measured = {cli.subscribe(cli.channel_by_topic(t)["id"]) for t in wanted}
        probe_sub = cli.subscribe(cli.channel_by_topic(keys.clock_tick(rig))["id"])
        pubs = [TypedPublisher(session, f"ecopilot/{rig}/{t}", cls, sender="bench") for t, cls in topics.items()]
        probe = TypedPublisher(session, keys.clock_tick(rig), clock_pb2.ClockTick, sender="bench")
        for p in [*pubs, probe]:
            wait_matching(p, 10)
        # the WS subscriptions are asynchronous: a probe on another topic (subscribed last) until
        # one arrives; then the measured topics are subscribed too
        deadline = time.monotonic() + 20
        while True:
            probe.put(clock_pb2.ClockTick())
            try:
                ev = cli.next_event(timeout=0.05)
                if isinstance(ev, MessageData) and ev.subscription_id == probe_sub:
                    break
            except TimeoutError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("no message reached the client")
        counts = {"got": 0}
        lat: list[int] = []
        stop = threading.Event()

        def rx() -> None:
            while not stop.is_set():
                try:
                    ev = cli.next_event(timeout=0.5)
                except TimeoutError:
                    continue
                except Exception:
                    return
                if isinstance(ev, MessageData) and ev.subscription_id in measured:
                    counts["got"] += 1
                    lat.append(time.time_ns() - ev.log_time)

        th = threading.Thread(target=rx, daemon=True)
        th.start()
        msgs = [cls() for cls in topics.values()]
        steps = int(seconds * rate)
        c0, t0 = _cpu_s(bridge.pid), time.monotonic()
        nxt = time.perf_counter()
        for k in range(steps):
            for p, m in zip(pubs, msgs):
                p.put(m, sim_time=k / rate)
            nxt += 1.0 / rate
            d = nxt - time.perf_counter()
            if d > 0:
                time.sleep(d)
        wall = time.monotonic() - t0
        published = steps * len(pubs)
        deadline = time.monotonic() + 10
        while counts["got"] < published and time.monotonic() < deadline:
            time.sleep(0.05)
        cpu = _cpu_s(bridge.pid) - c0
        stop.set()
        th.join(2)
        lat.sort()
        return {
            "liveview_published": published,
            "liveview_delivered": counts["got"],
            "liveview_lost": published - counts["got"],
            "liveview_msgs_per_s": published / wall,
            "liveview_cpu_pct": 100.0 * cpu / wall,
            "liveview_latency_p50_ms": lat[len(lat) // 2] / 1e6 if lat else None,
            "liveview_latency_p99_ms": lat[min(len(lat) - 1, int(len(lat) * 0.99))] / 1e6 if lat else None,
        }
    finally:
        if cli is not None:
            cli.close()
        if bridge is not None and bridge.poll() is None:
            bridge.terminate()
            try:
                bridge.wait(10)
            except subprocess.TimeoutExpired:
                bridge.kill()
                bridge.wait()
        if session is not None:
            session.close()
        router.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.liveview.bench", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=1000.0, help="rate of each topic [Hz]")
    args = p.parse_args(argv)
    print(json.dumps(bench_liveview(seconds=args.seconds, rate=args.rate), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
