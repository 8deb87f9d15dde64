"""``ecopilot metrics FILE [--json OUT]``: indicators and bookkeeping of a recording."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from ..jsonio import json_safe


def _metrics(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from .recording import metrics_of

    if not (args.deadband >= 0 and math.isfinite(args.deadband)):
        raise InputError(f"--deadband must be >= 0 N m, got {args.deadband!r}")
    out = json_safe(metrics_of(args.file, deadband=args.deadband))
    ind = out["indicators"]
    print(f"{args.file}: {out['steps']} steps, dt {out['dt']:g} s, {out['messages']} messages, "
          f"{out['sequence_gaps_total']} sequence gaps, {len(out['restarts'])} restarts")
    for k in ("lateral_error_max_m", "lateral_error_mean_m", "lateral_error_std_m", "T_co", "T_res", "T_cont",
              "P_m", "P_c"):
        v = ind.get(k)
        print(f"  {k:22s} {'n/a' if v is None else f'{v:.4f}'}")
    if args.json:
        p = Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(out, indent=2))
        print(f"wrote {p}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("metrics", help="indicators of a recording (MCAP)")
    p.add_argument("file", help="MCAP recording")
    p.add_argument("--json", default=None, help="write the result as JSON")
    p.add_argument("--deadband", type=float, default=0.0, help="dead-band for the time ratios [N m]")
    p.set_defaults(func=_metrics)
