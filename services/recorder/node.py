"""Recorder process: every topic of a rig into one MCAP file.

``python -m services.recorder.node --rig sim --router tcp/127.0.0.1:7447 --out recordings
[--participant P --condition C --trial N --note TEXT] [--attach FILE ...] [--path FILE]``

The zenoh callback only appends ``(key, payload bytes, receive ns, encoding)`` to a list; the main thread
swaps the list out and writes it at least every ``--flush-ms`` (default 50 ms, never more than
100 ms), then flushes the chunk to the OS, so a SIGKILL loses at most about one period
(``ecopilot recover`` repairs the file). SIGTERM/SIGINT: write what is queued, finish the file
(summary, footer), leave with ``os._exit(0)``.

Without ``--path`` the file is ``recording_path(--out, --participant, --condition, --trial)``
(:func:`services.recorder.writer.recording_path`, the one name scheme:
``<out>/<participant>/<YYYY-MM-DD>_<participant>_<condition>_t<NN>.mcap``, see recordings/README.md).
SIGKILLed and restarted by its launcher (same command, same parent), it continues that file into
its next part as a trial recorder does (below): ``ecopilot demo --realtime`` survives a killed
recorder this way.

``--trials``: one file per trial instead (the recording PC's recorder service,
``deploy/lab/recording.toml``): nothing is written until a ``START_TRIAL`` on
``session/control``, which opens ``recording_path(--out, participant, condition, trial)`` of
that message (metadata ``session`` from it); the ``STOP_TRIAL`` is written, the file finished,
and only then confirmed. What arrives between trials is counted (``between_trials``), not kept. Killed mid-trial and
restarted (by the launcher), it continues the trial into its next part
(``..._t<NN>_part2.mcap``: the torn part recovered in place, each stream's loss across the
restart stated as a gap marker; :mod:`services.recorder.parts`).

At every ``START_TRIAL`` the recorder measures the clock offset of every host that runs a clock
queryable (:func:`services.bus.clock.measure_offsets`, in a thread; this host, ``--host``, is
the reference, whose clock ``log_time`` is on) and writes them into the trial's file as the
metadata record ``clock_offsets`` (:func:`services.bus.clock.offsets_metadata`; ``hosts`` empty
and a ``note`` when no host answered, e.g. on one machine without clock services).

Prints ``ecopilot-recorder ready path=<file>`` once subscribed (``path=-`` in ``--trials`` mode),
``ecopilot-recorder trial path=<file>`` when a trial file is opened, and
``ecopilot-recorder recorded session_control seq=<n> sender=<s> command=<C> path=<file>`` once a
session control message is written and flushed (a STOP_TRIAL in ``--trials`` mode: once the
file is finished; ``ecopilot session`` waits for its STOP_TRIAL before it stops the recorder, so
the end of a trial is never lost); declares ``ecopilot/<rig>/alive/<name>`` (default
``recorder``) and the queryable ``ecopilot/<rig>/received/<name>``, which answers (JSON) how
many samples per key are written and flushed to the file (``ecopilot replay`` waits on it before
it exits), the file being written (``path``, ``null`` between trials) and the last session
control messages confirmed (``acks``: seq, sender, command, stamp_ns, path; a session on
another host waits on them). A sample whose encoding names another type than its key's is kept on
``<key>/raw`` and counted ``wrong_type``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import socket
import sys
import threading
import time
from collections import deque
from pathlib import Path


def _start_fields(sc) -> dict:
    """A START_TRIAL's typed extras as ``session`` metadata: the session's software (its version and
    git commit, ``session_software_version``, ``session_git_commit``) and the condition's
    ``settings`` (JSON, proto field names), where set."""
    import json

    from google.protobuf import json_format

    out = {k: v for k, v in (("session_software_version", sc.software_version),
                             ("session_git_commit", sc.git_commit)) if v}
    if sc.HasField("settings"):
        out["settings"] = json.dumps(json_format.MessageToDict(sc.settings, preserving_proto_field_name=True,
                                                               always_print_fields_with_no_presence=True),
                                     sort_keys=True, separators=(",", ":"))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.recorder.node", description=__doc__.splitlines()[0])
    p.add_argument("--rig", required=True)
    p.add_argument("--router", action="append", default=None, help="router endpoint (repeatable)")
    p.add_argument("--config", default=None, help="zenoh json5 file (e.g. deploy/lab/zenoh-recording.json5)")
    p.add_argument("--name", default="recorder", help="service name (liveliness token)")
    p.add_argument("--out", default="recordings",
                   help="directory of recordings (file: <out>/<participant>/<date>_<participant>_<condition>_t<NN>.mcap)")
    p.add_argument("--path", default=None, help="explicit output file (must not exist)")
    p.add_argument("--trials", action="store_true",
                   help="one file per trial, START_TRIAL to STOP_TRIAL, named from the START_TRIAL message")
    p.add_argument("--participant", default="anon", help="participant pseudonym (never a real name)")
    p.add_argument("--condition", default="none")
    p.add_argument("--trial", default="1")
    p.add_argument("--note", default="", help="operator note")
    p.add_argument("--attach", action="append", default=[], help="configuration/model file to attach")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    p.add_argument("--flush-ms", type=float, default=50.0, help="write/flush period [ms], <= 100")
    p.add_argument("--lease-ms", type=int, default=1000)
    p.add_argument("--host", default=None,
                   help="this host's name, the reference of the clock offsets (default: the host name)")
    p.add_argument("--clock-rounds", type=int, default=8, help="round trips per host at START_TRIAL (0: none)")
    p.add_argument("--exit-with-parent", type=int, default=0, metavar="PID",
                   help="finish the file and exit once this process's parent is no longer PID (the session that "
                        "started it died; besides its parent-death SIGTERM)")
    p.add_argument("--profile", default=None, help="accepted for launcher uniformity; attached if given")
    return p


#: s a STOP_TRIAL waits for the clock measurement of its trial before the file is finished
CLOCK_WAIT_S = 3.0
#: confirmed session-control messages kept for the ``received`` queryable
ACKS_KEPT = 64



class _Clock:
    """The clock offsets of one trial, measured in a thread at its START_TRIAL."""

    def __init__(self, session, rig: str, reference: str, rounds: int) -> None:
        self.reference = reference
        self.started_ns = time.time_ns()
        self.result: dict | None = None
        self.done = threading.Event()
        self._th = threading.Thread(target=self._run, args=(session, rig, rounds), daemon=True, name="clock")
        self._th.start()

    def _run(self, session, rig: str, rounds: int) -> None:
        from services.bus.clock import measure_offsets, offsets_metadata

        try:
            # a host that does not answer within 0.25 s is not measured (a LAN answers in < 1 ms):
            # 8 rounds of 1 s held a stopping recorder until its launcher killed it (torn file)
            est = measure_offsets(session, rig, rounds=rounds, timeout=0.25) if rounds > 0 else {}
            self.result = offsets_metadata(est, self.reference, self.started_ns)
        except Exception as exc:   # the trial is recorded without offsets; the file says why
            self.result = offsets_metadata({}, self.reference, self.started_ns)
            self.result["note"] = f"measurement failed: {exc}"[:300]
        self.done.set()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from services import __version__
    from services.bus import keys
    from services.errors import EcopilotError, InputError
    from services.runtime import service as runtime
    from services.runtime.profile import RunProfile

    from .reader import command_name
    from .writer import RecordingWriter, recording_path

    stop = runtime.stop_event()
    try:
        if not 1.0 <= args.flush_ms <= 100.0:
            raise InputError(f"--flush-ms: {args.flush_ms!r} must be in [1, 100] ms")
        if args.trials and args.path:
            raise InputError("--path: not with --trials (each trial's file is named from its START_TRIAL)")
        if args.clock_rounds < 0:
            raise InputError(f"--clock-rounds: {args.clock_rounds!r} must be >= 0")
        keys.check_chunk("rig", args.rig)
        reference = args.host or socket.gethostname()
        here = str(Path.cwd())   # what a relative trial path is relative to (told to a remote session)
        attach = list(args.attach) + ([args.profile] if args.profile else [])
        for a in attach:
            if not Path(a).is_file():
                raise InputError(f"--attach: {a!r} does not exist")
        config_hash = hashlib.sha256(b"".join(Path(a).read_bytes() for a in attach)).hexdigest()
        base_meta = {"operator_note": args.note, "rig": args.rig, "software_version": __version__,
                     "configuration": ",".join(attach), "configuration_sha256": config_hash,
                     "host": socket.gethostname(), "clock_host": reference, "python": platform.python_version()}

        def open_writer(path: Path, participant: str, condition: str, trial: str, extra: dict) -> RecordingWriter:
            meta = {"participant": participant, "condition": condition, "trial": trial, **base_meta,
                    "started_ns": time.time_ns(), **extra}
            w = RecordingWriter(path, compression=args.compression, metadata=meta)
            for a in attach:
                w.attach_file(a)
            w.flush()
            return w

        writer = None
        path = None
        from . import parts as trial_parts

        # the state of the file being written, to continue it into its next part after a kill
        # (services/recorder/parts.py): a trial recorder's in --out; a one-file recorder's beside its
        # file, resumed only by a restart of the same command from the same launcher (parent pid)
        request = None if args.trials else trial_parts.file_request(args.path, args.out, args.participant,
                                                                     args.condition, args.trial)
        state_file = trial_parts.state_path(args.out if args.trials or not args.path else Path(args.path).parent,
                                            args.name)
        resume = trial_parts.read_state(state_file)
        if resume is not None and not trial_parts.same_run(resume, request, os.getppid()):
            resume = None
        if resume is None:
            trial_parts.clear_state(state_file)
        if not args.trials and resume is None:
            path = Path(args.path) if args.path else recording_path(args.out, args.participant, args.condition,
                                                                     args.trial)
            writer = open_writer(path, args.participant, args.condition, args.trial, {})
        if not args.router and not args.config:
            raise InputError("--router: missing; give --router tcp/<host>:<port> or --config FILE")
        # a client of its router, never a peer: after a freeze past its lease (SIGSTOP, a paused VM)
        # the peers that had dialed it and that it had dialed rejoined a transport one side still
        # kept, and it never heard vehicle/state again (tests/test_recorder_parts.py: 4 of 14 runs,
        # and once more with the subscriber declared again; zenoh #2806 describes that split). A
        # client has one transport, to the router, which a lapse closes and it opens anew
        svc = runtime.Service("recorder", args, RunProfile(rig=args.rig), mode="client")
        session = svc.session
    except EcopilotError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr, flush=True)
        runtime.leave(2)
        return 2

    clock: _Clock | None = None
    lock = threading.Lock()
    queue: list[tuple] = []
    append = queue.append
    flushed: dict[str, int] = {}       # samples per key written and flushed (the replay's confirmation)
    flushed_lock = threading.Lock()
    acks: deque = deque(maxlen=ACKS_KEPT)   # confirmed session control (a remote session waits on them)
    current = {"path": str(path) if path else None}

    from services.bus.typed import encoding_name, encoding_of

    expected: dict[str, tuple] = {}   # key -> (zenoh.Encoding, its string) of the key's type

    def encoding_text(key: str, enc) -> str:
        """The sample's encoding as a string; the common case (the key's own type) by ``==`` on the
        zenoh object, cheaper than converting it."""
        exp = expected.get(key)
        if exp is None:
            cls = keys.message_type(key)
            exp = expected[key] = (encoding_of(cls), encoding_name(cls)) if cls is not None else (None, None)
        if exp[0] is not None and enc == exp[0]:
            return exp[1]
        return str(enc)

    closing = threading.Event()

    def on_sample(sample) -> None:
        if closing.is_set():
            return
        recv = time.time_ns()
        key = str(sample.key_expr)
        # the encoding as a str now: no zenoh object (and the buffers it may share) is kept queued
        item = (key, sample.payload.to_bytes(), recv, encoding_text(key, sample.encoding))
        with lock:
            append(item)

    def on_query(query) -> None:
        import json

        import zenoh

        with flushed_lock:
            doc = {"service": args.name, "host": reference, "dir": here, "path": current["path"],
                   "trials": bool(args.trials),
                   "received": dict(flushed), "acks": list(acks)}
        try:
            query.reply(keys.received(args.rig, args.name), json.dumps(doc).encode(),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:   # a closing query must not kill zenoh's thread
            print(f"recorder: query reply failed: {exc}", file=sys.stderr, flush=True)

    session_key = keys.session_control(args.rig)
    sub = session.declare_subscriber(keys.all_topics(args.rig), on_sample)
    qable = session.declare_queryable(keys.received(args.rig, args.name), on_query)
    state_doc: dict | None = None

    def start_part(p: Path, doc: dict) -> None:
        nonlocal state_doc
        doc = {**doc, "first": doc.get("first") or str(p)}
        if request is not None:
            doc.update(mode="file", request=request, ppid=os.getppid())
        state_doc = doc
        trial_parts.write_state(state_file, doc)
        with flushed_lock:
            current["path"] = str(p)
            current["ids"] = tuple(doc["ids"])
        if args.trials:
            print(f"ecopilot-recorder trial path={p} part={doc['part']}", flush=True)

    if resume is not None:   # killed mid-trial: continue the trial into its next part
        try:
            prev = Path(resume["path"])
            rec_rep = trial_parts.recover_in_place(prev) if prev.is_file() else {"recovered": False, "missing": True}
            last, prev_end = trial_parts.last_messages(prev) if prev.is_file() else ({}, 0)
            part = int(resume.get("part", 1)) + 1
            ids = resume["ids"]
            p2 = (trial_parts.part_path(Path(resume["first"]), part) if resume.get("first") else
                  recording_path(args.out, ids[0] or "anon", ids[1] or "none", str(ids[2]), part=part))
            part = trial_parts.part_number(p2)
            writer = open_writer(p2, ids[0] or "anon", ids[1] or "none", str(ids[2]),
                                 {"started_by": "recorder restart", "part": part, "previous_part": str(prev)})
            writer.add_metadata("part", {"part": part, "previous_part": str(prev), "previous_last_log_ns": prev_end,
                                         "resumed_ns": time.time_ns(), "previous_recovered": rec_rep.get("recovered"),
                                         "previous_messages_kept": rec_rep.get("messages", "")})
            writer.continue_from(last)
            writer.flush()
            path = p2
            start_part(p2, {**resume, "part": part, "path": str(p2)})
            if args.trials:
                clock = _Clock(session, args.rig, reference, args.clock_rounds)
            print(f"ecopilot-recorder resumed trial part={part} previous={prev} recovered={rec_rep.get('recovered')}",
                  flush=True)
        except Exception as exc:   # the trial cannot be continued: say so, record the next one
            print(f"recorder: could not continue the trial of {state_file}: {exc}", file=sys.stderr, flush=True)
            trial_parts.clear_state(state_file)
            if writer is not None and state_doc is None:   # opened but not started: finished empty
                try:
                    writer.close({"stopped_by": "resume failed"})
                except Exception:
                    pass
                writer = None
            resume = None
            if not args.trials:   # a one-file recorder records on, into a file of its own
                try:
                    path = recording_path(args.out, args.participant, args.condition, args.trial) if not args.path \
                        else trial_parts.part_path(Path(args.path), 2)
                    writer = open_writer(path, args.participant, args.condition, args.trial,
                                         {"started_by": "recorder restart (previous part not continued)"})
                except EcopilotError as exc2:
                    print(f"recorder: error: {exc2}", file=sys.stderr, flush=True)
                    runtime.leave(2)
                    return 2
    if not args.trials and resume is None and writer is not None:
        start_part(path, {"ids": [args.participant, args.condition, str(args.trial), ""], "part": 1,
                          "path": str(path)})
    svc.ready(line=f"ecopilot-recorder ready path={current['path'] or '-'}", health=False)

    period = args.flush_ms / 1000.0
    written = 0
    between = 0
    from schemas import session_pb2

    C = session_pb2.SessionControl

    def write_clock(wait: float = 0.0, final: bool = False) -> None:
        """The trial's clock offsets into its file, once measured (waits up to ``wait`` s); at
        the file's end (``final``) a measurement still running is recorded as not done."""
        nonlocal clock
        if clock is None or writer is None:
            return
        if clock.done.wait(wait):
            writer.add_metadata("clock_offsets", clock.result)
            clock = None
        elif final:
            from services.bus.clock import offsets_metadata

            doc = offsets_metadata({}, clock.reference, clock.started_ns)
            doc["note"] = "not measured: the file was finished before the measurement ended"
            writer.add_metadata("clock_offsets", doc)
            clock = None

    def finish(reason: str) -> None:
        nonlocal writer
        # stopped by a signal: finish now (a launcher or a dying session will not wait)
        write_clock(0.0 if reason == "signal" else CLOCK_WAIT_S, final=True)
        st = writer.close({"stopped_by": reason})
        print(f"ecopilot-recorder finished path={writer.path} messages={st.messages} raw={st.raw} "
              f"wrong_type={st.wrong_type} gaps={st.gaps}", flush=True)
        writer = None
        with flushed_lock:
            current["path"] = None
            current["ids"] = None
        if state_doc is not None:   # the trial ended (or we were stopped): nothing to resume
            trial_parts.clear_state(state_file)

    def drain() -> int:
        nonlocal queue, append, writer, between, clock
        with lock:
            batch, queue = queue, []
            append = queue.append
        confirm = []
        for key, payload, recv, enc in batch:
            sc = None
            if key == session_key:
                try:
                    sc = C.FromString(payload)
                except Exception:
                    sc = None
            if sc is not None and sc.command == C.START_TRIAL:
                ids = (sc.participant, sc.condition, sc.trial, sc.header.sender)
                if args.trials and writer is not None and ids == current.get("ids"):
                    writer.skip(key, sc, recv)   # sent again (not confirmed in time): a repeat, one START kept
                    confirm.append((sc, str(writer.path)))
                    continue
                if args.trials:
                    if writer is not None:   # no STOP_TRIAL came: the next trial ends this one
                        finish("START_TRIAL of the next trial")
                    p = recording_path(args.out, sc.participant or "anon", sc.condition or "none", str(sc.trial))
                    writer = open_writer(p, sc.participant or "anon", sc.condition or "none", str(sc.trial),
                                         {"operator_note": sc.operator_note, "started_by": "START_TRIAL",
                                          **_start_fields(sc)})
                    start_part(p, {"ids": list(ids), "part": 1, "path": str(p)})
                if writer is not None:
                    write_clock()   # a previous trial's measurement never blocks this one
                    clock = _Clock(session, args.rig, reference, args.clock_rounds)
            if writer is None:
                between += 1
                if sc is not None:   # heard between trials (the session's handshake NOTE): confirmed
                    confirm.append((sc, None))
                continue
            typed = writer.write(key, payload, recv, enc)
            if sc is not None and typed:  # trial metadata also as a metadata record
                writer.add_metadata(f"session_control_{sc.header.seq}", {
                    "command": command_name(sc.command), "participant": sc.participant,
                    "condition": sc.condition, "trial": sc.trial, "operator_note": sc.operator_note,
                    "stamp_ns": sc.header.stamp_ns, "recv_ns": recv,
                    **(_start_fields(sc) if sc.command == C.START_TRIAL else {})})
                confirm.append((sc, str(writer.path)))
                if args.trials and sc.command == C.STOP_TRIAL:
                    finish("STOP_TRIAL")
        if writer is not None:
            write_clock()
            writer.flush()
            if batch:
                received = writer.stats.received()
                with flushed_lock:
                    flushed.update(received)
        for sc, p in confirm:   # after the flush: whoever waits for it (ecopilot session) may stop us now
            cmd = command_name(sc.command)
            with flushed_lock:
                acks.append({"seq": sc.header.seq, "sender": sc.header.sender, "command": cmd,
                             "stamp_ns": sc.header.stamp_ns, "path": p})
            print(f"ecopilot-recorder recorded session_control seq={sc.header.seq} sender={sc.header.sender} "
                  f"command={cmd} path={p or '-'}", flush=True)
        return len(batch)

    next_t = time.monotonic() + period
    next_state = time.monotonic() + 1.0
    while not stop.is_set():
        stop.wait(max(0.0, next_t - time.monotonic()))
        if args.exit_with_parent and os.getppid() != args.exit_with_parent:
            print(f"ecopilot-recorder parent {args.exit_with_parent} gone: finishing the file", flush=True)
            break
        next_t += period
        if next_t < time.monotonic():  # fell behind: do not try to catch up with a burst
            next_t = time.monotonic() + period
        written += drain()
        if writer is not None and state_doc is not None and time.monotonic() >= next_state:
            next_state = time.monotonic() + 1.0
            trial_parts.write_state(state_file, state_doc)   # fresh: a restart within a minute resumes

    # stopped: what is queued is written and the file finished BEFORE any zenoh object is torn
    # down; an undeclare waits for the callbacks that are running, so the file never depends on
    # it (a killed session's recorder once left its file torn for over 30 s). Samples arriving
    # from now on are not written.
    closing.set()
    written += drain()
    if writer is not None:
        finish("signal")
    if args.trials:
        print(f"ecopilot-recorder stopped between_trials={between}", flush=True)
    svc.leave(0, sub, qable)
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
