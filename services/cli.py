"""``ecopilot`` command line.

Each room that offers commands has a module ``services/<room>/commands.py`` with a
function ``register(subparsers)`` that adds its sub-commands (each sets
``func=callable(args) -> int``). This module only collects them, so a room adds a
command without touching this file.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import EcopilotError

#: Help order of the rooms that offer commands; a room not named here is still found
#: (any ``services/<room>/commands.py``) and listed after these, alphabetically.
HELP_ORDER = (
    "simulation", "identification", "assistance", "recorder", "metrics",
    "adapters", "labsim", "session", "runtime", "demo", "liveview", "tuning", "bench", "results",
)


def rooms() -> list[str]:
    """Every room with a ``commands`` module: :data:`HELP_ORDER` first, then the others by name."""
    from pathlib import Path

    here = Path(__file__).resolve().parent
    found = {p.parent.name for p in here.glob("*/commands.py")}
    return [r for r in HELP_ORDER if r in found] + sorted(found - set(HELP_ORDER))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ecopilot", description="Haptic shared steering platform for driving research labs."
    )
    from . import __version__
    parser.add_argument("--version", action="version", version=f"ecopilot {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for room in rooms():
        importlib.import_module(f"services.{room}.commands").register(sub)
    _no_abbreviations(parser)
    return parser


def _no_abbreviations(parser: argparse.ArgumentParser) -> None:
    """No option is taken by a prefix: ``study identify --job 2`` was taken as ``--jobs 2`` and,
    without the other options repeated, re-fitted a whole study (newcomer trial)."""
    parser.allow_abbrev = False
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in action.choices.values():
                _no_abbreviations(p)


def _chosen_parser(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.ArgumentParser:
    """The deepest sub-command parser ``argv`` names (``ecopilot rec info ...`` -> ``info``'s)."""
    p = parser
    for tok in argv:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if subs and tok in subs[0].choices:
            p = subs[0].choices[tok]
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args, extra = parser.parse_known_args(argv)
    if extra:   # a misspelt option: the sub-command's usage, not the top level's
        _chosen_parser(parser, argv).error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except EcopilotError as exc:
        print(f"ecopilot {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:   # output piped into head & co.: not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
