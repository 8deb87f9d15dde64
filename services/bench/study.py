"""Bench part of the study room: catalogue and batch-identification throughput, report wall time.

A virtual study (:mod:`services.study.virtual`: 2 participants of the example plan, 6 trials each,
40 s practice and 30 s conditions; quick: 1 participant) is written once into a temporary folder,
then indexed (``study_index_recordings_per_s``), identified at orders 2-3 with ``--jobs 1`` and with
``--jobs 2`` into two fresh catalogues of the same files (``study_identify_recordings_per_s_jobs1``,
``..._jobs2`` and their ratio ``study_identify_jobs2_over_jobs1``, measured in the same run), and
reported (``study_report_wall_s``, without the personal-design simulations).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path


def bench_study(quick: bool = False) -> dict:
    from services.study.batch import identify_catalogue
    from services.study.catalog import index
    from services.study.report import write_report
    from services.study.virtual import simulate_study

    plan = Path(__file__).resolve().parents[2] / "deploy" / "plans" / "example.toml"
    tmp = Path(tempfile.mkdtemp(prefix="ecopilot-bench-study-"))
    try:
        rec = tmp / "rec"
        simulate_study(plan, 2, rec, trial_duration=30.0, practice_duration=40.0, only=["P01"] if quick else None)
        out: dict = {}
        rates = {}
        for jobs in (1, 2):
            db = tmp / f"jobs{jobs}.duckdb"
            ix = index(rec, db)
            if jobs == 1:
                out["study_index_recordings_per_s"] = ix["recordings_per_s"]
                out["study_index_recordings"] = ix["new"]
            r = identify_catalogue(db, orders="2-3", jobs=jobs, starts=2)
            rates[jobs] = r["recordings_per_s"]
            out[f"study_identify_recordings_per_s_jobs{jobs}"] = r["recordings_per_s"]
        out["study_identify_jobs2_over_jobs1"] = rates[2] / rates[1] if rates[1] and rates[2] else None
        t0 = time.perf_counter()
        write_report(tmp / "jobs1.duckdb", tmp / "report.html", manifest=rec / "virtual_study.json", compare=False)
        out["study_report_wall_s"] = time.perf_counter() - t0
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
