"""CLI of the labsim room: ``ecopilot labsim ...`` runs the simulator stand-in in the foreground.

Same options as ``python -m services.labsim`` (see :mod:`services.labsim.node`).
"""

from __future__ import annotations

import argparse


def _labsim(args: argparse.Namespace) -> int:
    from .node import run

    return run(args)


def register(subparsers) -> None:
    from .options import add_arguments

    p = subparsers.add_parser("labsim", help="simulator stand-in on the UDP path (vehicle + virtual participant)",
                              description="Run labsim: a vehicle on a track driven by a virtual participant, "
                                          "in real time, talking to the UDP adapter (datagram format v1).")
    add_arguments(p)
    p.set_defaults(func=_labsim)
