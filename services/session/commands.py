"""CLI of the session room: ``ecopilot plan`` and ``ecopilot session``.

``ecopilot plan PLAN.toml [--participant P07] [--json]``
    Print the counterbalanced design, or one participant's order (practice first).

``ecopilot session --participant P07 --next --profile deploy/lab.toml [--plan PLAN] [--duration S]``
    Run the participant's next trial of the plan on a running rig (``ecopilot up --profile
    deploy/lab.toml`` elsewhere). ``--condition C --trial N`` instead names the trial: it must be
    the next one of the counterbalanced order (and its condition), else it is refused unless
    ``--force``. Without a plan (none in ``--plan`` nor ``[session] plan``) ``--condition`` and
    ``--trial`` are labels only and no settings are sent.

    1. choose the trial from the participant's progress file (:mod:`services.session.progress`,
       ``<out>/<participant>_<plan>_progress.json``; a trial left ``running`` by a session that
       crashed counts as interrupted and is run again); wait for ``[session] wait_for``
       (liveliness);
    2. start the trial's recorder (file name from
       ``services.recorder.writer.recording_path(out, participant, condition, trial)``) in its own
       process session, so the terminal's Ctrl-C reaches only this command, which then stops the
       trial in order; attached: the profile, the plan, the UDP channel map ([adapter]
       channel_map), the condition's gains file and ``<file stem>.trial.json`` (condition
       settings, software version, git commit, paths and digests); handshake: NOTE messages until
       the recorder confirms one (its output: ``<stem>.recorder.log``);
    3. publish ``START_TRIAL`` with the condition's settings (``SessionControl.settings``; the
       assistance applies them at the trial start; also as ``settings=<json>`` in the note, so
       the recording's metadata has them);
    4. the operator console (:mod:`services.session.console`): progress and live indicators
       (``metrics/live``) once a second, round trip (``metrics/latency``), safety events
       summarised (first of each kind at once, then counts and the latest), warnings within 1 s
       when driver input stops, a restart is reported, or a watched service (``wait_for`` and the
       assistance, ``[session] assistance`` names it if not "assistance") loses its liveliness; keys (then Enter, when there is a stdin): ``e``
       emergency stop, ``r`` release, ``q`` end the trial. Runs without a terminal (stdin closed
       or /dev/null) for the duration;
    5. at the end of the duration, on ``q`` or on SIGINT/SIGTERM/SIGHUP (Ctrl-C of the whole
       process group): publish ``STOP_TRIAL`` (note ``ended_by=.. valid=..``), wait until the
       recorder confirms it, print the metrics summary, stop the recorder (file finished), update
       the progress file and ``<stem>.trial.json``.

    Exit status: 0 the trial ran and is valid; 3 the trial ran but is INVALID (driver input
    stopped or never came, a restart, the assistance absent in an assisted condition, the
    recorder died): marked ``invalid`` in the progress file (``--next`` runs it again), in the
    STOP_TRIAL note and in ``.trial.json``; 128+signal when stopped by a signal (trial
    ``interrupted``, run again by ``--next``); 2 bad input (nothing started).
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..tomlio import read_toml
from .console import OperatorConsole, fmt_indicators
from .plan import check_participant, load_plan
from .progress import Progress


def _plan(args: argparse.Namespace) -> int:
    plan = load_plan(args.plan)
    if args.participant:
        trials = plan.order(args.participant)
        if args.json:
            print(json.dumps([{"trial": t.index, "condition": t.condition.name, "practice": t.practice,
                               "assistance": t.condition.assistance, "sharing": t.condition.sharing,
                               "duration": t.duration, "repetition": t.repetition,
                               "settings": t.condition.settings.as_dict()} for t in trials], indent=1))
            return 0
        print(f"plan {plan.name}: participant {args.participant}, design row "
              f"{plan.row_of(args.participant) + 1} of {len(plan.design())} ({plan.counterbalance})")
        for t in trials:
            kind = "practice" if t.practice else "trial"
            assist = t.condition.settings.describe()
            print(f"  {t.index:2d}  {kind:8s}  {t.condition.name:12s}  {assist:48s}  {t.duration:g} s")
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
    from services.runtime.profile import load_launch_profile as load_profile

    prof = load_profile(path)
    data = read_toml(path, "profile")   # load_profile validated it already
    sess = data.get("session", {})
    if not isinstance(sess, dict):
        raise InputError(f"{path}: [session] must be a table")
    bad = sorted(set(sess) - {"plan", "out", "wait_for", "wait_timeout", "assistance"})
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
    """Reads operator keys (one per line) from stdin into a queue; nothing without a stdin
    (closed, /dev/null: the session then runs for its duration or until a signal)."""

    def __init__(self) -> None:
        super().__init__(daemon=True, name="session-keys")
        self.q: queue.Queue[str] = queue.Queue()

    def run(self) -> None:
        stream = sys.stdin
        if stream is None:
            return
        try:
            for line in stream:
                self.q.put(line.strip().lower())
        except (OSError, ValueError):
            pass


class _Stopper:
    """SIGINT, SIGTERM and SIGHUP set an event (the session then orchestrates the stop)."""

    SIGNALS = tuple(s for s in (getattr(signal, "SIGINT", None), getattr(signal, "SIGTERM", None),
                                getattr(signal, "SIGHUP", None)) if s is not None)

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signals: list[int] = []
        self._prev: dict[int, Any] = {}

    def install(self) -> "_Stopper":
        for s in self.SIGNALS:
            self._prev[s] = signal.signal(s, self._on)
        return self

    def _on(self, signum, frame) -> None:  # noqa: ARG002
        self.signals.append(signum)
        self.event.set()

    def restore(self) -> None:
        for s, h in self._prev.items():
            signal.signal(s, h)
        self._prev.clear()

    @property
    def name(self) -> str:
        return signal.Signals(self.signals[0]).name if self.signals else ""


#: the recorder is started through this shim: its own session (the terminal's Ctrl-C does not
#: reach it; the session stops it after STOP_TRIAL is recorded) and SIGTERM when the session dies
_RECORDER_SHIM = (
    "import ctypes, os, signal, sys\n"
    "try:\n"
    "    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG\n"
    "except Exception:\n"
    "    pass\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(3)  # the session is gone already\n"
    "os.execv(sys.executable, [sys.executable, '-m', 'services.recorder.node', *sys.argv[2:]])\n"
)


class _Recorder:
    """The trial's recorder process and what it says (ready, recorded session control).

    Its stdout goes to a log file next to the recording (``<stem>.recorder.log``), which this
    class follows: not a pipe, so a recorder whose session died (killed) still prints, gets its
    parent-death SIGTERM and finishes the file."""

    _ACK = re.compile(r"^ecopilot-recorder recorded session_control seq=(\d+) sender=(\S+) ")

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = Path(log_path)
        out = open(self.log_path, "w")
        try:
            self.proc = subprocess.Popen([sys.executable, "-c", _RECORDER_SHIM, str(os.getpid()), *args],
                                         stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                                         start_new_session=True)
        finally:
            out.close()
        self.cond = threading.Condition()
        self.lines: list[str] = []
        self.acks: set[tuple[int, str]] = set()
        self.eof = False
        threading.Thread(target=self._read, daemon=True, name="recorder-out").start()

    def _read(self) -> None:
        with open(self.log_path) as fh:
            buf = ""
            while True:
                chunk = fh.readline()
                if chunk:
                    buf += chunk
                    if not buf.endswith("\n"):
                        continue
                    line, buf = buf.rstrip("\n"), ""
                    m = self._ACK.match(line)
                    with self.cond:
                        self.lines.append(line)
                        if m:
                            self.acks.add((int(m.group(1)), m.group(2)))
                        self.cond.notify_all()
                    continue
                if self.proc.poll() is not None:
                    rest = fh.read()
                    if not rest:
                        break
                    buf += rest
                    continue
                time.sleep(0.01)
        with self.cond:
            if buf:
                self.lines.append(buf.rstrip("\n"))
            self.eof = True
            self.cond.notify_all()

    def _wait(self, pred, timeout: float):
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                r = pred()
                if r or self.eof:
                    return r
                left = deadline - time.monotonic()
                if left <= 0:
                    return r
                self.cond.wait(left)

    def wait_ready(self, timeout: float) -> str | None:
        return self._wait(lambda: next((ln for ln in self.lines if ln.startswith("ecopilot-recorder ready")), None),
                          timeout)

    def wait_ack(self, seq: int, sender: str, timeout: float) -> bool:
        """True once the recorder wrote and flushed our session-control message ``seq``."""
        return bool(self._wait(lambda: (seq, sender) in self.acks, timeout))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> str:
        """SIGTERM (the recorder finishes its file), wait; the ``finished`` line or the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._wait(lambda: False, 2.0)   # until EOF of its stdout
        fin = [ln for ln in self.lines if ln.startswith("ecopilot-recorder finished")]
        return fin[-1] if fin else f"recorder exited with {self.proc.returncode}"


def _default_operator() -> str:
    try:
        return getpass.getuser()
    except (OSError, KeyError):
        return "operator"


def _git_commit(root: Path) -> str:
    """``<sha>`` (``+dirty`` if tracked files changed) of the software's tree, or ``unknown``."""
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        if sha.returncode != 0:
            return "unknown"
        st = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                            capture_output=True, text=True, timeout=10)
        return sha.stdout.strip() + ("+dirty" if st.returncode == 0 and st.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _resolve(path: str, *bases: Path) -> Path | None:
    p = Path(path)
    for c in ([p] if p.is_absolute() else [p, *(b / p for b in bases)]):
        if c.is_file():
            return c
    return None


def _choose_trial(args, plan, progress):
    """``(Trial, warnings)`` the session runs: ``--next`` or ``--condition/--trial`` checked
    against the participant's order (refused out of order without ``--force``)."""
    nxt = progress.next_trial()
    notes = []
    for e in progress.unfinished():
        notes.append(f"trial {e['trial']} ({e['condition']}) was left running by a session that ended without "
                     f"finishing it (file {e.get('path') or 'none'} kept): it counts as interrupted")
    if args.next:
        if nxt is None:
            raise InputError(f"participant {progress.participant} has done all {len(progress.order)} trials of plan "
                             f"{plan.name} ({progress.path})")
        t = nxt
        if args.trial is not None and args.trial != t.index:
            raise InputError(f"--next is trial {t.index} ({t.condition.name}), not --trial {args.trial}")
        if args.condition is not None and args.condition != t.condition.name:
            raise InputError(f"--next is trial {t.index} ({t.condition.name}), not --condition {args.condition}")
        return t, notes
    if args.trial is None or args.condition is None:
        raise InputError("give --next (the participant's next trial in the plan) or both --condition and --trial")
    plan.condition(args.condition)   # names the known ones if unknown
    t = progress.trial(args.trial)
    if t.condition.name != args.condition:
        msg = (f"trial {t.index} of {progress.participant} is {t.condition.name!r} in the counterbalanced order, "
               f"not {args.condition!r}")
        if not args.force:
            raise InputError(msg + " (--force to run it anyway)")
        notes.append("forced: " + msg)
        from dataclasses import replace

        t = replace(t, condition=plan.condition(args.condition))
    if progress.done(t.index):
        msg = f"trial {t.index} of {progress.participant} is done already"
        if not args.force:
            raise InputError(msg + " (--force to run it again, in a new file)")
        notes.append("forced: " + msg)
    elif nxt is not None and t.index != nxt.index:
        msg = f"the next trial of {progress.participant} is {nxt.index} ({nxt.condition.name}), not {t.index}"
        if not args.force:
            raise InputError(msg + " (--force to run it out of order)")
        notes.append("forced: " + msg)
    return t, notes


def _session(args: argparse.Namespace) -> int:
    participant = check_participant(args.participant)
    if args.trial is not None and args.trial < 1:
        raise InputError(f"--trial {args.trial} must be >= 1")
    prof, sess = _load_profile_tables(args.profile)
    profile_data = read_toml(args.profile, "profile")
    base = Path(args.profile).resolve().parent.parent  # deploy/<file> -> repository root
    plan_path = args.plan or sess.get("plan")
    out_dir = Path(args.out or sess.get("out", "recordings"))
    plan = progress = trial = None
    notes: list[str] = []
    if plan_path:
        pp = Path(plan_path)
        plan = load_plan(pp if pp.is_absolute() or pp.exists() else base / pp)
        progress = Progress(out_dir, participant, plan)
        trial, notes = _choose_trial(args, plan, progress)
        condition, index = trial.condition.name, trial.index
        settings = trial.condition.settings.resolved(Path(plan.source).resolve().parent)
        _check_settings(settings, prof_run=_run_table(profile_data), profile=args.profile)
        duration = args.duration if args.duration is not None else trial.duration
    else:
        if args.next:
            raise InputError("--next needs a plan (--plan or [session] plan in the profile)")
        if args.condition is None or args.trial is None:
            raise InputError("give --condition and --trial (or a plan and --next)")
        condition, index = check_participant(args.condition), args.trial   # same charset as a key chunk
        settings = None
        duration = args.duration if args.duration is not None else 120.0
    if not duration > 0:
        raise InputError(f"--duration {duration!r} must be > 0 s")
    if not args.input_stall > 0:
        raise InputError(f"--input-stall {args.input_stall!r} must be > 0 s")
    operator = args.operator if args.operator is not None else _default_operator()
    if not operator.strip() or "\n" in operator:
        raise InputError(f"--operator {operator!r} must be a non-empty name on one line")
    router = _router_endpoint(prof, args.router)
    stopper = _Stopper().install()
    try:
        if progress is not None:
            with progress.lock():
                return _run_trial(args, prof, sess, profile_data, base, plan, progress, trial, condition, index,
                                  settings, duration, operator, router, out_dir, notes, stopper)
        return _run_trial(args, prof, sess, profile_data, base, plan, None, None, condition, index, settings,
                          duration, operator, router, out_dir, notes, stopper)
    finally:
        stopper.restore()


def _run_table(data: dict) -> dict:
    run = data.get("run", {})
    return run if isinstance(run, dict) else {}


def _check_settings(settings, prof_run: dict, profile: str) -> None:
    """The condition's law must exist and its cap must not exceed the profile's (never loosened)."""
    if settings.law:
        from services.simulation.laws import law_names

        import services.assistance.laws  # noqa: F401  registers the room's laws
        if settings.law not in law_names():
            raise InputError(f"condition law = {settings.law!r} is not a registered law; known: "
                             f"{', '.join(law_names())}")
    cap = prof_run.get("torque_cap")
    if settings.torque_cap is not None and isinstance(cap, (int, float)) and settings.torque_cap > cap:
        raise InputError(f"condition torque_cap = {settings.torque_cap:g} N m exceeds {profile} run.torque_cap = "
                         f"{cap:g} N m (a condition never loosens the bound)")


def _run_trial(args, prof, sess, profile_data, base, plan, progress, trial, condition, index, settings, duration,
               operator, router, out_dir, notes, stopper) -> int:
    import zenoh

    from schemas import driver_pb2, metrics_pb2, safety_pb2, session_pb2
    from services import __version__
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import AliveMonitor, wait_for_services, wait_matching
    from services.bus.typed import TypedPublisher, TypedSubscriber
    from services.jsonio import write_json
    from services.recorder.writer import recording_path

    C = session_pb2.SessionControl
    rig = prof.rig
    participant = args.participant
    for n in notes:
        print(f"note: {n}", flush=True)
    session = open_session(router)
    rec = None
    entry = None
    subs: list[Any] = []
    mon = None
    ended_by = "startup"
    try:
        wait_for = list(sess.get("wait_for", []))
        wait_timeout = float(sess.get("wait_timeout", 30.0))
        if wait_for:
            print(f"waiting for {', '.join(wait_for)} on rig {rig} ...", flush=True)
            _interruptible(lambda: wait_for_services(session, rig, wait_for, wait_timeout), stopper)
        ctl = TypedPublisher(session, keys.session_control(rig), C, sender="session")
        cmdp = TypedPublisher(session, keys.safety_command(rig), safety_pb2.SafetyCommand, sender="session",
                              priority=zenoh.Priority.REAL_TIME, express=True)
        live: list[Any] = []
        latency: list[Any] = []
        summary: list[Any] = []
        console_box: list[Any] = []
        early_events: list[Any] = []

        def on_event(m, k, n):  # noqa: ARG001
            if console_box:
                console_box[0].on_event(m, time.monotonic())
            else:
                early_events.append(m)

        def on_driver(m, k, n):  # noqa: ARG001
            if console_box:
                console_box[0].on_driver(time.monotonic())

        def on_alive(name, up):
            if console_box:
                console_box[0].on_alive(name, up, time.monotonic())

        subs = [
            TypedSubscriber(session, keys.metrics_live(rig), metrics_pb2.MetricsLive, lambda m, k, n: live.append(m),
                            drop_non_finite=False),
            TypedSubscriber(session, keys.metrics_trial(rig), metrics_pb2.TrialSummary,
                            lambda m, k, n: summary.append(m), drop_non_finite=False),
            TypedSubscriber(session, keys.safety_event(rig), safety_pb2.SafetyEvent, on_event,
                            drop_non_finite=False),
            TypedSubscriber(session, keys.metrics_latency(rig), metrics_pb2.LatencyStats,
                            lambda m, k, n: latency.append(m)),
            TypedSubscriber(session, keys.driver_input(rig), driver_pb2.DriverInput, on_driver,
                            drop_non_finite=False),
        ]
        mon = AliveMonitor(session, rig, on_alive)
        watched = [s for s in dict.fromkeys([*wait_for, str(sess.get("assistance", "assistance"))])]

        path = None
        meta_path = None
        software = {"software_version": __version__, "git_commit": _git_commit(Path(__file__).resolve().parents[2])}
        if not args.no_record:
            path = recording_path(out_dir, participant, condition, index)
            path.parent.mkdir(parents=True, exist_ok=True)
            meta_path = path.with_name(path.stem + ".trial.json")
            attach = [Path(args.profile)]
            if plan is not None:
                attach.append(Path(plan.source))
            adapter = profile_data.get("adapter", {})
            cmap = adapter.get("channel_map") if isinstance(adapter, dict) else None
            cmap_path = _resolve(cmap, base) if isinstance(cmap, str) else None
            if cmap_path is not None:
                attach.append(cmap_path)
            if settings is not None and settings.gains:
                attach.append(Path(settings.gains))
            trial_doc = {
                "kind": "ecopilot.trial", "version": 1, "participant": participant, "condition": condition,
                "trial": index, "practice": bool(trial.practice) if trial else False,
                "repetition": trial.repetition if trial else 1, "duration_s": duration,
                "plan": plan.name if plan else "", "plan_source": plan.source if plan else "",
                "settings": settings.as_dict() if settings is not None else None,
                "gains": settings.gains if settings is not None else "",
                "gains_sha256": settings.gains_sha256 if settings is not None else "",
                "channel_map": str(cmap_path) if cmap_path else "", "profile": str(args.profile),
                "rig": rig, "operator": operator, "note": args.note, **software, "notes": notes,
                "recording": str(path)}
            write_json(meta_path, trial_doc)
            attach.append(meta_path)
            cmd = ["--rig", rig, "--router", router, "--name", f"recorder-{participant}", "--path", str(path),
                   "--participant", participant, "--condition", condition, "--trial", str(index),
                   "--note", args.note]
            for a in dict.fromkeys(str(x) for x in attach):
                cmd += ["--attach", a]
            rec = _Recorder(cmd, path.with_name(path.stem + ".recorder.log"))
            line = rec.wait_ready(wait_timeout)
            if not line:
                raise InputError(f"trial recorder did not start (exit {rec.proc.poll()}): "
                                 f"{' | '.join(rec.lines[-3:])!r}")
            # handshake: a NOTE until the trial recorder confirms it (its subscription is up)
            deadline = time.monotonic() + wait_timeout
            while True:
                seq = ctl.put(C(command=C.NOTE, participant=participant, condition=condition, trial=index,
                                operator_note="session: preparing trial"))
                if rec.wait_ack(seq, "session", 0.25):
                    break
                if stopper.event.is_set():
                    raise KeyboardInterrupt
                if time.monotonic() > deadline or not rec.alive():
                    raise InputError(f"the trial recorder did not record our session control within "
                                     f"{wait_timeout:g} s (exit {rec.proc.poll()})")
        else:
            try:
                _interruptible(lambda: wait_matching(ctl, wait_timeout), stopper)
            except InputError:
                raise
            except KeyboardInterrupt:
                raise
            except Exception as exc:
                raise InputError(f"nobody listens on {keys.session_control(rig)} (no recorder?): {exc}") from None
        if stopper.event.is_set():
            raise KeyboardInterrupt
        if progress is not None:
            entry = progress.begin(trial, path, **software)

        keys_thread = _Keys()
        keys_thread.start()
        start = C(command=C.START_TRIAL, participant=participant, condition=condition, trial=index,
                  operator_note=args.note)
        if settings is not None:
            settings.to_message(start.settings)
            start.operator_note = (args.note + " " if args.note else "") + "settings=" + json.dumps(
                settings.as_dict(), separators=(",", ":"), sort_keys=True)
        start.operator_note = (start.operator_note + f" software_version={software['software_version']} "
                               f"git_commit={software['git_commit']}").strip()
        t0 = time.monotonic()
        console = OperatorConsole(t0, args.input_stall, watched=watched,
                                  needs_assistance=settings is None or settings.assistance, alive=mon.snapshot())
        console_box.append(console)
        for ev in early_events:
            console.on_event(ev, t0)
        start_seq = ctl.put(start)
        what = f", {settings.describe()}" if settings is not None else " (no plan: the condition is a label only)"
        kind = "practice trial" if trial is not None and trial.practice else "trial"
        print(f"{kind} started: participant {participant}, condition {condition}{what}, trial {index}, "
              f"{duration:g} s; rig {rig}" + (f"; recording {path}" if path else ""), flush=True)
        if rec is not None and not rec.wait_ack(start_seq, "session", 5.0):
            print("WARNING: the trial recorder did not confirm START_TRIAL within 5 s", flush=True)
        print("keys (then Enter): e = emergency stop, r = release, q = end trial", flush=True)
        next_print = t0 + 1.0
        ended_by = "duration"
        rec_warned = False
        while not stopper.event.is_set():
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
            now = time.monotonic()
            for line in console.tick(now):
                print(line, flush=True)
                if line.startswith("WARNING"):
                    ctl.put(C(command=C.NOTE, participant=participant, condition=condition, trial=index,
                              operator_note=line[:300]))
            if rec is not None and not rec.alive() and not rec_warned:
                rec_warned = True
                print(f"WARNING: the trial recorder exited with {rec.proc.returncode}: the file ends here",
                      flush=True)
                console.invalid.append(f"trial recorder exited with {rec.proc.returncode}")
            if now >= next_print:
                print(console.status(now, duration, live[-1] if live else None, latency[-1] if latency else None),
                      flush=True)
                next_print += 1.0
        if stopper.event.is_set():
            ended_by = stopper.name or "signal"
            print(f"{ended_by}: stopping the trial", flush=True)
        for line in console.tick(time.monotonic()):
            print(line, flush=True)
        valid = not console.invalid
        note = f"ended_by={ended_by} valid={'true' if valid else 'false'}"
        if not valid:
            note += " invalid=" + json.dumps("; ".join(console.invalid))
        stop_seq = ctl.put(C(command=C.STOP_TRIAL, participant=participant, condition=condition, trial=index,
                             operator_note=note))
        elapsed = time.monotonic() - t0
        print(f"trial ended ({ended_by}) after {elapsed:.1f} s", flush=True)
        confirmed = True
        if rec is not None:
            confirmed = rec.wait_ack(stop_seq, "session", 10.0)
            if confirmed:
                print("STOP_TRIAL recorded", flush=True)
            else:
                print("WARNING: the trial recorder did not confirm the STOP_TRIAL within 10 s", flush=True)
        deadline = time.monotonic() + args.summary_wait
        while not summary and time.monotonic() < deadline and not (len(stopper.signals) > 1):
            time.sleep(0.05)
        if summary:
            print(f"trial summary: {fmt_indicators(summary[-1])}", flush=True)
        ev = console.events_summary()
        if ev:
            print(ev, flush=True)
        if rec is not None:
            print(rec.stop(), flush=True)
            rec = None
        if not valid:
            print("WARNING: trial INVALID: " + "; ".join(console.invalid), flush=True)
        if entry is not None:
            status = "done" if valid and ended_by in ("duration", "operator") else (
                "invalid" if not valid else "interrupted")
            progress.finish(entry, status, ended_by=ended_by, elapsed_s=round(elapsed, 3), valid=valid,
                            warnings=list(console.invalid), stop_recorded=confirmed)
            nxt = progress.next_trial()
            print(f"progress: trial {index} {status}; " + (f"next: trial {nxt.index} ({nxt.condition.name})"
                                                           if nxt else "all trials done") + f" ({progress.path})",
                  flush=True)
        if meta_path is not None:
            doc = json.loads(meta_path.read_text())
            doc.update(ended_by=ended_by, elapsed_s=round(elapsed, 3), valid=valid, invalid=list(console.invalid),
                       stop_recorded=confirmed)
            write_json(meta_path, doc)
        if stopper.signals:
            return 128 + stopper.signals[0]
        return 0 if valid else EXIT_INVALID
    except KeyboardInterrupt:
        print(f"{stopper.name or 'interrupt'} before the trial started: nothing started", flush=True)
        if entry is not None:
            progress.finish(entry, "interrupted", ended_by=stopper.name or "signal")
        return 128 + (stopper.signals[0] if stopper.signals else signal.SIGINT)
    finally:
        if rec is not None:
            print(rec.stop(), flush=True)
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if mon is not None:
            try:
                mon.close()
            except Exception:
                pass
        session.close()


#: exit code of a trial that ran to its end but is invalid (driver input stopped, a restart, ...)
EXIT_INVALID = 3


def _interruptible(fn, stopper) -> None:
    """Run a blocking wait in a thread so that a signal interrupts it (KeyboardInterrupt)."""
    box: list[BaseException] = []

    def body():
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001
            box.append(exc)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    while th.is_alive():
        th.join(0.1)
        if stopper.event.is_set():
            raise KeyboardInterrupt
    if box:
        raise box[0]

def register(subparsers) -> None:
    p = subparsers.add_parser("plan", help="show an experiment plan's counterbalanced orders",
                              description="Print the design of an experiment plan (TOML), or one participant's "
                                          "order of trials (practice first).")
    p.add_argument("plan", help="plan file, e.g. deploy/plans/example.toml")
    p.add_argument("--participant", default=None, help="pseudonym, e.g. P07")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_plan)

    s = subparsers.add_parser("session", help="run a participant's trial on a running rig",
                              description="Run one trial (the participant's next with --next): record it with its "
                                          "metadata, publish START_TRIAL with the condition's settings, show "
                                          "progress, live indicators, warnings and safety events, end cleanly "
                                          "(STOP_TRIAL recorded, recording finished, progress saved).")
    s.add_argument("--participant", required=True, help="pseudonym, e.g. P07 (never a real name)")
    s.add_argument("--next", action="store_true", help="run the participant's next trial of the plan")
    s.add_argument("--condition", default=None, help="condition name from the plan, e.g. shared50")
    s.add_argument("--trial", type=int, default=None, help="trial number in the participant's order (>= 1)")
    s.add_argument("--force", action="store_true", help="run a trial out of order or again")
    s.add_argument("--profile", required=True, help="rig profile, e.g. deploy/lab.toml")
    s.add_argument("--plan", default=None, help="plan file (default: [session] plan of the profile)")
    s.add_argument("--duration", type=float, default=None, help="trial length [s] (default: the plan's)")
    s.add_argument("--router", default=None, help="router endpoint (default: from the profile)")
    s.add_argument("--out", default=None, help="recordings directory (default: [session] out)")
    s.add_argument("--note", default="", help="operator note recorded with the trial")
    s.add_argument("--operator", default=None,
                   help="name put in the e-stop/release SafetyCommand (default: the login name)")
    s.add_argument("--no-record", action="store_true", help="do not start a recorder for this trial")
    s.add_argument("--input-stall", type=float, default=0.5,
                   help="s without driver input = stopped (warned, trial invalid)")
    s.add_argument("--summary-wait", type=float, default=2.0, help="s to wait for the metrics trial summary")
    s.set_defaults(func=_session)
