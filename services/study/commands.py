"""``ecopilot study ...``: a whole study (see services/study/README.md).

``study simulate --plan PLAN --participants N --out DIR [--distributed [--rate HZ]]``  virtual study
    (recordings as sessions write them; in process, or through the lab processes)
``study index DIR --db study.duckdb``                      catalogue every file (incremental)
``study list --db DB [--participant P] [--condition C] [--status S] [--json|--csv]``
``study identify --db DB [--orders 2-6] [--jobs N] [--assist-torque auto|input|ignore]``  batch
    re-identification (resumable), each trial read as ``ecopilot identify`` reads it
``study design --db DB --participant P07 [--from practice]``  personal assistance gains file
``study export --db DB --out DIR``                         long-format tables (CSV and Parquet)
``study report --db DB --out report.html``                 one self-contained HTML report
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from ..jsonio import json_safe


def _echo(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _simulate(a) -> int:
    if a.distributed:
        from .distributed import simulate_distributed

        m = simulate_distributed(a.plan, a.participants, a.out, seed=a.seed, rate=100.0 if a.rate is None else a.rate,
                                 trial_duration=a.trial_duration, practice_duration=a.practice_duration,
                                 only=a.only, echo=None if a.quiet else _echo)
        print(f"{len(m['recordings'])} recordings of {len(m['participants'])} participants in {a.out} through the "
              f"lab processes at {m['rate']:g} Hz ({m['wall_s']:.1f} s); manifest {Path(a.out) / 'virtual_study.json'}")
        return 0
    if a.rate is not None:
        from ..errors import InputError

        raise InputError(f"--rate {a.rate!r} is for --distributed only (the in-process path steps at 100 Hz)")
    from .virtual import simulate_study

    m = simulate_study(a.plan, a.participants, a.out, seed=a.seed, trial_duration=a.trial_duration,
                       practice_duration=a.practice_duration, only=a.only, echo=None if a.quiet else _echo)
    print(f"{len(m['recordings'])} recordings of {len(m['participants'])} participants in {a.out} "
          f"({m['wall_s']:.1f} s); manifest {Path(a.out) / 'virtual_study.json'}")
    return 0


def _index(a) -> int:
    from .catalog import index

    r = index(a.dir, a.db, echo=None if a.quiet else _echo)
    rate = f", {r['recordings_per_s']:.2f} recordings/s" if r["recordings_per_s"] else ""
    print(f"{r['files']} files: {r['new']} new, {r['changed']} changed, {r['unchanged']} unchanged, "
          f"{r['removed']} gone; by status: {', '.join(f'{k} {v}' for k, v in r['by_status'].items())}; "
          f"{r['wall_s']:.2f} s{rate}")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1) + "\n")
    return 0


def _list(a) -> int:
    from .catalog import LIST_COLUMNS, list_recordings

    rows = list_recordings(a.db, a.participant, a.condition, a.status)
    if a.json:
        print(json.dumps(json_safe(rows), indent=1, default=str))
    elif a.csv:
        w = csv.DictWriter(sys.stdout, fieldnames=list(rows[0]) if rows else list(LIST_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if v is None else v for k, v in r.items()})
    else:
        print(f"{'status':10s} {'participant':11s} {'condition':10s} {'trial':>5s} {'dur s':>7s} {'gaps':>5s}  path / reason")
        for r in rows:
            dur = "-" if r["duration_s"] is None else f"{r['duration_s']:.1f}"
            print(f"{r['status']:10s} {r['participant'] or '-':11s} {r['condition'] or '-':10s} "
                  f"{'-' if r['trial'] is None else r['trial']:>5} {dur:>7s} {r['gaps'] if r['gaps'] is not None else '-':>5}  "
                  f"{r['path']}" + (f"  -- {r['reason']}" if r["reason"] else ""))
        print(f"{len(rows)} rows")
    return 0


def _identify(a) -> int:
    from .batch import identify_catalogue

    r = identify_catalogue(a.db, orders=a.orders, jobs=a.jobs, retry_failed=a.retry_failed, limit=a.limit,
                           starts=a.starts, assist=a.assist_torque, echo=None if a.quiet else _echo)
    print(f"identified {r['identified']} recordings ({', '.join(f'{k} {v}' for k, v in r['by_status'].items()) or 'none'}),"
          f" {r['skipped_already_done']} already done; orders {r['orders']}, --assist-torque {r['assist_torque']}, "
          f"--jobs {r['jobs']}, {r['wall_s']:.1f} s"
          + (f", {r['recordings_per_s']:.3f} recordings/s" if r["recordings_per_s"] else ""))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1) + "\n")
    return 0


def _design(a) -> int:
    from .catalog import connect
    from .personal import design_personal

    con = connect(a.db)
    root = con.execute("SELECT value FROM catalogue_info WHERE key = 'root'").fetchone()
    r = design_personal(con, a.participant, a.source, a.study_dir or (root[0] if root else "."), a.out)
    con.close()
    v = r["verification"]
    print(f"{a.participant}: personal design from {r['model']} ({r['from']}, order {r['model_order']}, "
          f"mean FIT {r['model_mean_fit_percent']:.1f} %): stable {v['stable']}, Mm_i {v['input_modulus_margin']:.3f} "
          f"(>= {v['mm_min']:g}) -> " + (f"accepted, {r['gains_file']}" if r["accepted"] else "REJECTED, nothing written"))
    return 0 if r["accepted"] else 1


def _export(a) -> int:
    from .analysis import export_long

    files = export_long(a.db, a.out)
    for f in files:
        print(f)
    return 0


def _report(a) -> int:
    from .report import write_report

    r = write_report(a.db, a.out, manifest=a.manifest, compare=not a.no_compare)
    print(f"wrote {a.out} ({r['bytes']} bytes, {r['figures']} figures, {r['wall_s']:.1f} s)")
    if a.json:
        Path(a.json).write_text(json.dumps(json_safe(r["data"]), indent=1, default=str) + "\n")
    return 0


def register(subparsers) -> None:
    from ..identification.commands import add_assist_option

    s = subparsers.add_parser("study", help="a whole study: catalogue, batch identification, report",
                              description="Catalogue recordings (DuckDB), identify them in batch, personal "
                                          "assistance designs, per-participant/condition results and a report.")
    sub = s.add_subparsers(dest="study_command", metavar="STUDY_COMMAND", required=True)
    db = {"default": "study.duckdb", "help": "catalogue file (DuckDB)"}

    p = sub.add_parser("simulate", help="virtual participants through a plan, recordings as sessions write them")
    p.add_argument("--plan", required=True)
    p.add_argument("--participants", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trial-duration", type=float, default=None, help="override the plan's trial duration [s]")
    p.add_argument("--practice-duration", type=float, default=None, help="override the practice duration [s]")
    p.add_argument("--only", nargs="*", default=None, help="only these participants (e.g. P03 P07)")
    p.add_argument("--distributed", action="store_true",
                   help="through the real processes: ecopilot up (lab profile), labsim, ecopilot session --next")
    p.add_argument("--rate", type=float, default=None, help="--distributed: simulator rate [Hz], 100..1000 (100)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_simulate)

    p = sub.add_parser("index", help="catalogue every file of a folder (incremental)")
    p.add_argument("dir")
    p.add_argument("--db", **db)
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_index)

    p = sub.add_parser("list", help="list the catalogue")
    p.add_argument("--db", **db)
    p.add_argument("--participant", default=None)
    p.add_argument("--condition", default=None)
    p.add_argument("--status", default=None)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--json", action="store_true")
    g.add_argument("--csv", action="store_true")
    p.set_defaults(func=_list)

    p = sub.add_parser("identify", help="batch re-identification over the catalogue (process pool, resumable)")
    p.add_argument("--db", **db)
    p.add_argument("--orders", default="2-6")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--starts", type=int, default=4, help="starting points per fit")
    p.add_argument("--limit", type=int, default=None, help="at most this many recordings")
    p.add_argument("--retry-failed", action="store_true")
    add_assist_option(p)
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_identify)

    p = sub.add_parser("design", help="personal assistance from a participant's identified model")
    p.add_argument("--db", **db)
    p.add_argument("--participant", required=True)
    p.add_argument("--from", dest="source", default="practice", help="'practice' or a condition name")
    p.add_argument("--study-dir", default=None, help="where personal/<P>.gains.json goes (default: the indexed folder)")
    p.add_argument("--out", default=None)
    p.set_defaults(func=_design)

    p = sub.add_parser("export", help="long-format tables (CSV and Parquet) for R or pandas")
    p.add_argument("--db", **db)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_export)

    p = sub.add_parser("report", help="one self-contained HTML report")
    p.add_argument("--db", **db)
    p.add_argument("--out", required=True)
    p.add_argument("--manifest", default=None, help="virtual_study.json (true parameters: ranking, personal vs one size)")
    p.add_argument("--no-compare", action="store_true", help="skip the personal/one-size simulations")
    p.add_argument("--json", default=None, help="also write the report's figures as JSON")
    p.set_defaults(func=_report)
