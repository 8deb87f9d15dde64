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

Prints ``ecopilot-recorder ready path=<file>`` once subscribed, and
``ecopilot-recorder recorded session_control seq=<n> sender=<s> command=<C>`` once a session
control message is written and flushed (``ecopilot session`` waits for its STOP_TRIAL before it
stops the recorder, so the end of a trial is never lost); declares
``ecopilot/<rig>/alive/<name>`` (default ``recorder``) and the queryable
``ecopilot/<rig>/received/<name>``, which answers (JSON) how many samples per key are written and
flushed to the file (``ecopilot replay`` waits on it before it exits). A sample whose encoding names
another type than its key's is kept on ``<key>/raw`` and counted ``wrong_type``.
"""

from __future__ import annotations

import argparse
import hashlib
import platform
import socket
import sys
import threading
import time
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.recorder.node", description=__doc__.splitlines()[0])
    p.add_argument("--rig", required=True)
    p.add_argument("--router", action="append", default=None, help="router endpoint (repeatable)")
    p.add_argument("--config", default=None, help="zenoh json5 file (e.g. deploy/lab/zenoh-recording.json5)")
    p.add_argument("--name", default="recorder", help="service name (liveliness token)")
    p.add_argument("--out", default="recordings",
                   help="directory of recordings (file: <out>/<participant>/<date>_<participant>_<condition>_t<NN>.mcap)")
    p.add_argument("--path", default=None, help="explicit output file (must not exist)")
    p.add_argument("--participant", default="anon", help="participant pseudonym (never a real name)")
    p.add_argument("--condition", default="none")
    p.add_argument("--trial", default="1")
    p.add_argument("--note", default="", help="operator note")
    p.add_argument("--attach", action="append", default=[], help="configuration/model file to attach")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    p.add_argument("--flush-ms", type=float, default=50.0, help="write/flush period [ms], <= 100")
    p.add_argument("--lease-ms", type=int, default=1000)
    p.add_argument("--profile", default=None, help="accepted for launcher uniformity; attached if given")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from services import __version__
    from services.bus import keys
    from services.errors import EcopilotError, InputError
    from services.runtime import service as runtime
    from services.runtime.profile import RunProfile

    from .writer import RecordingWriter, recording_path

    stop = runtime.stop_event()
    try:
        if not 1.0 <= args.flush_ms <= 100.0:
            raise InputError(f"--flush-ms: {args.flush_ms!r} must be in [1, 100] ms")
        keys.check_chunk("rig", args.rig)
        path = Path(args.path) if args.path else recording_path(args.out, args.participant, args.condition, args.trial)
        attach = list(args.attach) + ([args.profile] if args.profile else [])
        for a in attach:
            if not Path(a).is_file():
                raise InputError(f"--attach: {a!r} does not exist")
        config_hash = hashlib.sha256(b"".join(Path(a).read_bytes() for a in attach)).hexdigest()
        meta = {"participant": args.participant, "condition": args.condition, "trial": args.trial,
                "operator_note": args.note, "rig": args.rig, "software_version": __version__,
                "configuration": ",".join(attach), "configuration_sha256": config_hash,
                "host": socket.gethostname(), "python": platform.python_version(),
                "started_ns": time.time_ns()}
        writer = RecordingWriter(path, compression=args.compression, metadata=meta)
        for a in attach:
            writer.attach_file(a)
        writer.flush()
        if not args.router and not args.config:
            raise InputError("--router: missing; give --router tcp/<host>:<port> or --config FILE")
        svc = runtime.Service("recorder", args, RunProfile(rig=args.rig))
        session = svc.session
    except EcopilotError as exc:
        print(f"recorder: error: {exc}", file=sys.stderr, flush=True)
        runtime.leave(2)
        return 2

    lock = threading.Lock()
    queue: list[tuple] = []
    append = queue.append
    flushed: dict[str, int] = {}       # samples per key written and flushed (the replay's confirmation)
    flushed_lock = threading.Lock()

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

    def on_sample(sample) -> None:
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
            doc = {"service": args.name, "path": str(path), "received": dict(flushed)}
        try:
            query.reply(keys.received(args.rig, args.name), json.dumps(doc).encode(),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:   # a closing query must not kill zenoh's thread
            print(f"recorder: query reply failed: {exc}", file=sys.stderr, flush=True)

    session_key = keys.session_control(args.rig)
    sub = session.declare_subscriber(keys.all_topics(args.rig), on_sample)
    qable = session.declare_queryable(keys.received(args.rig, args.name), on_query)
    svc.ready(line=f"ecopilot-recorder ready path={path}", health=False)

    period = args.flush_ms / 1000.0
    written = 0
    from schemas import session_pb2

    def drain() -> int:
        nonlocal queue, append
        with lock:
            batch, queue = queue, []
            append = queue.append
        acks = []
        for key, payload, recv, enc in batch:
            typed = writer.write(key, payload, recv, enc)
            if key == session_key and typed:  # trial metadata also as a metadata record
                try:
                    sc = session_pb2.SessionControl.FromString(payload)
                    writer.add_metadata(f"session_control_{sc.header.seq}", {
                        "command": session_pb2.SessionControl.Command.Name(sc.command),
                        "participant": sc.participant, "condition": sc.condition, "trial": sc.trial,
                        "operator_note": sc.operator_note, "stamp_ns": sc.header.stamp_ns,
                        "recv_ns": recv})
                    acks.append(sc)
                except Exception:
                    pass
        writer.flush()
        if batch:
            received = writer.stats.received()
            with flushed_lock:
                flushed.update(received)
        for sc in acks:   # after the flush: whoever waits for it (ecopilot session) may stop us now
            print(f"ecopilot-recorder recorded session_control seq={sc.header.seq} sender={sc.header.sender} "
                  f"command={session_pb2.SessionControl.Command.Name(sc.command)}", flush=True)
        return len(batch)

    next_t = time.monotonic() + period
    while not stop.is_set():
        stop.wait(max(0.0, next_t - time.monotonic()))
        next_t += period
        if next_t < time.monotonic():  # fell behind: do not try to catch up with a burst
            next_t = time.monotonic() + period
        written += drain()

    sub.undeclare()
    written += drain()
    qable.undeclare()
    stats = writer.close({"stopped_by": "signal"})
    print(f"ecopilot-recorder finished path={path} messages={stats.messages} raw={stats.raw} "
          f"wrong_type={stats.wrong_type} gaps={stats.gaps}", flush=True)
    svc.leave(0)
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
