"""CLI of the recorder room: ``ecopilot recover IN OUT``, ``ecopilot replay FILE [--rate X|max]`` (exit 1
when a recorder did not confirm every message) and the
``ecopilot rec`` group (``info``, ``export``, ``trim``; see :mod:`services.recorder.tools`)."""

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

    from .reader import check_recording
    from .replay import parse_rate, replay

    rate = parse_rate(args.rate)
    check_recording(args.file)   # a torn or foreign file is an error before any connection
    session = open_session(args.router, lease_ms=1000)
    try:
        rep = replay(args.file, session, rate=rate, rig=args.rig, include_raw=args.include_raw,
                     wait_s=args.wait, confirm_timeout_s=args.confirm_timeout)
    finally:
        session.close()
    print(f"replayed {rep.messages} messages ({rep.span_s:.3f} s recorded) in {rep.wall_s:.3f} s")
    for key, n in sorted(rep.per_topic.items()):
        print(f"  sent {key} {n}")
    if rep.no_subscriber:
        print(f"  no subscriber matched: {', '.join(rep.no_subscriber)}")
    for name, got in sorted(rep.confirmers.items()):
        short = rep.unconfirmed.get(name)
        if short:
            print(f"  NOT confirmed by {name}: missing " + ", ".join(f"{k} {n}" for k, n in sorted(short.items())))
        else:
            print(f"  confirmed by {name}: {sum(got.values())} of {rep.messages} in {rep.confirm_s:.3f} s")
    if not rep.confirmers:
        print("  delivery not confirmed: no recorder answered on ecopilot/<rig>/received/*")
    if args.json:
        print(json.dumps(rep.as_dict()))
    return 1 if rep.unconfirmed else 0


def _rec_info(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .reader import TornRecordingError
    from .tools import format_info, info

    try:
        rep = info(args.file)
    except TornRecordingError as exc:
        if args.json:   # scripts get "torn": true too; the one-line error follows (exit 2)
            doc = json.dumps({"path": str(args.file), "torn": True, "error": str(exc)}, indent=2)
            if args.json == "-":
                print(doc)
            else:
                Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                Path(args.json).write_text(doc)
        raise
    if args.json == "-":
        print(json.dumps(rep, indent=2))
        return 0
    print(format_info(rep))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(rep, indent=2))
        print(f"wrote {out}")
    return 0


def _rec_export(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .tools import export

    src = Path(args.file)
    out = Path(args.out) if args.out else src.with_name(src.stem + "_export")
    files = export(src, out, fmt=args.format, topics=args.topics, trial=args.trial, merged=args.merged,
                   base=args.base)
    print(f"exported {len(files)} table(s) ({args.format}) to {out}: {', '.join(f.name for f in files)}")
    return 0


def _rec_trim(args: argparse.Namespace) -> int:
    from .tools import trim

    rep = trim(args.file, args.output, start_s=args.start, end_s=args.end, trial=args.trial)
    print(f"trimmed {rep.messages} messages ({(rep.end_ns - rep.start_ns) / 1e9:.3f} s window) with "
          f"{rep.schemas} schemas, {rep.channels} channels, {rep.metadata} metadata, {rep.attachments} "
          f"attachments -> {args.output}")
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
    p.add_argument("--wait", type=float, default=5.0,
                   help="[s] to wait for a matching subscriber on every topic before the first message")
    p.add_argument("--confirm-timeout", type=float, default=10.0,
                   help="[s] without progress after which the wait for the recorders' confirmation ends (0: no wait)")
    p.add_argument("--json", action="store_true", help="also print the report as JSON")
    p.set_defaults(func=_replay)

    rec = subparsers.add_parser("rec", help="recording tools: info, export, trim",
                                description="Inspect, export and cut MCAP recordings. A torn or still-"
                                            "recording file is refused with a line naming ecopilot recover.")
    rsub = rec.add_subparsers(dest="rec_command", metavar="SUBCOMMAND")
    rec.set_defaults(func=lambda a: (rec.print_help(), 2)[1])
    i = rsub.add_parser("info", help="duration, topics, rates, gaps, drops, trials, safety events")
    i.add_argument("file", metavar="FILE")
    i.add_argument("--json", default=None, metavar="OUT", help="also write the report as JSON ('-': stdout only)")
    i.set_defaults(func=_rec_info)
    e = rsub.add_parser("export", help="tables for pandas/R: one per topic or merged on one time base")
    e.add_argument("file", metavar="FILE")
    e.add_argument("--format", choices=["csv", "parquet"], default="csv")
    e.add_argument("--topics", nargs="+", default=None, help="keys or suffixes (vehicle/state); default every typed topic")
    e.add_argument("--trial", type=int, default=None, help="only this trial (START_TRIAL to STOP_TRIAL)")
    e.add_argument("--merged", action="store_true", help="one table on the time base of --base (as-of join)")
    e.add_argument("--base", default=None, help="time base topic for --merged (default vehicle/state)")
    e.add_argument("--out", default=None, help="new directory (default FILE's stem + '_export' beside it)")
    e.set_defaults(func=_rec_export)
    t = rsub.add_parser("trim", help="a time window into a new file (schemas, metadata, attachments kept)")
    t.add_argument("file", metavar="FILE")
    t.add_argument("output", metavar="OUT")
    t.add_argument("--start", type=float, default=None, help="[s] after the first message (default: start)")
    t.add_argument("--end", type=float, default=None, help="[s] after the first message (default: end)")
    t.add_argument("--trial", type=int, default=None, help="the window of this trial instead of --start/--end")
    t.set_defaults(func=_rec_trim)
