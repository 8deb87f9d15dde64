"""``ecopilot demo``: the whole platform as separate processes on the built-in circuit.

The infra launcher (:mod:`services.runtime.launcher`) starts an embedded router on a free loopback
port, the recorder, metrics, identification, assistance, driver and vehicle services (one log
each in ``<out>/logs``), supervises them (a killed service is restarted and the restart is
published on ``safety/event``, so the recording says when). The vehicle waits for every other
service's liveliness token, runs the loop (lockstep by default, or real time), and ends the
trial; the metrics service publishes the trial summary; the demo then stops everything (the
recorder last, so the MCAP file is finished), reads the recording back and writes
``<out>/summary.json``: indicators, recording path, message counts, sequence gaps, restarts.
"""

from __future__ import annotations

import dataclasses

import json
import math
import time
from pathlib import Path

from ..jsonio import json_safe
from ..runtime.harness import Collector, launcher_profile
from ..runtime.profile import RunProfile

#: law preference when ``shared`` is not registered
FALLBACK_LAWS = ("tuned", "shared_tuned", "shared", "feedback", "feedforward", "rajamani", "none")
SERVICES = ["recorder", "metrics", "identification", "assistance", "driver", "vehicle"]


def choose_law(wanted: str | None = None) -> tuple[str, str]:
    """(law name, note): ``wanted`` if registered, else the first of :data:`FALLBACK_LAWS` available."""
    from ..errors import InputError
    from ..laws import law_names

    names = law_names()
    if wanted:
        if wanted not in names:
            raise InputError(f"--law: {wanted!r} is not registered; known: {', '.join(names)}")
        return wanted, "as asked"
    for name in FALLBACK_LAWS:
        if name in names:
            return name, ("the shared controller" if name.startswith("shared") or name == "tuned"
                          else f"fallback: no shared law registered, used {name!r}")
    return "none", "fallback: no law registered"



def run_demo(out: str | Path = "out/demo", *, duration: float | None = None, realtime: bool = False, rate_hz: float = 100.0,
             law: str | None = None, rig: str = "demo", track: str = "circuit", remnant_rms: float = 0.0,
             kill: tuple[str, float] | None = None, timeout: float | None = None, echo=print,
             extra_args: dict[str, list[str]] | None = None) -> dict:
    """Run the demo; returns the summary (also written to ``<out>/summary.json``).

    Parameters
    ----------
    duration : simulated seconds on the circuit (> 0); None drives one lap of it (121 s at 18 m/s).
    realtime : wall-clock loop at ``rate_hz`` (100..1000 Hz) instead of lockstep.
    law : assistance law name (default: ``shared``, else the best available).
    kill : ``(service, fraction)`` SIGKILLs that service once ``fraction`` of the steps is
        done (fault-injection; the supervisor restarts it).
    timeout : wall-clock limit of the run phase [s] (default from the duration).
    """
    import os
    import signal

    from ..bus.config import open_session
    from ..runtime.launcher import Launcher
    from ..bus.liveliness import declare_alive
    from ..errors import InputError
    from ..metrics.recording import metrics_of

    if duration is not None and not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise InputError(f"--duration must be > 0 s, got {duration!r}")
    if not (math.isfinite(rate_hz) and 100.0 <= rate_hz <= 1000.0):
        raise InputError(f"--rate must be in [100, 1000] Hz, got {rate_hz!r}")
    t_wall = time.perf_counter()
    import logging

    # NaN indicators (undefined ratios) on metrics topics are expected: keep the demo's output clean
    logging.getLogger("ecopilot.bus").setLevel(logging.ERROR)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    law_name, law_note = choose_law(law)
    dt = 1.0 / rate_hz if realtime else 0.01
    wait = [s for s in SERVICES if s != "vehicle"] + ["demo"]
    run = RunProfile(rig=rig, track=track, duration=None if duration is None else float(duration), dt=dt, mode="realtime" if realtime else "lockstep",
                     law=law_name, remnant_rms=remnant_rms, wait_for=tuple(wait), participant="demo",
                     condition=law_name, metrics_window=5.0)
    n = run.steps()
    import datetime

    from services.recorder.writer import recording_path   # the one name scheme (recordings/README.md)

    now = datetime.datetime.now()
    rec = recording_path(out / "recordings", "demo", law_name, 1, now.date(), time_of_day=now.time())
    rec_args = ["--path", str(rec), "--participant", "demo", "--condition", law_name, "--trial", "1"]
    ident_args = {"identification": ["--models", str(out / "models")]}
    ident_args.update(extra_args or {})
    # observers at nice 19 (REFERENCE section 7: the loop keeps its cores, observers catch up)
    prof = launcher_profile(run, out, SERVICES, recorder_args=rec_args, extra_args=ident_args, nice_observers=19)
    la = Launcher(prof, out=open(out / "launcher.log", "a"))
    echo(f"demo: law {law_name} ({law_note}), {run.mode}, {n} steps of {dt:g} s on {track!r}; logs in {out / 'logs'}")
    session = col = token = None
    summary: dict = {}
    live_trial = None
    ok = False
    t_ready = t_done = None
    try:
        la.start()
        session = open_session(la.router_endpoint)
        col = Collector(session, rig, dt)
        token = declare_alive(session, rig, "demo")
        la.wait_ready()
        t_ready = time.perf_counter()
        limit = timeout if timeout is not None else 60.0 + (n * dt * 1.5 if realtime else n / 200.0)
        deadline = time.monotonic() + limit
        killed = False
        while time.monotonic() < deadline:
            if col.wait_trial(0.05):
                ok = True
                break
            la.supervise_once()
            if kill and not killed and len(col.applied) >= kill[1] * n:
                child = next(c for c in la.children if c.spec.name == kill[0])
                echo(f"demo: SIGKILL {kill[0]} (pid {child.proc.pid}) at step {len(col.applied)}")
                os.kill(child.proc.pid, signal.SIGKILL)
                killed = True
        t_done = time.perf_counter()
        live_trial = col.trial
        got = col.arrays(n) if ok and not realtime and kill is None else None
        status = la.status()
    finally:
        if col is not None:
            col.close()
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        codes = la.stop()
    if not ok:
        raise InputError(f"demo: the run did not finish within the time limit; see {out / 'logs'} "
                         f"(steps applied: {len(col.applied) if col else 0} of {n})")
    from ..recorder.parts import is_finished, recover_in_place, trial_parts

    recovered = []
    for _k, part in trial_parts(rec):   # a recorder that died for good left its last part torn
        if part.is_file() and not is_finished(part):
            r = recover_in_place(part)
            recovered.append({"path": str(part), "messages_kept": r.get("messages")})
            echo(f"demo: {part.name} was left torn by its recorder: recovered in place "
                 f"({r.get('messages')} messages kept, the torn bytes in {part.name}.torn)")
    m = metrics_of(rec)
    reference = _in_process_reference(run, got)
    restarts = {name: s["restarts"] for name, s in status.items()}
    summary = {
        "law": law_name, "law_note": law_note, "mode": run.mode, "dt": dt, "steps": n, "track": track,
        "duration_s": n * dt, "recording": str(rec.resolve()),
        "indicators": m["indicators"],
        "in_process": reference,
        "live_trial_indicators": _indicators_msg(live_trial) if live_trial is not None else None,
        "parts": {**m["parts"], "recovered_by_demo": recovered},
        "recorded_steps": m["steps"], "missing_steps": m["missing_steps"],
        "message_counts": m["message_counts"], "messages": m["messages"],
        "sequence_gaps": m["sequence_gaps"], "sequence_gaps_total": m["sequence_gaps_total"],
        "raw_payloads": m["raw_payloads"], "restarts": restarts, "restart_events": m["restarts"],
        "exit_codes": codes,
        "wall_s": {"total": time.perf_counter() - t_wall, "startup": (t_ready - t_wall) if t_ready else None,
                   "loop": (t_done - t_ready) if (t_done and t_ready) else None},
    }
    summary = json_safe(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _in_process_reference(run, got: dict | None) -> dict:
    """The same scenario in-process (scheme cosim): the driver alone for comparison and, for a
    lockstep run, the largest difference between the distributed run and its in-process twin."""
    import numpy as np

    from ..assistance.laws import scenario_of
    from ..laws import NoAssist
    from ..simulation import simulate

    sc = scenario_of(run)
    alone = simulate(dataclasses.replace(sc, assist=NoAssist())).indicators()
    out: dict = {"driver_alone": {k: alone[k] for k in ("lateral_error_max_m", "lateral_error_mean_m",
                                                         "lateral_error_std_m", "driver_torque_peak_Nm")}}
    if got is not None:
        twin = simulate(sc)
        out["max_abs_difference"] = {k: float(np.max(np.abs(got[k] - twin[k][: got[k].size])))
                                     for k in ("lateral_offset_cg", "driver_torque", "assist_torque")}
    return out


def _indicators_msg(trial) -> dict:
    ind = trial.indicators
    return {f.name: getattr(ind, f.name) for f in ind.DESCRIPTOR.fields} | {"samples": trial.samples}


def print_summary(s: dict, echo=print) -> None:
    ind = s["indicators"]

    def f(v):
        return "n/a" if v is None else f"{v:.3f}"

    echo(f"demo: {s['steps']} steps ({s['mode']}, dt {s['dt']:g} s), law {s['law']} ({s['law_note']})")
    echo(f"  lateral error  max {f(ind['lateral_error_max_m'])} m  mean {f(ind['lateral_error_mean_m'])} m  "
         f"std {f(ind['lateral_error_std_m'])} m")
    echo(f"  sharing        T_co {f(ind['T_co'])}  T_res {f(ind['T_res'])}  T_cont {f(ind['T_cont'])}  "
         f"P_m {f(ind['P_m'])}  P_c {f(ind['P_c'])}")
    echo(f"  torques        driver peak {f(ind['driver_torque_peak_Nm'])} N m  "
         f"assist peak {f(ind['assist_torque_peak_Nm'])} N m")
    echo(f"  recording      {s['recording']} ({s['messages']} messages, {s['sequence_gaps_total']} gaps, "
         f"{s['recorded_steps']} of {s['steps']} steps recorded, {s['missing_steps']} missing within, "
         f"restarts {sum(s['restarts'].values())})")
    parts = s.get("parts") or {}
    if parts.get("count", 1) > 1:
        lost = ", ".join(f"{x['lost_s']:.2f} s lost before part {x['part']} (from the {x['from']})"
                         for x in parts["lost"])
        echo(f"  parts          {parts['count']} parts of one trial (the recorder was restarted): "
             + ", ".join(Path(f).name for f in parts["files"]))
        echo(f"                 {lost}; the indicators are over the parts joined, the "
             f"{s['missing_steps']} steps without recorder left out")
    ref = s.get("in_process") or {}
    if ref.get("driver_alone"):
        a = ref["driver_alone"]
        echo(f"  driver alone   max {f(a['lateral_error_max_m'])} m  mean {f(a['lateral_error_mean_m'])} m  "
             f"std {f(a['lateral_error_std_m'])} m  (same scenario, in-process)")
    if ref.get("max_abs_difference"):
        d = ref["max_abs_difference"]
        echo(f"  in-process     the distributed run equals the in-process co-simulation to "
             f"{max(d.values()):.1e} (y_CG, driver and assist torque)")
    w = s["wall_s"]
    echo(f"  wall time      {w['total']:.2f} s (start-up {w['startup']:.2f} s, loop {w['loop']:.2f} s)")
