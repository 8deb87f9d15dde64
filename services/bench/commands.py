"""``ecopilot bench [--quick] --json OUT.json``: run every benchmark part, print a table, write JSON.

Each part is a function returning a dict of figures. A part that cannot run here gives
``null`` for its keys and a reason in ``notes``; the others still run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import time
import traceback
from pathlib import Path

#: (module, function, keys it must provide) in run order.
PARTS = (
    ("services.bench.sim", "bench_sim", ("sim_realtime_factor_dt10ms", "sim_realtime_factor_dt1ms")),
    ("services.bench.parts", "bench_ident",
     ("ident_wall_s_600s_100hz", "ident_pole_error_pct", "sippy_wall_s", "sippy_pole_error_pct")),
    ("services.bench.parts", "bench_synthesis", ("design_wall_s_10_starts", "design_h2_gap_pct", "design_mm_i")),
    ("services.bench.loop", "bench_loop",
     ("loop_rtt_p50_ms", "loop_rtt_p99_ms", "loop_rtt_max_ms", "loop_lost", "zenoh_floor_rtt_p50_ms",
      "zenoh_floor_rtt_p99_ms")),
    ("services.bench.loop", "bench_lockstep", ("lockstep_steps_per_s",)),
    ("services.recorder.bench", "bench_recorder", ("recorder_msgs_per_s", "recorder_lost", "mcap_read_msgs_per_s")),
    ("services.bench.faults", "bench_faults", ("fault_recorder_kill_lost_ms", "fault_assist_kill_fade_ms")),
    ("services.bench.faults", "bench_faults_adapter", ("fault_adapter_stop_torque_ms", "fault_adapter_hup_torque_ms")),
    ("services.bench.soak", "bench_soak", ("soak_rss_growth_pct", "soak_lost")),
    ("services.bench.soak", "bench_multihost", ("multihost_partition_zero_torque_ms", "multihost_rtt_p99_ms")),
    ("services.bench.study", "bench_study",
     ("study_index_recordings_per_s", "study_identify_recordings_per_s_jobs1", "study_identify_recordings_per_s_jobs2",
      "study_identify_jobs2_over_jobs1", "study_report_wall_s")),
)


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
        with open("/proc/meminfo") as fh:
            info["mem_total_kb"] = int(fh.readline().split()[1])
    except OSError:
        pass
    return info


def run_parts(quick: bool, only: list[str] | None = None) -> dict:
    results: dict = {"quick": quick, "machine": machine(), "notes": {}}
    for module, func, keys in PARTS:
        if only and not any(o in func or o in module for o in only):
            continue
        t0 = time.perf_counter()
        try:
            fn = getattr(importlib.import_module(module), func)
            figures = fn(quick=quick)
            results.update(figures)
            for k in keys:
                if k not in figures:
                    results[k] = None
                    results["notes"][k] = f"{module}.{func} did not report it"
        except Exception as exc:  # a part that cannot run is reported, never fatal
            for k in keys:
                results.setdefault(k, None)
            results["notes"][func] = f"{type(exc).__name__}: {exc}".strip()
            if os.environ.get("ECOPILOT_BENCH_DEBUG"):
                traceback.print_exc()
        results[f"{func}_wall_s"] = time.perf_counter() - t0
    return results


def print_table(results: dict) -> None:
    width = max(len(k) for k in results)
    for k, v in results.items():
        if k in ("machine", "notes"):
            continue
        text = "null" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        print(f"{k:<{width}}  {text}")
    for k, v in results["notes"].items():
        print(f"note: {k}: {v}")


def _run(args: argparse.Namespace) -> int:
    if args.rt_priority:
        # the loop benchmarks start vehicle, driver, assistance and the ping-pong floor with SCHED_FIFO
        os.environ["ECOPILOT_BENCH_RT_PRIORITY"] = str(int(args.rt_priority))
    if args.soak is not None:
        if not args.soak > 0:
            from ..errors import InputError

            raise InputError(f"--soak: {args.soak!r} must be > 0 minutes")
        os.environ["ECOPILOT_BENCH_SOAK_MINUTES"] = str(float(args.soak))
    t0 = time.perf_counter()
    results = run_parts(args.quick, args.only)
    results["rt_priority"] = int(args.rt_priority or 0)
    results["bench_wall_s"] = time.perf_counter() - t0
    print_table(results)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        from ..jsonio import json_safe

        Path(args.json).write_text(json.dumps(json_safe(results), indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure speed and dependability, JSON out",
                       description="Run the benchmarks (ratios against baselines measured in the same run).")
    p.add_argument("--quick", action="store_true", help="shorter runs (within about 2 minutes)")
    p.add_argument("--json", default=None, help="write the figures here")
    p.add_argument("--only", nargs="*", default=None, help="run only the parts whose name contains one of these")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="SCHED_FIFO priority for the loop processes and their floor (0: default scheduling); "
                        "refused priorities are reported, never fatal")
    p.add_argument("--soak", type=float, default=None, metavar="MINUTES",
                   help="length of the soak part (1 kHz lab loop with recorder, metrics, live view; "
                        "default 1 minute, 0.5 with --quick)")
    p.set_defaults(func=_run)
