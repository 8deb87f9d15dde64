"""Bus client of a trial: the recorder handshake, the session-control and e-stop messages, the
subscriptions the operator console reads.

Pure parts (testable without zenoh): :func:`parse_ack` (the recorder's confirmation line),
:func:`recorder_args`, :func:`start_control`, :func:`stop_note`, :func:`trial_status`.
:class:`Recorder` runs and follows the trial's recorder process; :class:`TrialBus` is the thin
zenoh wiring (publishers of ``session/control`` and ``safety/command``, subscribers of
``metrics/live``, ``metrics/trial``, ``metrics/latency``, ``safety/event``, ``driver/input`` and
the services' liveliness).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from ..errors import InputError

#: ``sender`` of every message the session publishes (the recorder confirms per (seq, sender))
SENDER = "session"

_ACK = re.compile(r"^ecopilot-recorder recorded session_control seq=(\d+) sender=(\S+) ")


def parse_ack(line: str) -> tuple[int, str] | None:
    """``(seq, sender)`` of a recorder line confirming a recorded session-control message, else None."""
    m = _ACK.match(line)
    return (int(m.group(1)), m.group(2)) if m else None


def interruptible(fn: Callable[[], Any], event: threading.Event) -> None:
    """Run a blocking wait in a thread; ``KeyboardInterrupt`` as soon as ``event`` is set."""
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
        if event.is_set():
            raise KeyboardInterrupt
    if box:
        raise box[0]


#: the recorder is started through this shim: its own session (the terminal's Ctrl-C does not
#: reach it; the session stops it after STOP_TRIAL is recorded) and SIGTERM when the session dies
RECORDER_SHIM = (
    "import ctypes, os, signal, sys\n"
    "try:\n"
    "    ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG\n"
    "except Exception:\n"
    "    pass\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(3)  # the session is gone already\n"
    "os.execv(sys.executable, [sys.executable, '-m', 'services.recorder.node', '--exit-with-parent', sys.argv[1],\n"
    "                          *sys.argv[2:]])\n"
)


def recorder_args(*, rig: str, router: str, participant: str, condition: str, trial: int, path: Path | str,
                  note: str, attach: list[Path | str]) -> list[str]:
    """Command line of the trial's recorder (``services.recorder.node``); attachments once each, in order."""
    cmd = ["--rig", rig, "--router", router, "--name", f"recorder-{participant}", "--path", str(path),
           "--participant", participant, "--condition", condition, "--trial", str(trial), "--note", note]
    for a in dict.fromkeys(str(x) for x in attach):
        cmd += ["--attach", a]
    return cmd


class Recorder:
    """The trial's recorder process and what it says (ready, recorded session control).

    Its stdout goes to a log file next to the recording (``<stem>.recorder.log``), which this
    class follows: not a pipe, so a recorder whose session died (killed) still prints, gets its
    parent-death SIGTERM and finishes the file. ``command`` replaces the recorder (tests)."""

    def __init__(self, args: list[str], log_path: Path, command: list[str] | None = None) -> None:
        self.log_path = Path(log_path)
        argv = command if command is not None else [sys.executable, "-c", RECORDER_SHIM, str(os.getpid())]
        out = open(self.log_path, "w")
        try:
            self.proc = subprocess.Popen([*argv, *args], stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, text=True, start_new_session=True)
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
                    ack = parse_ack(line)
                    with self.cond:
                        self.lines.append(line)
                        if ack:
                            self.acks.add(ack)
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
        """The recorder's ``ready`` line, or None if it did not come within ``timeout`` s (or it exited)."""
        return self._wait(lambda: next((ln for ln in self.lines if ln.startswith("ecopilot-recorder ready")), None),
                          timeout)

    def wait_ack(self, seq: int, sender: str, timeout: float) -> bool:
        """True once the recorder wrote and flushed our session-control message ``seq``."""
        return bool(self._wait(lambda: (seq, sender) in self.acks, timeout))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def exit_text(self) -> str:
        """What ended the recorder, for a warning (``exit 1``)."""
        return f"exit {self.proc.poll()}"

    def ack_path(self, seq: int, sender: str) -> str | None:   # noqa: ARG002
        """The file the confirmed message went to (this recorder has one file)."""
        return None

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


class RemoteRecorder:
    """A recorder service that runs already, e.g. on the recording PC (``python -m
    services.recorder.node --trials``, ``deploy/lab/recording.toml``): it opens the trial's file on
    START_TRIAL and finishes it on STOP_TRIAL. Its confirmations come over the bus: its queryable
    ``ecopilot/<rig>/received/<name>`` lists the session-control messages written and flushed
    (``acks``), so this class polls it; only messages stamped since this object was made count
    (another session's seq numbers start at 1 too). Same interface as :class:`Recorder`."""

    def __init__(self, session, rig: str, name: str, alive: Callable[[], set] | None = None,
                 poll_s: float = 0.05) -> None:
        from services.bus import keys

        self.session, self.name, self.poll_s = session, name, poll_s
        self.key = keys.received(rig, name)
        self.since_ns = time.time_ns()
        self._alive = alive
        self.lines: list[str] = []
        self.acks: dict[tuple[int, str], dict] = {}
        self.path: str | None = None
        self.host: str | None = None   # the recorder's host and working directory (its ready answer)
        self.dir: str | None = None
        self.last_doc: dict | None = None   # its latest answer, and when it came [s, monotonic]
        self.answered_at = -math.inf
        self._lock = threading.Lock()

    def _take(self, reply) -> dict | None:
        if reply.ok is None:
            return None
        try:
            doc = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            return None
        with self._lock:
            for a in doc.get("acks", []):
                if int(a.get("stamp_ns", 0)) >= self.since_ns:
                    self.acks[(int(a["seq"]), str(a["sender"]))] = a
            self.last_doc, self.answered_at = doc, time.monotonic()
        return doc

    def _query(self, timeout: float = 1.0) -> dict | None:
        for reply in self.session.get(self.key, timeout=timeout):
            doc = self._take(reply)
            if doc is not None:
                return doc
        return None

    def wait_ready(self, timeout: float) -> str | None:
        """Its queryable answers (the recorder runs and is reachable), or None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            doc = self._query(min(1.0, max(0.1, deadline - time.monotonic())))
            if doc is not None:
                self.host, self.dir = doc.get("host"), doc.get("dir")
                line = (f"recorder service {self.name!r} on host {self.host or '?'} ready "
                        f"(trials={doc.get('trials')}, path={doc.get('path')})")
                self.lines.append(line)
                return line
            if time.monotonic() >= deadline:
                return None
            time.sleep(self.poll_s)

    def wait_ack(self, seq: int, sender: str, timeout: float) -> bool:
        """True once the recorder wrote and flushed our message ``seq`` (a STOP_TRIAL: file finished)."""
        deadline = time.monotonic() + timeout
        while (seq, sender) not in self.acks:
            if time.monotonic() >= deadline:
                return False
            self._query(min(1.0, max(0.1, deadline - time.monotonic())))
            if (seq, sender) not in self.acks:
                time.sleep(self.poll_s)
        return True

    def ack_path(self, seq: int, sender: str) -> str | None:
        a = self.acks.get((seq, sender))
        return a.get("path") if a else None

    def alive(self) -> bool:
        return self._alive is None or self.name in self._alive()

    def refresh(self) -> None:
        """Ask the service for its state without waiting (the session's loop never blocks on the
        network): its answer, when it comes, updates ``acks``, ``last_doc`` and ``answered_at``."""
        try:
            self.session.get(self.key, self._take, timeout=2.0)
        except Exception:   # a closing session: the next refresh asks again
            pass

    def current_path(self) -> str | None:
        """The trial file the service wrote at its latest answer (``last_doc``), or None."""
        doc = self.last_doc
        return doc.get("path") if doc else None

    def exit_text(self) -> str:
        return f"recorder service {self.name!r} lost its liveliness"

    def stop(self, timeout: float = 10.0) -> str:   # noqa: ARG002
        """Nothing to stop: the service keeps running for the next trial."""
        return (f"recorder service {self.name!r} finished the trial file {self.path or '(unknown)'} on host "
                f"{self.host or '?'}; it keeps running")


class RecorderWatch:
    """The trial recorder followed during a trial, by :meth:`tick` (each loop turn of the session).

    A local recorder (:class:`Recorder`, a child process) that stops ends the trial's file: the
    trial is invalid at once. A remote recorder service (:class:`RemoteRecorder`, on the recording
    PC) whose liveliness goes is *unreachable*, which a network cut and a stopped recorder both
    look like: warned, and the trial stays valid if it comes back, by the trial's end, still
    recording it (its queryable names a trial file: the same, or a later part if it restarted);
    what it missed meanwhile is stated in the file by its gap markers. Back, it must also be
    receiving: :data:`RECEIVING_AFTER_S` later its counts of the loop's step topics (its
    queryable's ``received``) must have grown, else the trial is invalid. The outages are kept
    (``outages``: ``(lost, back)`` [s from ``t0``]); ``invalid`` says why the trial is invalid, or None.

    A NOTE (:meth:`sent`) that a remote recorder has not confirmed :data:`RESEND_AFTER_S` after it
    was sent never reached it (zenoh keeps nothing for a route that is down): while the recorder
    answers it is sent again (``resend``), marked ``(re-sent: first sent at T s into the trial)``,
    up to :data:`RESEND_TRIES` times; :meth:`unconfirmed` lists what never arrived.

    Parameters
    ----------
    rec : Recorder or RemoteRecorder
        ``alive()``, ``exit_text()``, and for a remote one ``current_path()``, ``refresh()``,
        ``acks``, ``name``, ``host``.
    remote : bool
        A recorder service (True) or a child process (False).
    t0 : float
        The trial's start [s, monotonic].
    resend : callable, optional
        ``resend(text) -> seq``: publish a NOTE again (remote recorders only).
    """

    #: a note not confirmed this long after it was sent is sent again [s]; at most this many times
    RESEND_AFTER_S = 1.0
    RESEND_TRIES = 5
    #: this long after a remote recorder came back, its counts of the loop's step topics must have
    #: grown, else it is not receiving them (a recorder frozen past its lease once never heard
    #: vehicle/state again while it answered, recording the trial) [s]
    RECEIVING_AFTER_S = 2.0

    def __init__(self, rec, remote: bool, t0: float, resend: Callable[[str], int] | None = None) -> None:
        self.rec, self.remote, self.t0, self.resend = rec, remote, t0, resend
        self.lost_at: float | None = None
        self.outages: list[tuple[float, float]] = []
        self.invalid: str | None = None
        self.notes: dict[int, dict] = {}   # seq as sent last -> the note, until the recorder confirms it
        self.back: tuple[float, float] | None = None   # (lost, back) [s]: back, its answer awaited
        self._checked = -math.inf
        self._data_check: tuple[float, dict[str, int], bool] | None = None   # (at, counts then, asked)

    def sent(self, seq: int, text: str, now: float) -> None:
        """A NOTE the session sent (``seq``) at ``now`` [s]: followed until the recorder confirms it."""
        if self.remote and self.resend is not None:
            self.notes[seq] = {"seq0": seq, "text": text, "first": now, "last": now, "tries": 0}

    def unconfirmed(self) -> list[tuple[int, str]]:
        """Once the recorder confirmed the STOP_TRIAL (its acks then hold every earlier message it
        wrote): the notes it never confirmed (``(seq, text)``)."""
        for seq in [q for q in self.notes if (q, SENDER) in self.rec.acks]:
            del self.notes[seq]
        return self.pending()

    def pending(self) -> list[tuple[int, str]]:
        """The notes not confirmed yet: ``(first seq, text)``."""
        return [(n["seq0"], n["text"]) for n in self.notes.values()]

    def _resend_unconfirmed(self, now: float) -> None:
        """Ask the recorder (no wait) every :data:`RESEND_AFTER_S`; a note its answer, given at least
        half that after the note went out, does not confirm never reached it: sent again."""
        if not self.notes:
            return
        if now - self._checked >= self.RESEND_AFTER_S:
            self._checked = now
            self.rec.refresh()
        answered = self.rec.answered_at
        for seq in list(self.notes):
            n = self.notes[seq]
            if (seq, SENDER) in self.rec.acks:
                del self.notes[seq]
            elif (now - n["last"] >= self.RESEND_AFTER_S and answered >= n["last"] + self.RESEND_AFTER_S / 2
                  and n["tries"] < self.RESEND_TRIES):
                del self.notes[seq]
                new = self.resend(f"{n['text']} (re-sent: first sent at {n['first'] - self.t0:.1f} s into the trial)")
                n.update(last=now, tries=n["tries"] + 1)
                self.notes[new] = n

    def _step_counts(self) -> dict[str, int]:
        """The recorder's latest answer: messages written per key of the loop's step topics."""
        from services.bus import keys

        doc = getattr(self.rec, "last_doc", None) or {}
        out = {}
        for k, n in (doc.get("received") or {}).items():
            try:
                if keys.split(k)[1] in keys.STEP_TOPICS:
                    out[k] = int(n)
            except (InputError, TypeError, ValueError):
                continue
        return out

    def _who(self) -> str:
        return f"recorder service {self.rec.name!r} on host {self.rec.host or '?'}"

    def tick(self, now: float) -> list[str]:
        """Lines for the operator (``WARNING: ...`` for what needs attention) at time ``now`` [s]."""
        if self.invalid is not None and not self.remote:
            return []
        alive = self.rec.alive()
        if self.lost_at is None and not alive:
            self.lost_at = now
            self._data_check = None   # lost again before its check: checked after it is back again
            if not self.remote:
                self.invalid = f"trial recorder stopped ({self.rec.exit_text()})"
                return [f"WARNING: the trial recorder stopped ({self.rec.exit_text()}): the file ends here"]
            return [f"WARNING: {self._who()} unreachable (its liveliness is gone: a network cut or a stopped "
                    "recorder); the trial stays valid if it comes back recording it"]
        if self.lost_at is not None and alive and self.remote:   # back: ask what it records (no wait)
            lost, self.lost_at = self.lost_at, None
            self.outages.append((round(lost - self.t0, 3), round(now - self.t0, 3)))
            self.back = (lost, now)
            self.rec.refresh()
            self._checked = now
        out: list[str] = []
        if self.back is not None and self.rec.answered_at >= self.back[1]:
            lost, back = self.back
            self.back = None
            path = self.rec.current_path()
            if path is None:
                self.invalid = f"{self._who()} came back after {back - lost:.2f} s not recording the trial"
                return [f"WARNING: {self.invalid}"]
            out.append(f"{self._who()} back after {back - lost:.2f} s, recording {path}; what it missed is "
                       "stated in the file's gap markers, the notes it missed are sent again")
            self._data_check = (now + self.RECEIVING_AFTER_S, self._step_counts(), False)
        if self._data_check is not None and now >= self._data_check[0]:
            at, before, asked = self._data_check
            if self.rec.answered_at < at:   # ask once, then wait for the answer (no blocking)
                if not asked:
                    self.rec.refresh()
                    self._data_check = (at, before, True)
            else:
                self._data_check = None
                after = self._step_counts()
                stalled = sorted(k for k, n in before.items() if after.get(k, n) <= n)
                if stalled:
                    self.invalid = (f"{self._who()} came back but recorded nothing of {', '.join(stalled)} in the "
                                    f"{now - at + self.RECEIVING_AFTER_S:.1f} s since")
                    out.append(f"WARNING: {self.invalid}")
        if self.remote and alive and self.resend is not None:
            self._resend_unconfirmed(now)
        return out

    def end(self, now: float) -> str | None:
        """At the trial's end: why the trial is invalid (a remote recorder still unreachable), or None."""
        if self.remote and self.lost_at is not None and self.invalid is None:
            self.invalid = (f"{self._who()} unreachable since {self.lost_at - self.t0:.1f} s into the trial "
                            f"({now - self.lost_at:.1f} s before its end)")
        elif self.remote and self.back is not None and self.invalid is None:
            self.invalid = f"{self._who()} came back {self.back[1] - self.t0:.1f} s into the trial but never answered"
        return self.invalid


def start_control(*, participant: str, condition: str, trial: int, note: str, settings, software: dict):
    """The ``START_TRIAL`` message: the operator's ``note`` as ``operator_note`` (nothing else), the
    condition's settings (``settings``, typed) and the software version and git commit of this
    session (``software_version``, ``git_commit``); the recorder writes them into the trial's
    ``session`` metadata (``settings`` as JSON, ``session_software_version``, ``session_git_commit``)."""
    from schemas import session_pb2

    C = session_pb2.SessionControl
    msg = C(command=C.START_TRIAL, participant=participant, condition=condition, trial=trial, operator_note=note,
            software_version=str(software["software_version"]), git_commit=str(software["git_commit"]))
    if settings is not None:
        settings.to_message(msg.settings)
    return msg


def stop_note(ended_by: str, invalid: list[str]) -> str:
    """Note of the ``STOP_TRIAL`` message: ``ended_by=.. valid=..`` (and ``invalid="<reasons>"``)."""
    note = f"ended_by={ended_by} valid={'false' if invalid else 'true'}"
    if invalid:
        note += " invalid=" + json.dumps("; ".join(invalid))
    return note


def trial_status(valid: bool, ended_by: str) -> str:
    """Progress status of a trial that ran: ``done``, ``invalid`` or ``interrupted`` (by a signal)."""
    if not valid:
        return "invalid"
    return "done" if ended_by in ("duration", "operator") else "interrupted"


class TrialBus:
    """zenoh side of a trial on ``rig`` through ``router``.

    Collects ``live``, ``latency`` and ``summary`` messages; safety events, driver input and
    liveliness go to the console once :meth:`attach` gave it (events before that are kept and
    replayed)."""

    def __init__(self, router: str, rig: str) -> None:
        from services.bus.config import open_session

        self.rig = rig
        self.session = open_session(router)
        self.live: list[Any] = []
        self.latency: list[Any] = []
        self.summary: list[Any] = []
        #: sim_time [s] of the latest driver input (None before the first)
        self.last_sim_time: float | None = None
        self.console = None
        self._early: list[Any] = []
        self._subs: list[Any] = []
        self._mon = None
        try:
            self._declare()
        except BaseException:
            self.close()
            raise

    def _declare(self) -> None:
        import zenoh

        from schemas import driver_pb2, metrics_pb2, safety_pb2, session_pb2
        from services.bus import keys
        from services.bus.liveliness import AliveMonitor
        from services.bus.typed import TypedPublisher, TypedSubscriber

        rig = self.rig
        self.control_key = keys.session_control(rig)
        self.command_key = keys.safety_command(rig)
        self._ctl = TypedPublisher(self.session, self.control_key, session_pb2.SessionControl, sender=SENDER)
        self._cmd = TypedPublisher(self.session, self.command_key, safety_pb2.SafetyCommand, sender=SENDER,
                                   priority=zenoh.Priority.REAL_TIME, express=True)
        sub = lambda key, typ, fn, **kw: self._subs.append(TypedSubscriber(self.session, key, typ, fn, **kw))  # noqa: E731
        sub(keys.metrics_live(rig), metrics_pb2.MetricsLive, lambda m, k, n: self.live.append(m),
            drop_non_finite=False)
        sub(keys.metrics_trial(rig), metrics_pb2.TrialSummary, lambda m, k, n: self.summary.append(m),
            drop_non_finite=False)
        sub(keys.safety_event(rig), safety_pb2.SafetyEvent, self._on_event, drop_non_finite=False)
        sub(keys.metrics_latency(rig), metrics_pb2.LatencyStats, lambda m, k, n: self.latency.append(m))
        sub(keys.driver_input(rig), driver_pb2.DriverInput, self._on_driver, drop_non_finite=False)
        self._mon = AliveMonitor(self.session, rig, self._on_alive)

    def _on_event(self, m, k, n) -> None:  # noqa: ARG002
        if self.console is not None:
            self.console.on_event(m, time.monotonic())
        else:
            self._early.append(m)

    def _on_driver(self, m, k, n) -> None:  # noqa: ARG002
        self.last_sim_time = m.header.sim_time
        if self.console is not None:
            self.console.on_driver(time.monotonic())

    def _on_alive(self, name: str, up: bool) -> None:
        if self.console is not None:
            self.console.on_alive(name, up, time.monotonic())

    def alive_snapshot(self):
        return self._mon.snapshot()

    def attach(self, console, t0: float) -> None:
        """From now on the console gets events, driver input and liveliness; earlier events replayed at ``t0``."""
        self.console = console
        for ev in self._early:
            console.on_event(ev, t0)
        self._early.clear()

    def wait_for(self, names: list[str], timeout: float, event: threading.Event) -> None:
        """Until every named service is alive (liveliness); ``KeyboardInterrupt`` once ``event`` is set."""
        from services.bus.liveliness import wait_for_services

        interruptible(lambda: wait_for_services(self.session, self.rig, names, timeout), event)

    def wait_listener(self, timeout: float, event: threading.Event) -> None:
        """Until somebody (a recorder) subscribes to the session control (no-record trials)."""
        from services.bus.liveliness import wait_matching

        try:
            interruptible(lambda: wait_matching(self._ctl, timeout), event)
        except (InputError, KeyboardInterrupt):
            raise
        except Exception as exc:
            raise InputError(f"nobody listens on {self.control_key} (no recorder?): {exc}") from None

    def put(self, msg) -> int:
        """Publish a session-control message; its sequence number."""
        return self._ctl.put(msg)

    def note(self, *, participant: str, condition: str, trial: int, text: str) -> int:
        from schemas import session_pb2

        C = session_pb2.SessionControl
        return self.put(C(command=C.NOTE, participant=participant, condition=condition, trial=trial,
                          operator_note=text))

    def stop(self, *, participant: str, condition: str, trial: int, note: str) -> int:
        from schemas import session_pb2

        C = session_pb2.SessionControl
        return self.put(C(command=C.STOP_TRIAL, participant=participant, condition=condition, trial=trial,
                          operator_note=note))

    def handshake(self, rec: Recorder, *, participant: str, condition: str, trial: int, timeout: float,
                  event: threading.Event) -> None:
        """NOTE messages until the trial recorder confirms one (its subscription is up)."""
        deadline = time.monotonic() + timeout
        while True:
            seq = self.note(participant=participant, condition=condition, trial=trial,
                            text="session: preparing trial")
            if rec.wait_ack(seq, SENDER, 0.25):
                return
            if event.is_set():
                raise KeyboardInterrupt
            if time.monotonic() > deadline or not rec.alive():
                raise InputError(f"the trial recorder did not record our session control within "
                                 f"{timeout:g} s ({rec.exit_text()})")

    def safety(self, estop: bool, operator: str) -> str:
        """Send an emergency stop (``estop``) or its release; what to tell the operator."""
        from schemas import safety_pb2

        S = safety_pb2.SafetyCommand
        self._cmd.put(S(command=S.EMERGENCY_STOP if estop else S.RELEASE,
                        reason="operator key" if estop else "operator released the emergency stop",
                        operator=operator))
        what = "EMERGENCY STOP sent" if estop else "emergency stop release sent"
        if not self._cmd.matching:
            what += f" -- WARNING: nobody subscribes to {self.command_key} (no adapter running?)"
        return what

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if self._mon is not None:
            try:
                self._mon.close()
            except Exception:
                pass
        self.session.close()
