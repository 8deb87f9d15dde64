"""A minimal bus service: declares its liveliness token and publishes ServiceHealth.

``python -m services.runtime.probe --rig sim --router tcp/127.0.0.1:7447 --name probe``

Useful to check a deployment (a host that runs only the probe shows up as alive on the rig) and
to exercise the launcher's supervision. ``--exit-after S --exit-code C`` makes it leave on its
own after S seconds with code C (restart-policy checks).
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.runtime.probe", description=__doc__.splitlines()[0])
    p.add_argument("--rig", required=True)
    p.add_argument("--router", required=True, action="append")
    p.add_argument("--name", default="probe")
    p.add_argument("--period", type=float, default=1.0, help="health period [s]")
    p.add_argument("--exit-after", type=float, default=None, help="leave after this many seconds")
    p.add_argument("--exit-code", type=int, default=0)
    p.add_argument("--lease-ms", type=int, default=1000, help="transport lease [ms]")
    args = p.parse_args(argv)

    from . import service as runtime
    from ..bus.config import open_session
    from ..bus.liveliness import declare_alive

    stop = runtime.stop_event()
    session = open_session(args.router, lease_ms=args.lease_ms)
    token = declare_alive(session, args.rig, args.name)
    health = runtime.HealthReporter(session, args.rig, args.name, period=args.period).start()
    print(f"probe {args.name} ready", flush=True)
    stopped = stop.wait(args.exit_after)
    health.stop()
    runtime.leave(0 if stopped else args.exit_code, token, session)
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
