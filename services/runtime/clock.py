"""The clock process of a host: ``python -m services.runtime.clock serve|measure``.

``serve`` answers this host's clock queryable (``ecopilot/<rig>/clock/host/<host>``) until
stopped; ``measure`` prints every host's offset to this one as JSON. The NTP core and the
queryable are in :mod:`services.bus.clock`.
"""

from __future__ import annotations

import json
import sys


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m services.runtime.clock", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("serve", "measure"):
        s = sub.add_parser(name)
        s.add_argument("--rig", required=True)
        s.add_argument("--router", action="append", required=True)
    sub.choices["serve"].add_argument("--host", required=True, help="this host's name (key chunk)")
    sub.choices["serve"].add_argument("--name", default=None, help="liveliness name (default clock-<host>)")
    sub.choices["measure"].add_argument("--rounds", type=int, default=8)
    sub.choices["measure"].add_argument("--hosts", nargs="*", default=None)
    args = p.parse_args(argv)
    from services.errors import EcopilotError

    from ..bus.clock import clock_key, measure_offsets, serve
    from ..bus.config import open_session
    from ..bus.liveliness import declare_alive
    from . import service as runtime

    try:
        session = open_session(args.router)
        if args.cmd == "measure":
            res = measure_offsets(session, args.rig, args.hosts, args.rounds)
            print(json.dumps({h: e.as_dict() for h, e in sorted(res.items())}), flush=True)
            runtime.leave(0, session)
            return 0
        stop = runtime.stop_event()
        q = serve(session, args.rig, args.host)
        token = declare_alive(session, args.rig, args.name or f"clock-{args.host}")
    except EcopilotError as exc:
        print(f"clock: error: {exc}", file=sys.stderr, flush=True)
        return 2
    print(f"ecopilot-clock ready host={args.host} key={clock_key(args.rig, args.host)}", flush=True)
    stop.wait()
    runtime.leave(0, token, q, session)
    return 0


if __name__ == "__main__":
    sys.exit(main())
