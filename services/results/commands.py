"""``ecopilot results render [--check] [--refresh PART ...]``: the README figures from ``docs/results/``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError


def _render(args: argparse.Namespace) -> int:
    from .parts import PARTS, REPO, refresh
    from .render import render_all

    root = Path(args.root).resolve() if args.root else REPO
    parts = list(PARTS) if args.refresh and "all" in args.refresh else (args.refresh or [])
    for p in parts:
        if p not in PARTS:
            raise InputError(f"--refresh: unknown part {p!r}; known: all, {', '.join(PARTS)}")
    for p in parts:
        print(f"refreshing {p} ({PARTS[p][2]}) ...", flush=True)
        print(f"wrote {refresh(p, Path(args.shared), root)}", flush=True)
    problems = render_all(root, check=args.check)
    for line in problems:
        print(line)
    if args.check:
        if problems:
            print(f"{len(problems)} block(s) disagree with docs/results/")
            return 1
        print("every results block agrees with docs/results/")
    elif not problems:
        print("every results block already up to date")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from .parts import PARTS, REPO

    p = sub.add_parser("results", help="README tables and figures from the committed result JSON (docs/results/)")
    rs = p.add_subparsers(dest="results_command", metavar="ACTION", required=True)
    r = rs.add_parser("render", help="rewrite every <!-- results:NAME --> block of the READMEs from docs/results/*.json")
    r.add_argument("--check", action="store_true", help="write nothing; exit 1 naming each block that differs")
    r.add_argument("--refresh", nargs="+", metavar="PART", default=None,
                   help=f"re-run these parts first and rewrite their JSON (slow): all, {', '.join(PARTS)}")
    r.add_argument("--shared", default=str(REPO.parent / "shared"),
                   help="the shared data directory holding data/tracks/livic_satory.csv (default ../shared)")
    r.add_argument("--root", default=None, help=argparse.SUPPRESS)
    r.set_defaults(func=_render)
