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
       settings, software version, git commit, paths and digests; for a ``gains = "personal"``
       condition, ``personal``: the participant's design file under ``--study`` (default:
       ``[session] study``, else the recordings directory), its SHA-256 and provenance);
       handshake: NOTE messages until
       the recorder confirms one (its output: ``<stem>.recorder.log``). With ``[session] recorder =
       "<name>"`` (a lab whose recording PC runs the recorder service, ``deploy/lab/control.toml``)
       no recorder is started here: the session waits for that service's liveliness, handshakes
       with it over its ``received`` queryable (:class:`services.session.client.RemoteRecorder`),
       and that recorder opens the trial's file on its host at START_TRIAL (same name scheme, its
       ``--out``) and finishes it before it confirms STOP_TRIAL; the path it confirms is written
       to the progress file and ``.trial.json`` (kept here, in ``[session] out``, with
       ``recording_host``, ``recording_dir``). If that service becomes unreachable during the trial
       (a network cut and a stopped recorder look alike) the operator is warned, and the trial
       stays valid if it comes back before the end still recording it
       (:class:`services.session.client.RecorderWatch`; the outages in ``.trial.json``
       ``recorder_outages``, what it missed in the file's gap markers);
    3. publish ``START_TRIAL`` with the condition's settings (``SessionControl.settings``; the
       assistance applies them at the trial start) and this software's version and git commit
       (``software_version``, ``git_commit``; the recording's ``session`` metadata has all three);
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
    recorder died, a remote recorder unreachable at the trial's end or back without the trial):
    marked ``invalid`` in the progress file (``--next`` runs it again), in the STOP_TRIAL note
    and in ``.trial.json``; 128+signal when stopped by a signal (trial
    ``interrupted``, run again by ``--next``); 2 bad input (nothing started).
"""

from __future__ import annotations

import argparse
import getpass
import json
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..tomlio import read_toml
from .client import (SENDER, Recorder, RecorderWatch, RemoteRecorder, TrialBus, recorder_args, start_control, stop_note,
                     trial_status)
from .console import OperatorConsole, fmt_indicators, trial_summary, trial_window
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
    bad = sorted(set(sess) - {"plan", "out", "wait_for", "wait_timeout", "assistance", "study", "recorder"})
    if bad:
        raise InputError(f"{path} [session]: unknown key(s) {', '.join(map(repr, bad))}")
    rec = sess.get("recorder")
    if rec is not None:
        from services.bus import keys

        if not isinstance(rec, str):
            raise InputError(f"{path} [session] recorder = {rec!r} must be the name of a recorder service")
        keys.check_chunk("[session] recorder", rec)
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
        from ..runtime.service import StopFlag

        self.event = StopFlag()   # set in a signal handler: takes no lock (an Event's set can deadlock there)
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


def _default_operator() -> str:
    try:
        return getpass.getuser()
    except (OSError, KeyError):
        return "operator"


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
    plan = progress = trial = personal = None
    notes: list[str] = []
    if plan_path:
        pp = Path(plan_path)
        plan = load_plan(pp if pp.is_absolute() or pp.exists() else base / pp)
        progress = Progress(out_dir, participant, plan)
        trial, notes = _choose_trial(args, plan, progress)
        condition, index = trial.condition.name, trial.index
        study_dir = Path(args.study or sess.get("study") or out_dir)
        settings = trial.condition.settings.resolved(Path(plan.source).resolve().parent, participant=participant,
                                                     study_dir=study_dir, where=f"condition {condition}")
        if trial.condition.settings.personal and settings.assistance:
            personal = _personal_record(settings, study_dir, participant, condition)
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
                                  settings, duration, operator, router, out_dir, notes, stopper, personal)
        return _run_trial(args, prof, sess, profile_data, base, plan, None, None, condition, index, settings,
                          duration, operator, router, out_dir, notes, stopper)
    finally:
        stopper.restore()


def _personal_record(settings, study_dir: Path, participant: str, condition: str) -> dict:
    """What the trial metadata says of a ``personal`` condition: the design file used, its
    SHA-256 (the one START_TRIAL carries) and the design's provenance (model, recording,
    verification)."""
    from .conditions import personal_design

    _p, sec = personal_design(study_dir, participant, f"condition {condition}")
    return {"design_file": settings.gains, "design_sha256": settings.gains_sha256, "study_dir": str(study_dir),
            **{k: sec.get(k) for k in ("participant", "from", "model", "recording", "model_order",
                                        "model_mean_fit_percent", "verification", "accepted")}}


def _run_table(data: dict) -> dict:
    run = data.get("run", {})
    return run if isinstance(run, dict) else {}


def _check_settings(settings, prof_run: dict, profile: str) -> None:
    """The condition's law must exist and its cap must not exceed the profile's (never loosened)."""
    from services.laws import parse_law_options

    law = settings.law or prof_run.get("law", "none")
    opts = prof_run.get("law_options") if isinstance(prof_run.get("law_options"), dict) else {}
    parse_law_options(law, {**opts, **settings.law_options()}, f"condition (law {law!r})")
    cap = prof_run.get("torque_cap")
    if settings.torque_cap is not None and isinstance(cap, (int, float)) and settings.torque_cap > cap:
        raise InputError(f"condition torque_cap = {settings.torque_cap:g} N m exceeds {profile} run.torque_cap = "
                         f"{cap:g} N m (a condition never loosens the bound)")


def _run_trial(args, prof, sess, profile_data, base, plan, progress, trial, condition, index, settings, duration,
               operator, router, out_dir, notes, stopper, personal=None) -> int:
    from services.jsonio import write_json
    from services.recorder.writer import recording_path

    rig = prof.rig
    participant = args.participant
    ids = dict(participant=participant, condition=condition, trial=index)
    for n in notes:
        print(f"note: {n}", flush=True)
    wait_for = list(sess.get("wait_for", []))
    remote = None if args.no_record else (sess.get("recorder") or None)
    if remote and remote not in wait_for:   # the recorder service of another host (the recording PC)
        wait_for.append(remote)
    wait_timeout = float(sess.get("wait_timeout", 30.0))
    bus = TrialBus(router, rig)
    rec = None
    entry = None
    try:
        if wait_for:
            print(f"waiting for {', '.join(wait_for)} on rig {rig} ...", flush=True)
            bus.wait_for(wait_for, wait_timeout, stopper.event)
        # a remote recorder is followed by RecorderWatch (unreachable is not stopped), not the console
        watched = [w for w in dict.fromkeys([*wait_for, str(sess.get("assistance", "assistance"))]) if w != remote]

        path = None
        meta_path = None
        from ..provenance import software as _software

        software = _software()
        if not args.no_record:
            path = recording_path(out_dir, participant, condition, index)
            path.parent.mkdir(parents=True, exist_ok=True)
            meta_path = path.with_name(path.stem + ".trial.json")
            n = 1
            while remote and meta_path.exists():   # the file is on the recorder's host: only this record here
                n += 1
                meta_path = path.with_name(f"{path.stem}-{n}.trial.json")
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
                "personal": personal,
                "channel_map": str(cmap_path) if cmap_path else "", "profile": str(args.profile),
                "rig": rig, "operator": operator, "note": args.note, **software, "notes": notes,
                "recording": str(path)}
            if remote:
                trial_doc.update(recording="", recorder=remote)   # its path: the START_TRIAL's confirmation
                path = None
            write_json(meta_path, trial_doc)
            attach.append(meta_path)
            if remote:
                rec = RemoteRecorder(bus.session, rig, remote, alive=bus.alive_snapshot)
                if not rec.wait_ready(wait_timeout):
                    raise InputError(f"[session] recorder = {remote!r}: it does not answer on {rec.key} "
                                     f"within {wait_timeout:g} s")
            else:
                rec = Recorder(recorder_args(rig=rig, router=router, path=path, note=args.note, attach=attach,
                                             **ids), path.with_name(path.stem + ".recorder.log"))
                if not rec.wait_ready(wait_timeout):
                    raise InputError(f"trial recorder did not start (exit {rec.proc.poll()}): "
                                     f"{' | '.join(rec.lines[-3:])!r}")
            bus.handshake(rec, timeout=wait_timeout, event=stopper.event, **ids)
        else:
            bus.wait_listener(wait_timeout, stopper.event)
        if stopper.event.is_set():
            raise KeyboardInterrupt
        if progress is not None:
            entry = progress.begin(trial, path, **software)

        keys_thread = _Keys()
        keys_thread.start()
        start = start_control(note=args.note, settings=settings, software=software, **ids)
        t0 = time.monotonic()
        console = OperatorConsole(t0, args.input_stall, watched=watched,
                                  needs_assistance=settings is None or settings.assistance,
                                  alive=bus.alive_snapshot())
        bus.attach(console, t0)
        start_sim = bus.last_sim_time   # the trial's live windows are those after it
        start_seq = bus.put(start)
        what = f", {settings.describe()}" if settings is not None else " (no plan: the condition is a label only)"
        kind = "practice trial" if trial is not None and trial.practice else "trial"
        print(f"{kind} started: participant {participant}, condition {condition}{what}, trial {index}, "
              f"{duration:g} s; rig {rig}" + (f"; recording {path}" if path else "")
              + (f"; recording on recorder service {remote!r}" if remote and rec is not None else ""), flush=True)
        if rec is not None:
            got = _confirm(rec, start_seq, lambda: bus.put(start), 5.0, again=bool(remote), what="START_TRIAL")
            if got is None:
                print("WARNING: the trial recorder did not confirm START_TRIAL within 5 s", flush=True)
            elif remote:
                rec.path = rec.ack_path(got, SENDER)
                where = f"{rec.dir}/" if rec.dir and rec.path and not rec.path.startswith("/") else ""
                print(f"recording {rec.path} on host {rec.host or '?'} ({where}{rec.path}, recorder service "
                      f"{remote!r})", flush=True)
        print("keys (then Enter): e = emergency stop, r = release, q = end trial", flush=True)
        next_print = t0 + 1.0
        ended_by = "duration"
        watch = (RecorderWatch(rec, remote=bool(remote), t0=t0, resend=lambda text: bus.note(text=text[:300], **ids))
                 if rec is not None else None)
        while not stopper.event.is_set():
            now = time.monotonic()
            if now - t0 >= duration:
                break
            try:
                k = keys_thread.q.get(timeout=min(0.1, max(0.0, t0 + duration - now)))
            except queue.Empty:
                k = None
            if k in ("e", "r"):
                print(bus.safety(k == "e", operator), flush=True)
            elif k == "q":
                ended_by = "operator"
                break
            now = time.monotonic()
            for line in console.tick(now):
                print(line, flush=True)
                if line.startswith("WARNING"):
                    note_seq = bus.note(text=line[:300], **ids)
                    if watch is not None:
                        watch.sent(note_seq, line[:300], now)
            if watch is not None:
                for line in watch.tick(now):
                    print(line, flush=True)
                    watch.sent(bus.note(text=line[:300], **ids), line[:300], now)
            if now >= next_print:
                if start_sim is None:
                    start_sim = bus.last_sim_time
                print(console.status(now, duration, trial_window(bus.live, start_sim),
                                     bus.latency[-1] if bus.latency else None, t_start=start_sim), flush=True)
                next_print += 1.0
        if stopper.event.is_set():
            ended_by = stopper.name or "signal"
            print(f"{ended_by}: stopping the trial", flush=True)
        for line in console.tick(time.monotonic()):
            print(line, flush=True)
        if watch is not None and watch.end(time.monotonic()) is not None:
            console.invalid.append(watch.invalid)

        valid = not console.invalid
        note = stop_note(ended_by, console.invalid)
        stop_seq = bus.stop(note=note, **ids)
        console.end(time.monotonic())
        elapsed = time.monotonic() - t0
        print(f"trial ended ({ended_by}) after {elapsed:.1f} s", flush=True)
        confirmed = True
        if rec is not None:
            got = _confirm(rec, stop_seq, lambda: bus.stop(note=note, **ids), 10.0, again=bool(remote),
                           what="STOP_TRIAL")
            confirmed = got is not None
            stop_seq = got if got is not None else stop_seq
            if confirmed:
                print("STOP_TRIAL recorded", flush=True)
                missed = watch.unconfirmed() if watch is not None else []
                if missed:   # the recorder wrote the STOP_TRIAL: what it did not confirm before, it never got
                    print(f"WARNING: {len(missed)} note(s) never confirmed by the recorder (not in the file): "
                          + "; ".join(t for _, t in missed)[:300], flush=True)
            else:
                print("WARNING: the trial recorder did not confirm the STOP_TRIAL within 10 s", flush=True)
        deadline = time.monotonic() + args.summary_wait
        while trial_summary(bus.summary, **ids) is None and time.monotonic() < deadline \
                and not (len(stopper.signals) > 1):
            time.sleep(0.05)
        summ = trial_summary(bus.summary, **ids)
        if summ is not None:
            print(f"trial summary: {fmt_indicators(summ)}", flush=True)
        ev = console.events_summary()
        if ev:
            print(ev, flush=True)
        recording = str(path) if path else ""
        remote_host = None
        if rec is not None:
            if remote:   # the trial's file (part 1); a recorder restarted mid-trial ended it in a later part
                last_part = rec.ack_path(stop_seq, SENDER) or ""
                recording = rec.path or last_part
                if last_part and last_part != recording:
                    print(f"the trial continued in {last_part} (the recorder restarted during it)", flush=True)
                rec.path = last_part or recording
                remote_host = (rec.host, rec.dir)
            print(rec.stop(), flush=True)
            rec = None
        if not valid:
            print("WARNING: trial INVALID: " + "; ".join(console.invalid), flush=True)
        if entry is not None:
            status = trial_status(valid, ended_by)
            progress.finish(entry, status, ended_by=ended_by, elapsed_s=round(elapsed, 3), valid=valid,
                            warnings=list(console.invalid), stop_recorded=confirmed, path=recording)
            nxt = progress.next_trial()
            print(f"progress: trial {index} {status}; " + (f"next: trial {nxt.index} ({nxt.condition.name})"
                                                           if nxt else "all trials done") + f" ({progress.path})",
                  flush=True)
        if meta_path is not None:
            doc = json.loads(meta_path.read_text())
            doc.update(ended_by=ended_by, elapsed_s=round(elapsed, 3), valid=valid, invalid=list(console.invalid),
                       stop_recorded=confirmed, recording=recording)
            if remote_host is not None:   # where that path is: the recorder service's host and directory
                doc.update(recording_host=remote_host[0], recording_dir=remote_host[1])
            if watch is not None and watch.outages:   # [s from the trial's start]: lost, back
                doc.update(recorder_outages=[list(o) for o in watch.outages])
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
        bus.close()


#: s between two sends of a START/STOP_TRIAL a remote recorder has not confirmed yet
RESEND_S = 1.0


def _confirm(rec, seq: int, send, timeout: float, *, again: bool, what: str) -> int | None:
    """Wait up to ``timeout`` s for the recorder's confirmation of our message ``seq``; the seq
    confirmed, or None. ``again`` (a recorder on another host): the message is sent again (same
    content, next seq) every :data:`RESEND_S` until one is confirmed, since a put made while the
    route to that host is being re-established after a network fault reaches nobody (the
    recorder keeps the first STOP_TRIAL; a START_TRIAL of the trial it has open is a repeat)."""
    if not again:
        return seq if rec.wait_ack(seq, SENDER, timeout) else None
    seqs = [seq]
    deadline = time.monotonic() + timeout
    while True:
        rec.wait_ack(seqs[-1], SENDER, max(0.0, min(RESEND_S, deadline - time.monotonic())))
        hit = next((q for q in seqs if (q, SENDER) in rec.acks), None)
        if hit is not None:
            return hit
        if time.monotonic() >= deadline:
            return None
        print(f"{what} not confirmed yet: sent again", flush=True)
        seqs.append(send())


#: exit code of a trial that ran to its end but is invalid (driver input stopped, a restart, ...)
EXIT_INVALID = 3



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
    s.add_argument("--study", default=None,
                   help="study directory of the personal designs (<study>/personal/<P>.gains.json, written by "
                        "`ecopilot study design`) for a gains = \"personal\" condition (default: [session] study, "
                        "else the recordings directory)")
    s.add_argument("--note", default="", help="operator note recorded with the trial")
    s.add_argument("--operator", default=None,
                   help="name put in the e-stop/release SafetyCommand (default: the login name)")
    s.add_argument("--no-record", action="store_true", help="do not start a recorder for this trial")
    s.add_argument("--input-stall", type=float, default=0.5,
                   help="s without driver input = stopped (warned, trial invalid)")
    s.add_argument("--summary-wait", type=float, default=2.0, help="s to wait for the metrics trial summary")
    s.set_defaults(func=_session)
