"""Recorder benchmark for ``ecopilot bench``: sustained recording rate with zero loss, read rates.

Three processes on loopback: the embedded router, the recorder node (``services.recorder.node``,
unchanged, writing a new MCAP file) and a publisher (this module, ``python -m
services.recorder.bench publish ...``) that, once its publisher matches the recorder, puts ``N``
typed ``VehicleState`` messages on ``ecopilot/<rig>/vehicle/state`` as fast as it can with
congestion control BLOCK (so a slow recorder throttles it instead of losing samples), then one
``SessionControl`` STOP_TRIAL as an end marker (same session and priority, so it arrives after the
data). The publisher stays alive (samples still queued in a session are lost when it closes) until
the file has stopped growing for ``quiet_s``; then it leaves and the recorder gets SIGTERM and
finishes the file. The finished file is then read back with mcap's own reader and
decoded with ``mcap_protobuf``'s decoder (independent of the recorder's code).

Figures (all measured in the same run):

- ``recorder_msgs_per_s``: distinct sequence numbers found in the file divided by the time from the
  first publish to the last write of the file before SIGTERM (file mtime), i.e. the rate recorded
  end to end, writing included;
- ``recorder_lost``: published minus distinct recorded (0 = nothing lost);
- ``recorder_publisher_msgs_per_s``: the publisher's own rate in that run (the baseline; with BLOCK
  it is throttled to what the recorder's receive path sustains);
- ``recorder_receive_msgs_per_s``: messages over the span of their log (receive) times;
- ``mcap_read_msgs_per_s``: every record of the finished file read with ``mcap.reader`` (no decode);
  ``mcap_decode_msgs_per_s``: the ``vehicle/state`` channel read and decoded with ``mcap_protobuf``;
- ``recorder_published``, ``recorder_end_marker`` (1 if the STOP_TRIAL marker was recorded, so the
  stop did not cut the data), ``recorder_file_bytes``.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

#: Messages per run: quick (under ~20 s on 2 shared cores) and full (under ~90 s).
QUICK_COUNT = 60_000
FULL_COUNT = 500_000
PUBLISH_PREFIX = "ecopilot-bench-publisher"
SENDER = "bench"


# ---------------------------------------------------------------------------- publisher process
def publisher_main(argv: list[str] | None = None) -> int:
    """``publish --rig R --router EP --count N``: prints one JSON line with the publish times."""
    p = argparse.ArgumentParser(prog="python -m services.recorder.bench publish")
    p.add_argument("--rig", required=True)
    p.add_argument("--router", required=True)
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--timeout", type=float, default=30.0, help="wait for the recorder to match [s]")
    args = p.parse_args(argv)
    from schemas import session_pb2, vehicle_pb2
    from services.bus import keys
    from services.runtime import service as runtime
    from services.bus.config import open_session
    from services.bus.liveliness import wait_matching
    from services.bus.typed import TypedPublisher

    session = open_session(args.router, lease_ms=1000)
    pub = TypedPublisher(session, keys.vehicle_state(args.rig), vehicle_pb2.VehicleState, sender=SENDER)
    end = TypedPublisher(session, keys.session_control(args.rig), session_pb2.SessionControl, sender=SENDER)
    wait_matching(pub, args.timeout)
    wait_matching(end, args.timeout)
    msg = vehicle_pb2.VehicleState(slip_angle=0.01, yaw_rate=0.1, heading_error=0.002, lateral_offset=0.3,
                                   steering_angle=0.05, steering_rate=0.01, lateral_offset_cg=0.25,
                                   lateral_acceleration=1.2, aligning_torque=-0.8, speed=18.0)
    put = pub.put
    n = int(args.count)
    t0_ns = time.time_ns()
    c0 = time.perf_counter()
    for k in range(1, n + 1):
        msg.step = k
        msg.s = 0.018 * k
        put(msg, sim_time=0.001 * k)
    c1 = time.perf_counter()
    t1_ns = time.time_ns()
    end.put(session_pb2.SessionControl(command=session_pb2.SessionControl.STOP_TRIAL,
                                       operator_note=f"bench end count={n}"))
    print(PUBLISH_PREFIX + " " + json.dumps({"published": n, "t0_ns": t0_ns, "t1_ns": t1_ns,
                                             "publish_s": c1 - c0}), flush=True)
    # put() returning does not mean sent: samples still queued in the session are lost when it
    # closes, so stay until the harness has seen the recorder go quiet (stdin closed).
    sys.stdin.read()
    runtime.leave(0, session)
    return 0


# ---------------------------------------------------------------------------- harness
class _Lines:
    """Collect a child's stdout lines on a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.q: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc) -> None:
        for line in proc.stdout:
            self.q.put(line.rstrip("\n"))

    def wait(self, prefix: str, timeout: float, proc: subprocess.Popen, what: str) -> str:
        deadline = time.monotonic() + timeout
        while True:
            for ln in self.seen:
                if ln.startswith(prefix):
                    return ln
            left = deadline - time.monotonic()
            if left <= 0:
                raise RuntimeError(f"{what}: no {prefix!r} line within {timeout:g} s (exit {proc.poll()})")
            try:
                self.seen.append(self.q.get(timeout=min(left, 0.2)))
            except queue.Empty:
                if proc.poll() is not None and self.q.empty():
                    raise RuntimeError(f"{what}: exited {proc.returncode} before a {prefix!r} line") from None


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait(10)


def _wait_quiet(path: Path, quiet_s: float, timeout: float) -> int:
    """Wait until ``path`` has not changed (size, mtime) for ``quiet_s``; return its mtime [Unix ns]."""
    deadline = time.monotonic() + timeout
    last = None
    since = time.monotonic()
    while True:
        st = os.stat(path)
        cur = (st.st_size, st.st_mtime_ns)
        now = time.monotonic()
        if cur != last:
            last, since = cur, now
        elif now - since >= quiet_s:
            return st.st_mtime_ns
        if now > deadline:
            raise RuntimeError(f"recording {path} still growing after {timeout:g} s")
        time.sleep(0.01)


def read_back(path: Path, key: str, end_key: str, n: int) -> dict:
    """Read the finished file twice: every record with mcap's reader (rate, counts, log-time span of
    ``key``), then ``key`` decoded with mcap_protobuf (rate; ``distinct``: how many of the
    ``header.seq`` 1..n occur)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    counts: dict[str, int] = {}
    lo = hi = None
    t = time.perf_counter()
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == key:
                lt = message.log_time
                lo = lt if lo is None or lt < lo else lo
                hi = lt if hi is None or lt > hi else hi
    read_s = time.perf_counter() - t
    seen = bytearray(n + 1)
    decoded = 0
    t = time.perf_counter()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, _channel, _message, proto in reader.iter_decoded_messages(topics=[key], log_time_order=False):
            seq = proto.header.seq
            if 1 <= seq <= n:
                seen[seq] = 1
            decoded += 1
    decode_s = time.perf_counter() - t
    total = sum(counts.values())
    return {"counts": counts, "total": total, "read_s": read_s, "decoded": decoded, "decode_s": decode_s,
            "distinct": sum(seen), "log_span_s": ((hi - lo) / 1e9) if lo is not None else 0.0,
            "end_marker": counts.get(end_key, 0)}


def bench_recorder(quick: bool = False, count: int | None = None, quiet_s: float = 0.5) -> dict:
    """Recorder and MCAP read figures (see the module doc). ``count`` overrides the message count."""
    from services.bus import keys
    from services.runtime.router import spawn_router
    from services.runtime.harness import service_command

    n = int(count or (QUICK_COUNT if quick else FULL_COUNT))
    rig = f"bench{os.getpid()}"
    key, end_key = keys.vehicle_state(rig), keys.session_control(rig)
    tmp = Path(tempfile.mkdtemp(prefix="ecopilot-bench-rec-"))
    path = tmp / "bench.mcap"
    py = sys.executable
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[2]), env.get("PYTHONPATH", "")])
    router = rec = pub = None
    try:
        router = spawn_router(lease_ms=1000)
        with open(tmp / "recorder.err", "w") as rec_err:
            rec = subprocess.Popen(service_command("recorder", rig, router.endpoint, "--path", str(path),
                                                   "--participant", "bench", "--condition", "bench"),
                                   stdout=subprocess.PIPE, stderr=rec_err, text=True, env=env)
        rec_lines = _Lines(rec)
        rec_lines.wait("ecopilot-recorder ready", 30, rec, "recorder")
        with open(tmp / "publisher.err", "w") as pub_err:
            pub = subprocess.Popen([py, "-m", "services.recorder.bench", "publish", "--rig", rig, "--router",
                                    router.endpoint, "--count", str(n)],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=pub_err, text=True,
                                   env=env)
        pub_lines = _Lines(pub)
        line = pub_lines.wait(PUBLISH_PREFIX, 30 + n / 2000, pub, "publisher")
        pinfo = json.loads(line[len(PUBLISH_PREFIX):])
        t_end_ns = _wait_quiet(path, quiet_s, 30 + n / 2000)
        pub.stdin.close()
        pub.wait(30)
        rec.send_signal(signal.SIGTERM)
        rec_lines.wait("ecopilot-recorder finished", 60, rec, "recorder")
        if rec.wait(30) != 0:
            raise RuntimeError(f"recorder exited {rec.returncode}: {(tmp / 'recorder.err').read_text()[-500:]}")
        rb = read_back(path, key, end_key, n)
        recorded = rb["distinct"]
        span_s = (t_end_ns - pinfo["t0_ns"]) / 1e9
        return {
            "recorder_msgs_per_s": recorded / span_s if span_s > 0 else None,
            "recorder_lost": n - recorded,
            "recorder_published": n,
            "recorder_publisher_msgs_per_s": n / pinfo["publish_s"],
            "recorder_receive_msgs_per_s": (rb["counts"].get(key, 0) - 1) / rb["log_span_s"]
            if rb["log_span_s"] > 0 else None,
            "recorder_end_marker": rb["end_marker"],
            "recorder_file_bytes": path.stat().st_size,
            "mcap_read_msgs_per_s": rb["total"] / rb["read_s"],
            "mcap_decode_msgs_per_s": rb["decoded"] / rb["decode_s"],
        }
    finally:
        _stop(pub)
        _stop(rec)
        if router is not None:
            router.stop()
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "publish":
        return publisher_main(argv[1:])
    p = argparse.ArgumentParser(prog="python -m services.recorder.bench",
                                description="Recorder benchmark (JSON on stdout); 'publish ...' is the publisher role.")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--count", type=int, default=None, help="messages to publish (overrides --quick)")
    args = p.parse_args(argv)
    t = time.perf_counter()
    res = bench_recorder(quick=args.quick, count=args.count)
    res["wall_s"] = time.perf_counter() - t
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
