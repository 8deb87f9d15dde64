"""Loop benchmarks across processes (for ``ecopilot bench``): each returns a JSON-able dict.

* :func:`bench_lockstep`: lockstep steps/s of vehicle + driver + assistance (optionally with
  the recorder and metrics observers, niced), measured by the vehicle over its loop;
* :func:`bench_loop`: the real-time loop at ``rate_hz`` (1 kHz by default): round trip
  vehicle state published -> assistance command received at the vehicle, p50/p99/max,
  late and lost commands, next to a raw zenoh ping-pong measured in the same run through the
  same router.
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from ..runtime.harness import launcher_profile
from ..runtime.pingpong import summarize
from ..runtime.profile import RunProfile


def _launch(run: RunProfile, out: Path, services: list[str], nice: int, extra: dict | None = None):
    from ..bus.config import open_session
    from ..runtime.launcher import Launcher
    from ..bus.liveliness import declare_alive

    rec_args = ["--path", str(out / "bench.mcap")]
    prof = launcher_profile(run, out, services, recorder_args=rec_args, nice_observers=nice, extra_args=extra)
    la = Launcher(prof, out=open(out / "launcher.log", "a"))
    la.start()
    session = open_session(la.router_endpoint)
    return la, session, declare_alive


def _vehicle_done(log: Path, timeout: float) -> tuple[int, float]:
    pat = re.compile(r"ecopilot-vehicle done steps=(\d+) wall_s=([0-9.]+)")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = pat.search(log.read_text(errors="replace")) if log.exists() else None
        if m:
            return int(m.group(1)), float(m.group(2))
        time.sleep(0.05)   # polling a log file for the end line (the services' own output)
    raise TimeoutError(f"vehicle did not finish within {timeout:g} s (see {log})")


def _default_rt_priority() -> int:
    """``ECOPILOT_BENCH_RT_PRIORITY`` (e.g. 20 for SCHED_FIFO on a shared machine), else 0 (default scheduling)."""
    try:
        return int(os.environ.get("ECOPILOT_BENCH_RT_PRIORITY", "0") or 0)
    except ValueError:
        return 0


def _sched_args(rt_priority: int | None, cpus: str | None) -> list[str]:
    rt_priority = _default_rt_priority() if rt_priority is None else rt_priority
    return (["--rt-priority", str(int(rt_priority))] if rt_priority else []) + (["--cpus", str(cpus)] if cpus else [])


def _loop_args(services: list[str], rt_priority: int, cpus: str | None, extra: dict | None = None) -> dict:
    """Scheduling options for the loop's processes (vehicle, driver, assistance), plus ``extra``."""
    args = {s: _sched_args(rt_priority, cpus) for s in ("vehicle", "driver", "assistance") if s in services}
    for k, v in (extra or {}).items():
        args[k] = args.get(k, []) + list(v)
    return args


def _scheduling(logs: Path, services: list[str], nice: int = 0) -> dict:
    """What each service reported it got (``sched=...`` in its ready line); the observers are
    reniced by the launcher (``nice``), which the recorder does not report itself."""
    out = {}
    for s in services:
        f = logs / f"{s}.log"
        m = re.search(r"ecopilot-\S+ ready .*?sched=(\S+)", f.read_text(errors="replace")) if f.exists() else None
        out[s] = m.group(1) if m else "default"
        if nice and s in ("recorder", "metrics") and out[s] == "default":
            out[s] = f"nice={nice} (launcher)"
    return out


def zenoh_floor(router: str, rig: str, count: int, rate_hz: float, rt_priority: int = 0,
                cpus: str | None = None, timeout: float = 120.0) -> dict:
    """Raw zenoh ping-pong between two processes (``python -m services.runtime.pingpong``) through
    ``router``, with the scheduling options of the loop's processes. ``rate_hz`` 0: back to back."""
    import json
    import subprocess
    import sys

    base = [sys.executable, "-m", "services.runtime.pingpong", "--router", router, "--rig", rig,
            *_sched_args(rt_priority, cpus)]
    pong = subprocess.Popen(base, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        res = subprocess.run(base + ["--name", "ping", "--ping", str(int(count)), "--rate", str(float(rate_hz))],
                             capture_output=True, text=True, timeout=timeout)
    finally:
        pong.terminate()
        try:
            pong.wait(5)
        except subprocess.TimeoutExpired:
            pong.kill()
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    if res.returncode != 0 or not lines:
        raise RuntimeError(f"ping-pong failed (rc {res.returncode}): {res.stderr.strip()[-400:]}")
    return json.loads(lines[-1])


def bench_lockstep(duration: float | None = None, observers: bool = True, nice: int = 19, out: str | None = None,
                   law: str = "none", quick: bool = False, rt_priority: int | None = None,
                   cpus: str | None = None) -> dict:
    """Lockstep steps/s (vehicle loop wall time) for ``duration`` simulated seconds at 100 Hz, next to
    the lockstep floor measured in the same run: back-to-back zenoh ping-pong between two processes
    (one round trip per step, the least a lockstep step costs across processes).

    ``duration`` None: 60 s simulated (``quick``, a few seconds of wall time) or 300 s.
    ``rt_priority`` (SCHED_FIFO; None: ``$ECOPILOT_BENCH_RT_PRIORITY`` or off) and ``cpus`` (pinning)
    apply to vehicle, driver, assistance and the ping-pong processes; ``nice`` to the observers
    (recorder, metrics). Optional: a refusal is reported in ``*_scheduling``, never fatal.
    """
    duration = float(duration if duration is not None else (60.0 if quick else 300.0))
    out_dir = Path(out or tempfile.mkdtemp(prefix="ecopilot-bench-lock-"))
    services = ["assistance", "driver", "vehicle"] + (["recorder", "metrics"] if observers else [])
    waits = tuple(s for s in services if s != "vehicle") + ("bench",)
    run = RunProfile(rig="benchlock", duration=duration, law=law, wait_for=waits)
    la, session, declare_alive = _launch(run, out_dir, services, nice, extra=_loop_args(services, rt_priority, cpus))
    token = None
    try:
        la.wait_ready(60)
        floor = zenoh_floor(la.router_endpoint, "benchlockpp", min(run.steps(), 20000), 0.0, rt_priority, cpus)
        token = declare_alive(session, run.rig, "bench")   # the vehicle starts now
        steps, wall = _vehicle_done(out_dir / "logs" / "vehicle.log", 60 + duration * 5)
    finally:
        if token is not None:
            token.undeclare()
        session.close()
        la.stop()
    rate = steps / wall
    res = {"quick": quick, "lockstep_steps": steps, "lockstep_wall_s": wall, "lockstep_steps_per_s": rate,
           "steps_per_s": rate,
           "zenoh_floor_rtt_p50_ms": floor.get("p50_ms"), "zenoh_floor_rtt_p99_ms": floor.get("p99_ms"),
           "zenoh_floor_rounds_per_s": floor.get("rounds_per_s"),
           "lockstep_ratio_to_floor": rate / floor["rounds_per_s"] if floor.get("rounds_per_s") else None,
           "lockstep_floor": floor, "lockstep_observers": services[3:],
           "lockstep_observer_nice": nice if observers else None, "lockstep_law": law, "cpus": os.cpu_count(),
           "lockstep_scheduling": _scheduling(out_dir / "logs", services, nice if observers else 0), "lockstep_logs": str(out_dir / "logs")}
    return res


def bench_loop(rate_hz: float = 1000.0, duration: float | None = None, observers: bool = False, nice: int = 19,
               out: str | None = None, law: str = "none", quick: bool = False, rt_priority: int | None = None,
               cpus: str | None = None) -> dict:
    """Real-time loop round trip state -> assist command at the vehicle, next to a raw zenoh
    ping-pong at the same rate between two processes, measured in the same run (just before the loop,
    through the same router, with the same scheduling options).

    ``duration`` None: 10 s (``quick``) or 60 s (the issue's figure) of each. ``rt_priority``,
    ``cpus``, ``nice``: see :func:`bench_lockstep`.
    """
    duration = float(duration if duration is not None else (10.0 if quick else 60.0))
    out_dir = Path(out or tempfile.mkdtemp(prefix="ecopilot-bench-rt-"))
    timing = out_dir / "timing.npz"
    services = ["assistance", "driver", "vehicle"] + (["recorder", "metrics"] if observers else [])
    waits = tuple(s for s in services if s != "vehicle") + ("bench",)
    run = RunProfile(rig="benchrt", duration=duration, dt=1.0 / rate_hz, mode="realtime", law=law, wait_for=waits)
    la, session, declare_alive = _launch(run, out_dir, services, nice,
                                         extra=_loop_args(services, rt_priority, cpus,
                                                          {"vehicle": ["--timing", str(timing)]}))
    token = None
    try:
        la.wait_ready(60)
        floor = zenoh_floor(la.router_endpoint, "benchpp", int(duration * rate_hz), rate_hz, rt_priority, cpus,
                            timeout=60 + duration * 3)
        token = declare_alive(session, run.rig, "bench")   # the vehicle starts now
        steps, wall = _vehicle_done(out_dir / "logs" / "vehicle.log", 60 + duration * 5)
        deadline = time.monotonic() + 10
        while not timing.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)   # np.savez finishing the file
        d = np.load(timing)
    finally:
        if token is not None:
            token.undeclare()
        session.close()
        la.stop()
    ok = d["t_cmd"] > 0
    rtt = (d["t_cmd"][ok] - d["t_pub"][ok]) / 1e6
    loop = summarize(rtt, int((~ok).sum()), int(d["t_pub"].size))
    loop.update(late_commands=int(d["late_command"]), late_driver=int(d["late_driver"]),
                period_ms=1000.0 / rate_hz, steps=int(d["steps"]), wall_s=float(d["wall_s"]))
    res = {"quick": quick, "loop_rate_hz": rate_hz, "loop_duration_s": duration,
           "loop_rtt_p50_ms": loop.get("p50_ms"), "loop_rtt_p99_ms": loop.get("p99_ms"),
           "loop_rtt_max_ms": loop.get("max_ms"), "loop_lost": loop["lost"],
           "loop_late_commands": loop["late_commands"],
           "zenoh_floor_rtt_p50_ms": floor.get("p50_ms"), "zenoh_floor_rtt_p99_ms": floor.get("p99_ms"),
           "zenoh_floor_rtt_max_ms": floor.get("max_ms"), "zenoh_floor_lost": floor.get("lost"),
           "loop_p99_ratio_to_floor": None,
           "loop_state_to_assist": loop, "loop_floor": floor, "loop_observers": services[3:],
           "loop_observer_nice": nice if observers else None, "cpus": os.cpu_count(),
           "loop_scheduling": _scheduling(out_dir / "logs", services, nice if observers else 0), "loop_logs": str(out_dir / "logs")}
    if "p99_ms" in loop and floor.get("p99_ms"):
        res["loop_p99_ratio_to_floor"] = loop["p99_ms"] / floor["p99_ms"]
    # issue 5: p99 <= 1 ms, within 1.5x the floor of the same run, zero loss
    res["loop_goal_met"] = bool(loop.get("p99_ms") is not None and loop["p99_ms"] <= 1.0 and loop["lost"] == 0
                                and res["loop_p99_ratio_to_floor"] is not None
                                and res["loop_p99_ratio_to_floor"] <= 1.5)
    return res


def lockstep_equivalence(duration: float = 12.0, law: str | None = None, out: str | None = None) -> dict:
    """Max |distributed lockstep - in-process cosim| on y_CG, driver and assist torque.

    Router, vehicle, driver, assistance and recorder as processes (exact delay, remnant on,
    torque cap and slew limit active); the signals are read back from the recording.
    """
    from ..metrics.recording import loop_signals
    from ..assistance.laws import scenario_of
    from ..simulation import simulate
    from ..demo.core import choose_law

    out_dir = Path(out or tempfile.mkdtemp(prefix="ecopilot-equiv-"))
    law = law or choose_law()[0]
    services = ["recorder", "assistance", "driver", "vehicle"]
    run = RunProfile(rig="equiv", duration=duration, law=law, torque_cap=0.04, torque_slew=0.5, remnant_rms=0.3,
                     seed=7, delay="exact", wait_for=("driver", "assistance", "recorder", "bench"))
    la, session, declare_alive = _launch(run, out_dir, services, 0)
    token = declare_alive(session, run.rig, "bench")
    try:
        la.wait_ready(60)
        steps, wall = _vehicle_done(out_dir / "logs" / "vehicle.log", 60 + duration * 5)
    finally:
        token.undeclare()
        session.close()
        la.stop()
    rec = loop_signals(out_dir / "bench.mcap")
    sim = simulate(scenario_of(run))
    errs = {name: float(np.max(np.abs(rec[name] - sim[name]))) for name in
            ("lateral_offset_cg", "driver_torque", "assist_torque")}
    return {"bench": "lockstep_equivalence", "law": law, "steps": steps, "recorded_steps": int(rec["step"].size),
            "max_abs_error": errs, "limited_steps": int(np.sum(sim["assist_limited"] > 0)),
            "steps_per_s": steps / wall}


if __name__ == "__main__":  # pragma: no cover
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m services.bench.loop")
    ap.add_argument("which", choices=("lockstep", "realtime", "equivalence"))
    ap.add_argument("seconds", type=float, nargs="?", default=None,
                    help="simulated seconds (lockstep, equivalence) or wall seconds (realtime)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--observers", action="store_true", help="also run the recorder and metrics (niced)")
    ap.add_argument("--nice", type=int, default=19, help="observers' nice value")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="SCHED_FIFO priority of the loop processes (default $ECOPILOT_BENCH_RT_PRIORITY or off)")
    ap.add_argument("--cpus", default=None, help="pin the loop processes to these CPUs")
    a = ap.parse_args()
    if a.which == "lockstep":
        r = bench_lockstep(a.seconds, observers=a.observers, nice=a.nice, quick=a.quick, rt_priority=a.rt_priority,
                           cpus=a.cpus)
    elif a.which == "realtime":
        r = bench_loop(duration=a.seconds, observers=a.observers, nice=a.nice, quick=a.quick,
                       rt_priority=a.rt_priority, cpus=a.cpus)
    else:
        r = lockstep_equivalence(a.seconds if a.seconds is not None else 12.0)
    print(json.dumps(r, indent=2))
