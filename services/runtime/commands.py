"""CLI of the runtime room: ``ecopilot up --profile deploy/sim.toml``, ``ecopilot router`` and
``ecopilot demo [--duration S] [--realtime] [--out DIR]``."""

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
    if args.log_dir:
        from dataclasses import replace
        from pathlib import Path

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


def _demo(args: argparse.Namespace) -> int:
    from .demo import print_summary, run_demo

    s = run_demo(args.out, duration=args.duration, realtime=args.realtime, rate_hz=args.rate, law=args.law,
                 rig=args.rig, remnant_rms=args.remnant)
    print_summary(s)
    print(f"wrote {Path(args.out) / 'summary.json'}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("up", help="start the router and services of a profile, supervised",
                              description="Start the router and the services of a TOML profile as separate "
                                          "processes; supervise them until Ctrl-C or SIGTERM.")
    p.add_argument("--profile", required=True, help="TOML profile, e.g. deploy/sim.toml")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--log-dir", default=None, help="override the profile's log_dir")
    p.set_defaults(func=_up)

    r = subparsers.add_parser("router", help="run an embedded zenoh router (foreground)")
    r.add_argument("--listen", action="append", help="endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    r.add_argument("--connect", action="append", help="bridge to another router (repeatable)")
    r.add_argument("--config", default=None, help="zenoh json5 base configuration")
    r.add_argument("--rig", default=None)
    r.set_defaults(func=_router)

    p = subparsers.add_parser("demo", help="run every service as a process on the built-in circuit, print indicators")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time [s] (default: one lap of the built-in circuit, 121 s at 18 m/s)")
    p.add_argument("--realtime", action="store_true", help="wall-clock loop (default lockstep)")
    p.add_argument("--rate", type=float, default=100.0, help="real-time loop rate [Hz], 100..1000")
    p.add_argument("--out", default="out/demo", help="output directory (summary.json, logs, recordings)")
    p.add_argument("--law", default=None, help="assistance law (default: shared_tuned, the tuned shared controller; else the best registered)")
    p.add_argument("--rig", default="demo", help="rig name (key namespace)")
    p.add_argument("--remnant", type=float, default=0.0, help="driver remnant rms [N m]")
    p.set_defaults(func=_demo)
