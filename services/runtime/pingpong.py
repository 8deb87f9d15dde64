"""Raw zenoh ping-pong (the floor the loop's round trip is compared with).

``python -m services.runtime.pingpong --router EP --rig R`` is the pong side: it republishes
every payload of ``ecopilot/<rig>/bench/ping`` on ``ecopilot/<rig>/bench/pong`` from the
callback (BLOCK, as the services). :func:`ping` is the other side, at a fixed rate, with the
same sleep-then-spin pacing as the vehicle's real-time loop.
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
    for i in range(count):
        deadline = t0 + i * period
        left = deadline - time.monotonic() - 2e-4
        if left > 0:
            time.sleep(left)
        while time.monotonic() < deadline:
            pass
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


def summarize(rtt_ms: np.ndarray, lost: int, count: int) -> dict:
    if rtt_ms.size == 0:
        return {"count": count, "lost": lost}
    return {"count": count, "lost": lost, "p50_ms": float(np.percentile(rtt_ms, 50)),
            "p99_ms": float(np.percentile(rtt_ms, 99)), "max_ms": float(np.max(rtt_ms)),
            "over_2ms_fraction": float(np.mean(rtt_ms > 2.0))}


def main(argv: list[str] | None = None) -> int:
    from ..bus import runtime
    from ..bus.config import open_session
    from ..bus.liveliness import declare_alive

    p = argparse.ArgumentParser(prog="python -m services.runtime.pingpong")
    p.add_argument("--router", required=True)
    p.add_argument("--rig", required=True)
    p.add_argument("--name", default="pong")
    args = p.parse_args(argv)
    import zenoh

    stop = runtime.stop_event()
    session = open_session(args.router)
    k_ping, k_pong = keys_of(args.rig)
    pub = session.declare_publisher(k_pong, congestion_control=zenoh.CongestionControl.BLOCK)
    sub = session.declare_subscriber(k_ping, lambda s: pub.put(s.payload.to_bytes()))
    token = declare_alive(session, args.rig, args.name)
    print("ecopilot-pong ready", flush=True)
    stop.wait()
    runtime.leave(0, token, sub, pub, session)
    return 0


if __name__ == "__main__":
    main()
