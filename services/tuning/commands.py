"""``ecopilot tune``: automated design search over a declared scenario matrix (see :mod:`services.tuning.core`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _tune(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from .core import TuneSpec, run_tune, table

    if args.refresh and not args.report:
        raise InputError("--refresh: give --report RESULT.json (the result whose cells to re-verify)")
    if args.report:
        try:
            result = json.loads(Path(args.report).read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"--report: cannot read {args.report}: {exc}") from None
        if not isinstance(result, dict) or result.get("kind") != "ecopilot.tuning.result":
            raise InputError(f"--report: {args.report} is not a tuning result (kind ecopilot.tuning.result)")
        if args.refresh:
            import shlex

            from ..jsonio import json_safe
            from .core import refresh_result

            if not args.json:
                raise InputError("--refresh: give --json OUT (it may be the --report file itself)")
            argv = ["tune", "--report", args.report, "--refresh", "--json", args.json]
            argv += ["--table", args.table] if args.table else []
            argv += ["--plots", args.plots] if args.plots else []
            result = refresh_result(result, echo=lambda s: print(s, flush=True),
                                    command="ecopilot " + " ".join(shlex.quote(a) for a in argv))
            result = json.loads(json.dumps(json_safe(result)))
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
            print(f"tune: wrote {args.json} (re-verified in {result['refresh']['wall_s']:.0f} s, largest change of "
                  f"a cell figure {result['refresh']['max_abs_change']:.3g})", flush=True)
        if args.table:
            Path(args.table).write_text(table(result))
        print(table(result), end="")
        if args.plots:
            from .core import plot_fronts

            print(f"wrote {plot_fronts(result, args.plots)}")
        return 0
    if not args.spec or not args.json:
        raise InputError("tune: give SPEC.toml and --json OUT (or --report RESULT.json)")
    spec = TuneSpec.from_toml(args.spec)
    if args.trials is not None or args.jobs is not None:
        import dataclasses

        s = spec.search
        s = dataclasses.replace(s, trials=args.trials if args.trials is not None else s.trials,
                                jobs=args.jobs if args.jobs is not None else s.jobs)
        spec = dataclasses.replace(spec, search=s)
        spec.validate("command line")
    import shlex
    import sys

    result = run_tune(spec, args.json, storage=args.storage, schedules_dir=args.schedules, before=not args.no_before,
                      echo=lambda s: print(s, flush=True),
                      command="ecopilot " + " ".join(shlex.quote(a) for a in (getattr(args, "argv", None) or sys.argv[1:])))
    if args.table:
        Path(args.table).write_text(table(result))
    if args.plots:
        from ..assistance.compare import matrix_heatmaps
        from .core import plot_fronts

        files = [plot_fronts(result, args.plots)] + matrix_heatmaps(result, Path(args.plots))
        print(f"wrote {', '.join(files)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="automatic design search over a scenario matrix -> gain schedules",
                       description="Search the shared controller's design levers (weights, preview, damping floor, "
                                   "sharing level) per driver and speed node against a declared scenario matrix "
                                   "(optuna TPE, resumable SQLite studies, parallel), write a tuned schedule per "
                                   "driver and verify every cell of the matrix (held-out cells included).")
    p.add_argument("spec", nargs="?", help="tuning spec TOML ([matrix], [space], [goal], [search])")
    p.add_argument("--json", help="result JSON (nodes, fronts, per-cell verification)")
    p.add_argument("--storage", default=None, help="directory of the SQLite studies (default OUT.studies); "
                                                   "a second run with the same one resumes")
    p.add_argument("--schedules", default=None, help="directory for tuned_<driver>.json (default next to --json)")
    p.add_argument("--trials", type=int, default=None, help="override [search] trials per node")
    p.add_argument("--jobs", type=int, default=None, help="override [search] jobs (processes)")
    p.add_argument("--no-before", action="store_true", help="do not evaluate the previous law (shared_tuned)")
    p.add_argument("--table", default=None, help="also write the per-cell markdown table here")
    p.add_argument("--plots", default=None, help="directory for the trade-off chart of every node (tuning_fronts.png)")
    p.add_argument("--report", default=None, help="print the per-cell table of a result JSON and exit "
                                                   "(with --table, also write it there)")
    p.add_argument("--refresh", action="store_true",
                   help="with --report R --json OUT: re-verify every cell of R from its spec and shipped schedules "
                        "(no search; adds the per-cell P_m ceiling at the cap and the steady offset) and write OUT")
    p.set_defaults(func=_tune)
