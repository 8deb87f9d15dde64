"""CLI of the recorder room: ``ecopilot recover IN OUT``, ``ecopilot replay FILE [--rate X|max]``."""

from __future__ import annotations

import argparse
import json


def _recover(args: argparse.Namespace) -> int:
    from .recover import recover

    rep = recover(args.input, args.output)
    state = "complete file" if rep.complete else f"torn file ({rep.error or 'truncated'})"
    print(f"recovered {rep.messages} messages on {rep.channels} channels, {rep.metadata} metadata, "
          f"{rep.attachments} attachments from a {state} -> {args.output}")
    if args.json:
        print(json.dumps(rep.as_dict()))
    return 0


def _replay(args: argparse.Namespace) -> int:
    from services.bus.config import open_session

    from .replay import parse_rate, replay

    rate = parse_rate(args.rate)
    session = open_session(args.router, lease_ms=1000)
    try:
        rep = replay(args.file, session, rate=rate, rig=args.rig, include_raw=args.include_raw)
    finally:
        session.close()
    print(f"replayed {rep.messages} messages ({rep.span_s:.3f} s recorded) in {rep.wall_s:.3f} s")
    return 0


def register(subparsers) -> None:
    r = subparsers.add_parser("recover", help="repair a torn MCAP recording",
                              description="Read IN up to its tear with mcap's StreamReader and write "
                                          "a valid MCAP file OUT (never overwrites).")
    r.add_argument("input", metavar="IN")
    r.add_argument("output", metavar="OUT")
    r.add_argument("--json", action="store_true", help="also print the report as JSON")
    r.set_defaults(func=_recover)

    p = subparsers.add_parser("replay", help="republish a recording on the bus")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--rate", default="1", help="pace factor (1 = recorded pace) or 'max'")
    p.add_argument("--router", action="append", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--rig", default=None, help="republish under ecopilot/<rig>/ instead of the recorded rig")
    p.add_argument("--include-raw", action="store_true", help="also republish undecodable payloads")
    p.set_defaults(func=_replay)
