"""Raw zenoh ping-pong (the floor the loop's round trip is compared with).

``python -m services.runtime.pingpong --router EP --rig R`` is the pong side: it republishes
every payload of ``ecopilot/<rig>/bench/ping`` on ``ecopilot/<rig>/bench/pong`` from the
callback (BLOCK, as the services). :func:`ping` is the other side, at a fixed rate, with the
same sleep-then-spin pacing as the vehicle's real-time loop; :func:`ping_lockstep` sends the
next ping from the callback of the previous pong (the lockstep floor: one round trip per step).
``--ping COUNT [--rate HZ|0]`` runs the ping side as its own process (so it can get the same
scheduling options as the loop's processes) and prints the summary as one JSON line.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np


def keys_of(rig: str) -> tuple[str, str]:
    from ..bus.keys import check_chunk

    check_chunk("rig", rig)
    return f"ecopilot/{rig}/bench/ping", f"ecopilot/{rig}/bench/pong"


def ping(session, rig: str, count: int, rate_hz: float, timeout_s: float = 0.05) -> dict:
    """Send ``count`` pings at ``rate_hz``; returns round-trip percentiles [ms] and lost replies."""
    import zenoh

    k_ping, k_pong = keys_of(rig)
    got = np.zeros(count, dtype=np.int64)
    ev = threading.Event()

    def on_pong(sample) -> None:
        i = int.from_bytes(sample.payload.to_bytes()[:4], "little")
        if 0 <= i < count and not got[i]:
            got[i] = time.perf_counter_ns()
            ev.set()

    sub = session.declare_subscriber(k_pong, on_pong)
    pub = session.declare_publisher(k_ping, congestion_control=zenoh.CongestionControl.BLOCK)
    from ..bus.liveliness import wait_matching

    wait_matching(pub, 10.0)
    # warm-up until a pong comes back (the pong's subscriber may be declared after ours matched)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and not ev.is_set():
        pub.put((count + 1).to_bytes(4, "little"))
        ev.wait(0.05)
    sent = np.zeros(count, dtype=np.int64)
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    pad = b"\x00" * 60
    monotonic, sleep = time.monotonic, time.sleep
    for i in range(count):
        deadline = t0 + i * period
        left = deadline - monotonic() - 2e-4
        if left > 0:
            sleep(left)
        while monotonic() < deadline:
            sleep(0)   # releases the GIL, as the vehicle's loop does
        sent[i] = time.perf_counter_ns()
        pub.put(i.to_bytes(4, "little") + pad)
    end = time.monotonic() + timeout_s * 4
    while time.monotonic() < end and not np.all(got):
        time.sleep(0.005)
    sub.undeclare()
    pub.undeclare()
    ok = got > 0
    rtt = (got[ok] - sent[ok]) / 1e6
    return summarize(rtt, int(count - ok.sum()), count)


def ping_lockstep(session, rig: str, count: int, timeout_s: float = 5.0) -> dict:
    """``count`` pings back to back, each sent from the callback of the previous pong.

    Returns the round-trip summary plus ``rounds_per_s``: the rate a lockstep loop with one
    round trip per step could reach through zenoh alone.
    """
    import zenoh

    from ..bus.liveliness import wait_matching

    k_ping, k_pong = keys_of(rig)
    sent = np.zeros(count, dtype=np.int64)
    got = np.zeros(count, dtype=np.int64)
    done = threading.Event()
    warm = threading.Event()
    pad = b"\x00" * 60
    pub = session.declare_publisher(k_ping, congestion_control=zenoh.CongestionControl.BLOCK)
    put, perf = pub.put, time.perf_counter_ns

    def on_pong(sample) -> None:
        i = int.from_bytes(sample.payload.to_bytes()[:4], "little")
        if i >= count:
            warm.set()
            return
        if got[i]:
            return
        got[i] = perf()
        j = i + 1
        if j >= count:
            done.set()
            return
        sent[j] = perf()
        put(j.to_bytes(4, "little") + pad)

    sub = session.declare_subscriber(k_pong, on_pong)
    wait_matching(pub, 10.0)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and not warm.is_set():
        pub.put((count + 1).to_bytes(4, "little"))
        warm.wait(0.05)
    t0 = time.perf_counter()
    sent[0] = perf()
    put((0).to_bytes(4, "little") + pad)
    done.wait(timeout_s + count * 0.01)
    wall = time.perf_counter() - t0
    sub.undeclare()
    pub.undeclare()
    ok = got > 0
    res = summarize((got[ok] - sent[ok]) / 1e6, int(count - ok.sum()), count)
    res["rounds_per_s"] = float(ok.sum() / wall) if wall > 0 else 0.0
    return res


def summarize(rtt_ms: np.ndarray, lost: int, count: int) -> dict:
    if rtt_ms.size == 0:
        return {"count": count, "lost": lost}
    return {"count": count, "lost": lost, "p50_ms": float(np.percentile(rtt_ms, 50)),
            "p99_ms": float(np.percentile(rtt_ms, 99)), "max_ms": float(np.max(rtt_ms)),
            "over_2ms_fraction": float(np.mean(rtt_ms > 2.0))}


def main(argv: list[str] | None = None) -> int:
    from . import service as runtime
    from ..bus.config import open_session
    from ..bus.liveliness import declare_alive

    p = argparse.ArgumentParser(prog="python -m services.runtime.pingpong")
    p.add_argument("--router", required=True)
    p.add_argument("--rig", required=True)
    p.add_argument("--name", default="pong")
    p.add_argument("--ping", type=int, default=0, help="be the ping side: send COUNT pings, print JSON, exit")
    p.add_argument("--rate", type=float, default=1000.0, help="ping rate [Hz]; 0 = lockstep (back to back)")
    from .sched import add_arguments, apply, parse_cpus

    add_arguments(p)
    args = p.parse_args(argv)
    import json
    import sys

    import zenoh

    sys.setswitchinterval(1e-4)
    sched = apply(args.rt_priority, parse_cpus(args.cpus), args.nice)
    stop = runtime.stop_event()
    session = open_session(args.router)
    if args.ping:
        from ..bus.liveliness import wait_for_services

        wait_for_services(session, args.rig, ["pong"], 30)
        res = ping_lockstep(session, args.rig, args.ping) if args.rate <= 0 else \
            ping(session, args.rig, args.ping, args.rate)
        res["sched"] = sched
        print(json.dumps(res), flush=True)
        runtime.leave(0, session)
        return 0
    k_ping, k_pong = keys_of(args.rig)
    pub = session.declare_publisher(k_pong, congestion_control=zenoh.CongestionControl.BLOCK)
    sub = session.declare_subscriber(k_ping, lambda s: pub.put(s.payload.to_bytes()))
    token = declare_alive(session, args.rig, args.name)
    print(f"ecopilot-pong ready sched={sched}", flush=True)
    stop.wait()
    runtime.leave(0, token, sub, pub, session)
    return 0


if __name__ == "__main__":
    main()
