"""CLI of the session room: ``ecopilot plan`` and ``ecopilot session``.

``ecopilot plan PLAN.toml [--participant P07] [--json]``
    Print the counterbalanced design, or one participant's order (practice first).

``ecopilot session --participant P07 --condition shared50 --trial 3 --profile deploy/lab.toml``
    Run one trial on a running rig (``ecopilot up --profile deploy/lab.toml`` elsewhere):

    1. check the participant, condition (against the plan named in the profile's ``[session]``
       table, if any) and trial number; wait for the services listed in ``[session] wait_for``
       (liveliness);
    2. start a recorder process for this trial (``<out>/<participant>/<participant>_<condition>_
       t<trial>.mcap``, metadata participant/condition/trial/note, the profile and plan attached)
       unless ``--no-record`` (then the profile's own recorder records);
    3. publish ``SessionControl START_TRIAL`` with the metadata on ``session/control``;
    4. show progress, the live indicators (``metrics/live``), the adapter's round trip
       (``metrics/latency``) and every safety event (``safety/event``) on the terminal; keys
       (then Enter): ``e`` emergency stop, ``r`` release it (a ``SafetyCommand`` on
       ``safety/command`` with ``--operator``; the adapters report what they did as safety
       events), ``q`` end the trial;
    5. at the end of the duration, on ``q`` or Ctrl-C: publish ``STOP_TRIAL``, print the trial
       summary if the metrics service sends one, stop the recorder cleanly (its file finished).
"""

from __future__ import annotations

import argparse
import getpass
import json
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..tomlio import read_toml
from .plan import check_participant, load_plan


def _plan(args: argparse.Namespace) -> int:
    plan = load_plan(args.plan)
    if args.participant:
        trials = plan.order(args.participant)
        if args.json:
            print(json.dumps([{"trial": t.index, "condition": t.condition.name, "practice": t.practice,
                               "assistance": t.condition.assistance, "sharing": t.condition.sharing,
                               "duration": t.duration, "repetition": t.repetition} for t in trials], indent=1))
            return 0
        print(f"plan {plan.name}: participant {args.participant}, design row "
              f"{plan.row_of(args.participant) + 1} of {len(plan.design())} ({plan.counterbalance})")
        for t in trials:
            kind = "practice" if t.practice else "trial"
            assist = f"assistance on, sharing {t.condition.sharing:g}" if t.condition.assistance else "assistance off"
            print(f"  {t.index:2d}  {kind:8s}  {t.condition.name:12s}  {assist:32s}  {t.duration:g} s")
        return 0
    rows = plan.design()
    if args.json:
        print(json.dumps([[plan.conditions[i].name for i in r] for r in rows]))
        return 0
    print(f"plan {plan.name}: {len(plan.conditions)} conditions, {plan.counterbalance}, {len(rows)} orders")
    for k, r in enumerate(rows):
        print(f"  row {k + 1:2d}: " + "  ".join(plan.conditions[i].name for i in r))
    return 0


def _load_profile_tables(path: str) -> tuple[Any, dict[str, Any]]:
    from services.bus.profile import load_profile

    prof = load_profile(path)
    data = read_toml(path, "profile")   # load_profile validated it already
    sess = data.get("session", {})
    if not isinstance(sess, dict):
        raise InputError(f"{path}: [session] must be a table")
    bad = sorted(set(sess) - {"plan", "out", "wait_for", "wait_timeout", "recorder_name"})
    if bad:
        raise InputError(f"{path} [session]: unknown key(s) {', '.join(map(repr, bad))}")
    return prof, sess


def _router_endpoint(prof, override: str | None) -> str:
    if override:
        return override
    if prof.router.endpoint:
        return prof.router.endpoint
    ep = prof.router.listen[0]
    if ep.endswith(":0"):
        raise InputError(f"{prof.source} [router] listen = {ep!r} has no fixed port: give --router")
    return ep


class _Keys(threading.Thread):
    """Reads operator keys (one per line) from stdin into a queue."""

    def __init__(self) -> None:
        super().__init__(daemon=True, name="session-keys")
        self.q: queue.Queue[str] = queue.Queue()

    def run(self) -> None:
        try:
            for line in sys.stdin:
                self.q.put(line.strip().lower())
        except (OSError, ValueError):
            pass


def _fmt_indicators(m) -> str:
    i = m.indicators
    return (f"T_co {i.t_co:.2f} T_res {i.t_res:.2f} T_cont {i.t_cont:.2f} P_m {i.p_m:.2f} P_c {i.p_c:.2f} "
            f"|y_CG| max {i.lateral_error_max:.2f} m")


def _fmt_latency(m) -> str:
    if not m.samples:
        return "rtt: no round trip yet"
    return f"rtt p50 {m.p50_ms:.2f} p99 {m.p99_ms:.2f} max {m.max_ms:.2f} ms"


def _kind_name(kind: int) -> str:
    from schemas import safety_pb2

    try:
        return safety_pb2.SafetyEvent.Kind.Name(kind)
    except ValueError:
        return f"kind {kind}"


def _default_operator() -> str:
    try:
        return getpass.getuser()
    except (OSError, KeyError):
        return "operator"


def _session(args: argparse.Namespace) -> int:
    import zenoh

    from schemas import metrics_pb2, safety_pb2, session_pb2
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import wait_for_services, wait_matching
    from services.bus.typed import TypedPublisher, TypedSubscriber

    participant = check_participant(args.participant)
    if args.trial < 1:
        raise InputError(f"--trial {args.trial} must be >= 1")
    prof, sess = _load_profile_tables(args.profile)
    base = Path(args.profile).resolve().parent.parent  # deploy/<file> -> repository root
    plan_path = args.plan or sess.get("plan")
    duration = args.duration
    plan = None
    if plan_path:
        pp = Path(plan_path)
        plan = load_plan(pp if pp.is_absolute() or pp.exists() else base / pp)
        cond = plan.condition(args.condition)
        if duration is None:
            duration = plan.trial_duration
    else:
        check_participant(args.condition)  # same charset as a key chunk
        cond = None
    if duration is None:
        duration = 120.0
    if not duration > 0:
        raise InputError(f"--duration {duration!r} must be > 0 s")
    operator = args.operator if args.operator is not None else _default_operator()
    if not operator.strip() or "\n" in operator:
        raise InputError(f"--operator {operator!r} must be a non-empty name on one line")
    rig = prof.rig
    router = _router_endpoint(prof, args.router)
    out_dir = Path(args.out or sess.get("out", "recordings"))

    session = open_session(router)
    rec_proc = None
    try:
        wait_for = list(sess.get("wait_for", []))
        if wait_for:
            print(f"waiting for {', '.join(wait_for)} on rig {rig} ...", flush=True)
            wait_for_services(session, rig, wait_for, float(sess.get("wait_timeout", 30.0)))
        ctl = TypedPublisher(session, keys.session_control(rig), session_pb2.SessionControl, sender="session")
        cmdp = TypedPublisher(session, keys.safety_command(rig), safety_pb2.SafetyCommand, sender="session",
                              priority=zenoh.Priority.REAL_TIME, express=True)
        live: list[Any] = []
        latency: list[Any] = []
        summary: list[Any] = []
        events: queue.Queue = queue.Queue()
        subs = [
            TypedSubscriber(session, keys.metrics_live(rig), metrics_pb2.MetricsLive, lambda m, k, n: live.append(m)),
            TypedSubscriber(session, keys.metrics_trial(rig), metrics_pb2.TrialSummary,
                            lambda m, k, n: summary.append(m)),
            TypedSubscriber(session, keys.safety_event(rig), safety_pb2.SafetyEvent,
                            lambda m, k, n: events.put(m)),
            TypedSubscriber(session, keys.metrics_latency(rig), metrics_pb2.LatencyStats,
                            lambda m, k, n: latency.append(m)),
        ]
        path = None
        if not args.no_record:
            path = out_dir / participant / f"{participant}_{args.condition}_t{args.trial:02d}.mcap"
            if path.exists():
                raise InputError(f"recording {str(path)!r} exists already: choose another --trial or --out")
            path.parent.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, "-m", "services.recorder.node", "--rig", rig, "--router", router,
                   "--name", f"recorder-{participant}", "--path", str(path), "--participant", participant,
                   "--condition", args.condition, "--trial", str(args.trial), "--note", args.note,
                   "--attach", str(Path(args.profile))]
            if plan is not None:
                cmd += ["--attach", plan.source]
            rec_proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
            line = rec_proc.stdout.readline() if rec_proc.stdout else ""
            if not line.startswith("ecopilot-recorder ready"):
                raise InputError(f"recorder did not start (exit {rec_proc.poll()}): {line.strip()!r}")
        try:
            wait_matching(ctl, float(sess.get("wait_timeout", 30.0)))
        except Exception as exc:
            raise InputError(f"nobody listens on {keys.session_control(rig)} (no recorder?): {exc}") from None

        stop = threading.Event()
        prev = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        keys_thread = _Keys()
        keys_thread.start()
        sharing = f", sharing {cond.sharing:g}" if cond is not None and cond.assistance else ""
        ctl.put(session_pb2.SessionControl(command=session_pb2.SessionControl.START_TRIAL, participant=participant,
                                           condition=args.condition, trial=args.trial, operator_note=args.note))
        print(f"trial started: participant {participant}, condition {args.condition}{sharing}, trial {args.trial}, "
              f"{duration:g} s; rig {rig}" + (f"; recording {path}" if path else ""), flush=True)
        print("keys (then Enter): e = emergency stop, r = release, q = end trial", flush=True)
        t0 = time.monotonic()
        next_print = t0
        ended_by = "duration"
        while not stop.is_set():
            now = time.monotonic()
            if now - t0 >= duration:
                break
            try:
                k = keys_thread.q.get(timeout=min(0.1, max(0.0, t0 + duration - now)))
            except queue.Empty:
                k = None
            if k in ("e", "r"):
                estop = k == "e"
                cmdp.put(safety_pb2.SafetyCommand(
                    command=safety_pb2.SafetyCommand.EMERGENCY_STOP if estop else safety_pb2.SafetyCommand.RELEASE,
                    reason="operator key" if estop else "operator released the emergency stop",
                    operator=operator))
                what = "EMERGENCY STOP sent" if estop else "emergency stop release sent"
                if not cmdp.matching:
                    what += f" -- WARNING: nobody subscribes to {keys.safety_command(rig)} (no adapter running?)"
                print(what, flush=True)
            elif k == "q":
                ended_by = "operator"
                break
            while not events.empty():
                ev = events.get()
                if ev.header.sender != "session":
                    print(f"  safety {_kind_name(ev.kind)} from {ev.header.sender}: {ev.reason}", flush=True)
            if time.monotonic() >= next_print:
                el = time.monotonic() - t0
                bar = "#" * int(20 * el / duration)
                ind = _fmt_indicators(live[-1]) if live else "no live indicators yet"
                rtt = f"  {_fmt_latency(latency[-1])}" if latency else ""
                print(f"[{bar:<20s}] {el:6.1f}/{duration:g} s  {ind}{rtt}", flush=True)
                next_print += 1.0
        if stop.is_set():
            ended_by = "signal"
        for s, h in prev.items():
            signal.signal(s, h)
        stop_seq = ctl.put(session_pb2.SessionControl(command=session_pb2.SessionControl.STOP_TRIAL,
                                                      participant=participant, condition=args.condition,
                                                      trial=args.trial, operator_note=f"ended by {ended_by}"))
        print(f"trial ended ({ended_by}) after {time.monotonic() - t0:.1f} s", flush=True)
        if rec_proc is not None and not _wait_recorded(rec_proc, stop_seq, sender="session", timeout=10.0):
            print("warning: the trial recorder did not confirm the STOP_TRIAL within 10 s", flush=True)
        deadline = time.monotonic() + args.summary_wait
        while not summary and time.monotonic() < deadline:
            time.sleep(0.05)
        if summary:
            print(f"trial summary: {_fmt_indicators(summary[-1])}", flush=True)
        for s in subs:
            s.undeclare()
    finally:
        if rec_proc is not None and rec_proc.poll() is None:
            rec_proc.send_signal(signal.SIGTERM)
            try:
                tail = rec_proc.communicate(timeout=10)[0] or ""
            except subprocess.TimeoutExpired:
                rec_proc.kill()
                tail = rec_proc.communicate()[0] or ""
            fin = [ln for ln in tail.splitlines() if ln.startswith("ecopilot-recorder finished")]
            print(fin[-1] if fin else f"recorder exited with {rec_proc.returncode}", flush=True)
        session.close()
    return 0


def _wait_recorded(rec_proc: subprocess.Popen, seq: int, sender: str, timeout: float) -> bool:
    """Read the recorder's stdout until it confirms it wrote and flushed our session-control
    message ``seq`` (a readiness handshake, not a sleep); False after ``timeout`` s."""
    want = f"ecopilot-recorder recorded session_control seq={seq} sender={sender} "
    found = threading.Event()

    def read() -> None:
        for line in rec_proc.stdout:
            if line.startswith(want):
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    return found.wait(timeout)


def register(subparsers) -> None:
    p = subparsers.add_parser("plan", help="show an experiment plan's counterbalanced orders",
                              description="Print the design of an experiment plan (TOML), or one participant's "
                                          "order of trials (practice first).")
    p.add_argument("plan", help="plan file, e.g. deploy/plans/example.toml")
    p.add_argument("--participant", default=None, help="pseudonym, e.g. P07")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_plan)

    s = subparsers.add_parser("session", help="run one participant trial on a running rig",
                              description="Run one trial: start its recording with the metadata, publish "
                                          "START_TRIAL, show progress, live indicators and safety events, "
                                          "end cleanly (STOP_TRIAL, recording finished).")
    s.add_argument("--participant", required=True, help="pseudonym, e.g. P07 (never a real name)")
    s.add_argument("--condition", required=True, help="condition name from the plan, e.g. shared50")
    s.add_argument("--trial", type=int, required=True, help="trial number (>= 1)")
    s.add_argument("--profile", required=True, help="rig profile, e.g. deploy/lab.toml")
    s.add_argument("--plan", default=None, help="plan file (default: [session] plan of the profile)")
    s.add_argument("--duration", type=float, default=None, help="trial length [s] (default: the plan's)")
    s.add_argument("--router", default=None, help="router endpoint (default: from the profile)")
    s.add_argument("--out", default=None, help="recordings directory (default: [session] out)")
    s.add_argument("--note", default="", help="operator note recorded with the trial")
    s.add_argument("--operator", default=None,
                   help="name put in the e-stop/release SafetyCommand (default: the login name)")
    s.add_argument("--no-record", action="store_true", help="do not start a recorder for this trial")
    s.add_argument("--summary-wait", type=float, default=2.0, help="s to wait for the metrics trial summary")
    s.set_defaults(func=_session)
