"""CLI of the runtime room: ``ecopilot up --profile deploy/sim.toml`` and ``ecopilot router``."""

from __future__ import annotations

import argparse
from pathlib import Path


def _up(args: argparse.Namespace) -> int:
    from .launcher import up
    from .profile import load_launch_profile

    profile = load_launch_profile(args.profile)
    from ..laws import check_run_law  # a misspelt law option fails here, before any service starts
    from ..tomlio import read_toml

    check_run_law(read_toml(args.profile, "profile").get("run", {}), str(args.profile))
    if args.tls:
        from .profile import with_tls

        profile = with_tls(profile)
    if args.log_dir:
        from dataclasses import replace

        profile = replace(profile, log_dir=Path(args.log_dir))
    if args.duration is not None and not args.duration > 0:
        from services.errors import InputError

        raise InputError(f"--duration: {args.duration!r} must be > 0 s")
    return up(profile, duration=args.duration)


def _router(args: argparse.Namespace) -> int:
    from .router import main

    argv = []
    for ep in args.listen or []:
        argv += ["--listen", ep]
    for ep in args.connect or []:
        argv += ["--connect", ep]
    if args.config:
        argv += ["--config", args.config]
    if args.rig:
        argv += ["--rig", args.rig]
    return main(argv)


def register(subparsers) -> None:
    p = subparsers.add_parser("up", help="start the router and services of a profile, supervised",
                              description="Start the router and the services of a TOML profile as separate "
                                          "processes; supervise them until Ctrl-C or SIGTERM.")
    p.add_argument("--profile", required=True, help="TOML profile, e.g. deploy/sim.toml")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--log-dir", default=None, help="override the profile's log_dir")
    p.add_argument("--tls", action="store_true",
                   help="the router on its config's -tls twin (mutual TLS, access control; deploy/lab/ host "
                        "profiles), listening on tls/ for other hosts")
    p.set_defaults(func=_up)

    r = subparsers.add_parser("router", help="run an embedded zenoh router (foreground)")
    r.add_argument("--listen", action="append", help="endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    r.add_argument("--connect", action="append", help="bridge to another router (repeatable)")
    r.add_argument("--config", default=None, help="zenoh json5 base configuration")
    r.add_argument("--rig", default=None)
    r.set_defaults(func=_router)
