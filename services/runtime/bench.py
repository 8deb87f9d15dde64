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

from .harness import launcher_profile
from .pingpong import summarize
from .profile import RunProfile


def _launch(run: RunProfile, out: Path, services: list[str], nice: int, extra: dict | None = None):
    from ..bus.config import open_session
    from ..bus.launcher import Launcher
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


def bench_lockstep(duration: float = 20.0, observers: bool = True, nice: int = 19, out: str | None = None,
                   law: str = "none") -> dict:
    """Lockstep steps/s (vehicle loop wall time) for ``duration`` simulated seconds at 100 Hz."""
    out_dir = Path(out or tempfile.mkdtemp(prefix="ecopilot-bench-lock-"))
    services = ["assistance", "driver", "vehicle"] + (["recorder", "metrics"] if observers else [])
    waits = tuple(s for s in services if s != "vehicle") + ("bench",)
    run = RunProfile(rig="benchlock", duration=duration, law=law, wait_for=waits)
    la, session, declare_alive = _launch(run, out_dir, services, nice)
    token = declare_alive(session, run.rig, "bench")
    try:
        la.wait_ready(60)
        steps, wall = _vehicle_done(out_dir / "logs" / "vehicle.log", 60 + duration * 5)
    finally:
        token.undeclare()
        session.close()
        la.stop()
    return {"bench": "lockstep", "steps": steps, "wall_s": wall, "steps_per_s": steps / wall,
            "observers": services[3:], "observer_nice": nice if observers else None, "law": law,
            "cpus": os.cpu_count(), "logs": str(out_dir / "logs")}


def bench_loop(rate_hz: float = 1000.0, duration: float = 10.0, observers: bool = False, nice: int = 19,
               out: str | None = None, law: str = "none") -> dict:
    """Real-time loop round trip state -> assist command at the vehicle, and a raw ping-pong floor."""
    from ..bus.config import open_session  # noqa: F401  (zenoh imported by the launcher session)
    from .pingpong import ping

    out_dir = Path(out or tempfile.mkdtemp(prefix="ecopilot-bench-rt-"))
    timing = out_dir / "timing.npz"
    services = ["assistance", "driver", "vehicle"] + (["recorder", "metrics"] if observers else [])
    waits = tuple(s for s in services if s != "vehicle") + ("bench",)
    run = RunProfile(rig="benchrt", duration=duration, dt=1.0 / rate_hz, mode="realtime", law=law, wait_for=waits)
    la, session, declare_alive = _launch(run, out_dir, services, nice, extra={"vehicle": ["--timing", str(timing)]})
    import subprocess
    import sys

    pong = subprocess.Popen([sys.executable, "-m", "services.runtime.pingpong", "--router", la.router_endpoint,
                             "--rig", "benchpp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    token = None
    try:
        from ..bus.liveliness import wait_for_services

        wait_for_services(session, "benchpp", ["pong"], 30)
        floor = ping(session, "benchpp", int(duration * rate_hz), rate_hz)
        la.wait_ready(60)
        token = declare_alive(session, run.rig, "bench")   # the vehicle starts now
        steps, wall = _vehicle_done(out_dir / "logs" / "vehicle.log", 60 + duration * 5)
        deadline = time.monotonic() + 10
        while not timing.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        d = np.load(timing)
    finally:
        if token is not None:
            token.undeclare()
        pong.terminate()
        try:
            pong.wait(5)
        except subprocess.TimeoutExpired:
            pong.kill()
        session.close()
        la.stop()
    ok = d["t_cmd"] > 0
    rtt = (d["t_cmd"][ok] - d["t_pub"][ok]) / 1e6
    loop = summarize(rtt, int((~ok).sum()), int(d["t_pub"].size))
    loop.update(late_commands=int(d["late_command"]), late_driver=int(d["late_driver"]),
                period_ms=1000.0 / rate_hz, steps=int(d["steps"]), wall_s=float(d["wall_s"]))
    res = {"bench": "realtime_loop", "rate_hz": rate_hz, "duration_s": duration, "loop_state_to_assist": loop,
           "raw_pingpong": floor, "observers": services[3:], "cpus": os.cpu_count(), "logs": str(out_dir / "logs")}
    if "p99_ms" in loop and "p99_ms" in floor and floor["p99_ms"] > 0:
        res["p99_ratio_to_raw"] = loop["p99_ms"] / floor["p99_ms"]
    return res


def lockstep_equivalence(duration: float = 12.0, law: str | None = None, out: str | None = None) -> dict:
    """Max |distributed lockstep - in-process cosim| on y_CG, driver and assist torque.

    Router, vehicle, driver, assistance and recorder as processes (exact delay, remnant on,
    torque cap and slew limit active); the signals are read back from the recording.
    """
    from ..metrics.recording import loop_signals
    from ..simulation import simulate
    from .demo import choose_law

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
    sim = simulate(run.scenario())
    errs = {name: float(np.max(np.abs(rec[name] - sim[name]))) for name in
            ("lateral_offset_cg", "driver_torque", "assist_torque")}
    return {"bench": "lockstep_equivalence", "law": law, "steps": steps, "recorded_steps": int(rec["step"].size),
            "max_abs_error": errs, "limited_steps": int(np.sum(sim["assist_limited"] > 0)),
            "steps_per_s": steps / wall}


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    which = sys.argv[1] if len(sys.argv) > 1 else "lockstep"
    dur = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
    r = {"lockstep": bench_lockstep, "realtime": lambda d: bench_loop(duration=d),
         "equivalence": lockstep_equivalence}[which](dur)
    print(json.dumps(r, indent=2))
