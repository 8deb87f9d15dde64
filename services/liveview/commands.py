"""``ecopilot liveview``: run the live view bridge (same options as ``python -m services.liveview.node``)."""

from __future__ import annotations

import argparse

#: Options of the runtime service scaffolding (services/runtime/service.py build_parser).
_SERVICE_OPTS = ("rig", "router", "profile", "name", "lease_ms", "log_level")


def _run(args: argparse.Namespace) -> int:
    from .node import add_args, main

    probe = argparse.ArgumentParser(add_help=False)
    add_args(probe)
    names = list(_SERVICE_OPTS) + [a.dest for a in probe._actions]
    argv: list[str] = []
    for name in names:
        value = getattr(args, name, None)
        if value is not None:
            argv += ["--" + name.replace("_", "-"), str(value)]
    return main(argv)


def register(sub: argparse._SubParsersAction) -> None:
    from .node import add_args

    p = sub.add_parser("liveview", help="serve the bus live to Foxglove (WebSocket, protobuf schemas)",
                       description="Live view bridge: subscribes ecopilot/<rig>/** and serves it to Foxglove.")
    p.add_argument("--rig", default=None, help="rig name (default: the profile's run.rig)")
    p.add_argument("--router", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--profile", default=None, help="TOML profile with a [run] table")
    p.add_argument("--name", default=None, help="service name (default liveview)")
    p.add_argument("--lease-ms", type=int, default=None, help="zenoh transport lease [ms]")
    p.add_argument("--log-level", default=None)
    add_args(p)
    p.set_defaults(func=_run)
