"""CLI of the adapters room: ``ecopilot adapter ...`` runs the adapter process in the foreground.

Same options as ``python -m services.adapters.node`` (the launcher uses the module form).
"""

from __future__ import annotations

import argparse


def _adapter(args: argparse.Namespace) -> int:
    from .node import run

    return run(args)


def register(subparsers) -> None:
    from .node import add_arguments

    p = subparsers.add_parser("adapter", help="run a simulator/wheel/replay adapter with the safety supervisor",
                              description="Run an adapter: a steering source (UDP simulator, evdev wheel, "
                                          "replay) wired to the bus through the safety supervisor.")
    add_arguments(p)
    p.set_defaults(func=_adapter)
