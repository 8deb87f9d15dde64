"""CLI of the demo room: ``ecopilot demo [--duration S] [--realtime] [--out DIR]``."""

from __future__ import annotations

import argparse
from pathlib import Path


def _demo(args: argparse.Namespace) -> int:
    from .core import print_summary, run_demo

    s = run_demo(args.out, duration=args.duration, realtime=args.realtime, rate_hz=args.rate, law=args.law,
                 rig=args.rig, remnant_rms=args.remnant)
    print_summary(s)
    print(f"wrote {Path(args.out) / 'summary.json'}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run every service as a process on the built-in circuit, print indicators")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time [s] (default: one lap of the built-in circuit, 121 s at 18 m/s)")
    p.add_argument("--realtime", action="store_true", help="wall-clock loop (default lockstep)")
    p.add_argument("--rate", type=float, default=100.0, help="real-time loop rate [Hz], 100..1000")
    p.add_argument("--out", default="out/demo", help="output directory (summary.json, logs, recordings)")
    p.add_argument("--law", default=None, help="assistance law (default: tuned, the shipped schedule of ecopilot tune; else the best registered)")
    p.add_argument("--rig", default="demo", help="rig name (key namespace)")
    p.add_argument("--remnant", type=float, default=0.0, help="driver remnant rms [N m]")
    p.set_defaults(func=_demo)
