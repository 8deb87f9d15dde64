"""Live view bridge process: the bus of a rig served live to Foxglove.

``python -m services.liveview.node --rig sim --router tcp/127.0.0.1:7447 [--port 8765] [--host 127.0.0.1]``

Subscribes ``ecopilot/<rig>/**`` and serves every topic over the Foxglove WebSocket protocol
(foxglove-sdk; the server speaks the ``foxglove.sdk.v1`` subprotocol) as protobuf channels with the
FileDescriptorSets of the recordings, so an experimenter watches torques, lateral error and
indicators during a trial: in Foxglove, "Open connection", ``ws://<host>:<port>``.

The zenoh callback only queues ``(key, payload, receive ns)``; a worker thread decodes and
forwards every ``--period-ms`` (default 20 ms) and logs. ``--port 0`` lets the OS choose (tests).
The server binds loopback by default; ``--host 0.0.0.0`` serves other hosts of the lab network.

Prints ``ecopilot-liveview ready rig=<rig> pid=<pid> port=<port> url=ws://<host>:<port>`` once
serving and subscribed; declares ``ecopilot/<rig>/alive/liveview``; publishes its health
(received, forwarded, decode errors) on ``ecopilot/<rig>/health/liveview``. SIGTERM/SIGINT:
stop the subscriber, forward what is queued, stop the server, leave with ``os._exit(0)``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

DEFAULT_PORT = 8765


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"WebSocket port (default {DEFAULT_PORT}; 0 = any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    p.add_argument("--period-ms", type=float, default=20.0, help="forwarding period [ms], in [1, 200]")
    p.add_argument("--max-queue", type=int, default=200_000, help="queue bound [messages]")
    p.add_argument("--stats-s", type=float, default=10.0, help="period of the counters log line [s]")


class _StatsView:
    """Makes the bridge counters visible to the health report of :class:`Service`."""

    def __init__(self, bridge) -> None:
        self._bridge = bridge

    @property
    def stats(self):
        b = self._bridge.stats

        class S:  # the fields Service.totals() reads
            received = b.received
            decode_errors = b.decode_errors
            non_finite = b.non_finite
            sequence_gaps = 0

        return S

    def undeclare(self) -> None:  # Service never calls it; kept for the interface
        pass


def run(svc) -> int:
    import foxglove

    from services.bus import keys
    from services.errors import InputError

    from .bridge import Bridge

    args = svc.args
    if not 0 <= args.port <= 65535:
        raise InputError(f"--port: {args.port!r} is not in [0, 65535]")
    if not 1.0 <= args.period_ms <= 200.0:
        raise InputError(f"--period-ms: {args.period_ms!r} is not in [1, 200] ms")
    if args.max_queue < 1:
        raise InputError(f"--max-queue: {args.max_queue!r} must be >= 1")
    ctx = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"ecopilot-{svc.rig}", host=args.host, port=args.port, context=ctx)
    except Exception as exc:
        raise InputError(f"--host/--port: cannot serve on {args.host}:{args.port} ({exc})") from None
    bridge = Bridge(svc.rig, ctx, max_queue=args.max_queue)
    svc.subs.append(_StatsView(bridge))
    svc.extra.update(vars(bridge.stats))  # keys fixed now: the health thread iterates this dict
    push = bridge.push

    def on_sample(sample) -> None:
        push(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    sub = svc.session.declare_subscriber(keys.all_topics(svc.rig), on_sample)
    period = args.period_ms / 1000.0
    worker_stop = threading.Event()

    def work() -> None:
        next_log = time.monotonic() + args.stats_s
        while not worker_stop.is_set():
            worker_stop.wait(period)
            try:
                bridge.drain()
            except Exception:  # never let the forwarding thread die silently
                svc.log.exception("forwarding failed")
            if time.monotonic() >= next_log:
                next_log += args.stats_s
                svc.log.info("counters %s", vars(bridge.stats))
                for name, value in vars(bridge.stats).items():
                    svc.extra[name] = value

    worker = threading.Thread(target=work, name="liveview-forward", daemon=True)
    worker.start()
    port = server.port
    url_host = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    svc.ready(f"port={port} url=ws://{url_host}:{port}")
    svc.log.info("serving %s on ws://%s:%d (Foxglove: open connection, Foxglove WebSocket)",
                 keys.all_topics(svc.rig), args.host, port)
    svc.stop.wait()

    sub.undeclare()
    worker_stop.set()
    worker.join(timeout=5.0)
    bridge.drain()
    for name, value in vars(bridge.stats).items():
        svc.extra[name] = value
    bridge.close()
    server.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    from services.runtime.service import guarded_main, start

    svc = start("liveview", argv, __doc__.splitlines()[0], add_args)
    guarded_main(svc, run)
    return 0  # not reached: Service.leave ends the process


if __name__ == "__main__":
    sys.exit(main())
