"""``ecopilot metrics FILE [FILE ...] [--json OUT]``: indicators and bookkeeping of a recording.

A trial recorded in parts (a recorder restarted mid-trial: ``..._t04.mcap``, ``..._t04_part2.mcap``)
is one trial: give its parts, or one of them and the others are found beside it (as ``ecopilot
rec info`` finds them); the indicators are over the parts joined, the steps without recorder
left out (:func:`services.metrics.recording.trial_signals`), and the output says so."""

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
    files = list(args.file)
    out = json_safe(metrics_of(files[0] if len(files) == 1 else files, deadband=args.deadband))
    ind = out["indicators"]
    name = files[0] if len(files) == 1 else " + ".join(files)
    print(f"{name}: {out['steps']} steps, dt {out['dt']:g} s, {out['messages']} messages, "
          f"{out['sequence_gaps_total']} sequence gaps, {len(out['restarts'])} restarts")
    parts = out["parts"]
    if parts["count"] > 1:
        print(f"  {parts['count']} parts of one trial joined: " + ", ".join(Path(f).name for f in parts["files"]))
        print(f"  {parts['lost_s']:.3f} s without recorder between the parts ("
              + ", ".join(f"part {x['part']}: {x['lost_s']:.3f} s from the {x['from']}" for x in parts["lost"])
              + f"); the indicators are over the parts, the {out['missing_steps']} steps left out")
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
    p.add_argument("file", nargs="+", help="MCAP recording, or the parts of one trial (one part finds the others)")
    p.add_argument("--json", default=None, help="write the result as JSON")
    p.add_argument("--deadband", type=float, default=0.0, help="dead-band for the time ratios [N m]")
    p.set_defaults(func=_metrics)
