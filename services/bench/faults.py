"""Fault injection with real processes: SIGKILL the recorder, SIGKILL/SIGSTOP the assistance.

Each trial starts its own embedded router and the processes it needs on free loopback ports,
waits for readiness (ready lines, matching publishers), injects the fault, measures, and stops
everything it started.

- :func:`recorder_kill_trial`: a publisher at 1 kHz, the recorder node writing an MCAP file;
  SIGKILL the recorder at a random moment, repair the file with
  :func:`services.recorder.recover.recover`, and measure what was lost: the published messages
  stamped before the kill that are not in the repaired file, and the time from the last
  recorded stamp to the kill.
- :func:`assist_fault_trial`: the UDP adapter (safety supervisor), the reference simulator
  (``deploy/udp_reference_sim.py``) at 1 kHz logging the torque it receives, and an assistance
  publisher answering each vehicle state with a constant torque; SIGKILL or SIGSTOP it and
  measure, at the simulator, the time until the applied torque is zero.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SIM = REPO / "deploy" / "udp_reference_sim.py"

PUBLISHER = r"""
import json, signal, sys, threading, time
from schemas import vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import wait_matching
from services.bus.typed import TypedPublisher
rig, router, rate, log = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
s = open_session(router)
pub = TypedPublisher(s, keys.vehicle_state(rig), vehicle_pb2.VehicleState, sender="faultpub")
wait_matching(pub, 30)
stamps = []
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
print("READY", flush=True)
period = 1.0 / rate
t_next = time.monotonic()
k = 0
while not stop.is_set():
    msg = vehicle_pb2.VehicleState(step=k)
    pub.put(msg)
    stamps.append(msg.header.stamp_ns)
    k += 1
    t_next += period
    d = t_next - time.monotonic()
    if d > 0:
        time.sleep(d)
with open(log, "w") as fh:
    json.dump(stamps, fh)
import os
os._exit(0)
"""

ASSIST = r"""
import sys, time
from schemas import assist_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import declare_alive, wait_matching
from services.bus.typed import TypedPublisher, TypedSubscriber
rig, router, torque = sys.argv[1], sys.argv[2], float(sys.argv[3])
s = open_session(router, lease_ms=1000)
pub = TypedPublisher(s, keys.assist_command(rig), assist_pb2.AssistCommand, sender="assistance")
def on_state(msg, key, ns):
    pub.put(assist_pb2.AssistCommand(torque=torque, step=msg.step))
sub = TypedSubscriber(s, keys.vehicle_state(rig), vehicle_pb2.VehicleState, on_state)
tok = declare_alive(s, rig, "assistance")
wait_matching(pub, 30)
print("READY", flush=True)
while True:
    time.sleep(1)
"""


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _readline(proc: subprocess.Popen, prefix: str, timeout: float = 60.0) -> str:
    """The first stdout line of ``proc`` starting with ``prefix`` (readiness), or RuntimeError."""
    found: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            if line.startswith(prefix):
                found.append(line.strip())
                return

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout)
    if not found:
        raise RuntimeError(f"no {prefix!r} line within {timeout} s (exit code {proc.poll()})")
    return found[0]


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None:
        return
    if proc.poll() is None:
        try:
            proc.send_signal(signal.SIGCONT)
        except ProcessLookupError:
            pass
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def recorder_kill_trial(workdir: Path, rng: random.Random, rate: float = 1000.0) -> dict:
    """One SIGKILL of the recorder at a random moment; returns the loss figures."""
    from ..bus.router import spawn_router
    from ..recorder.reader import iter_messages
    from ..recorder.recover import recover

    rig = f"fault{rng.randrange(10**6)}"
    raw, fixed, log = workdir / f"{rig}.mcap", workdir / f"{rig}_fixed.mcap", workdir / f"{rig}_stamps.json"
    router = spawn_router(rig=rig)
    rec = pub = None
    try:
        rec = subprocess.Popen([sys.executable, "-m", "services.recorder.node", "--rig", rig, "--router",
                                router.endpoint, "--path", str(raw)], stdout=subprocess.PIPE, text=True,
                               cwd=REPO, env=_env())
        _readline(rec, "ecopilot-recorder ready")
        pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, rig, router.endpoint, str(rate), str(log)],
                               stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
        _readline(pub, "READY")
        time.sleep(rng.uniform(0.3, 1.5))  # the random moment of the fault (not a readiness wait)
        t_kill = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
        pub.terminate()
        pub.wait(10)
    finally:
        _stop(rec)
        _stop(pub)
        router.stop()
    stamps = json.loads(log.read_text())
    report = recover(raw, fixed)
    recorded = sorted(r.publish_time for r in iter_messages(fixed) if r.topic.endswith("vehicle/state"))
    before = [s for s in stamps if s < t_kill]
    rec_set = set(recorded)
    missing = sum(1 for s in before if s not in rec_set)
    last = max((s for s in recorded if s < t_kill), default=None)
    return {
        "published_before_kill": len(before),
        "recorded": len(recorded),
        "missing_before_kill": missing,
        "lost_ms": missing / rate * 1e3,
        "window_ms": (t_kill - last) / 1e6 if last is not None else None,
        "recovered_messages": getattr(report, "messages", None),
    }


def assist_fault_trial(sig: int, torque: float = 2.0, timeout: float = 20.0) -> dict:
    """Start adapter + simulator + assistance, inject ``sig`` into the assistance, measure the fade."""
    from ..bus.router import spawn_router

    rig = f"assistfault{os.getpid()}{int(time.time() * 1e3) % 100000}"
    router = spawn_router(rig=rig, lease_ms=1000)
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "torque.csv"
        try:
            adapter = subprocess.Popen(
                [sys.executable, "-m", "services.adapters.node", "--rig", rig, "--router", router.endpoint,
                 "--source", "udp", "--udp-listen", "127.0.0.1:0", "--channel-map",
                 str(REPO / "deploy" / "udp_channels.toml")],
                stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
            procs.append(adapter)
            ready = _readline(adapter, "ecopilot-adapter ready")
            port = ready.split("udp=", 1)[1].split()[0].rsplit(":", 1)[1]
            sim = subprocess.Popen([sys.executable, str(SIM), "--adapter", f"127.0.0.1:{port}", "--rate", "1000",
                                    "--duration", "120", "--torque-log", str(log)],
                                   stdout=subprocess.PIPE, text=True, cwd=REPO)
            procs.append(sim)
            _readline(sim, "READY")
            assist = subprocess.Popen([sys.executable, "-c", ASSIST, rig, router.endpoint, str(torque)],
                                      stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
            procs.append(assist)
            _readline(assist, "READY")
            # readiness on data: the assistance torque has reached the simulator and holds
            rows = _wait_rows(log, lambda r: len(r) > 100 and all(abs(x[1] - torque) < 1e-9 for x in r[-50:]),
                              timeout)
            t_fault = time.monotonic()
            assist.send_signal(sig)
            rows = _wait_rows(log, lambda r: any(t > t_fault and q == 0.0 for t, q in r), timeout)
            t_zero = next(t for t, q in rows if t > t_fault and q == 0.0)
            after = [abs(q) for t, q in rows if t > t_fault]
            cap_ok = max(after) <= abs(torque) + 1e-9
            # the torque stays zero afterwards (for 100 ms of samples)
            rows = _wait_rows(log, lambda r: r[-1][0] > t_zero + 0.1, timeout)
            stays_zero = all(q == 0.0 for t, q in rows if t >= t_zero)
            return {"fade_ms": (t_zero - t_fault) * 1e3, "bounded": cap_ok, "stays_zero": stays_zero}
        finally:
            for p in reversed(procs):
                _stop(p)
            router.stop()


def _rows(path: Path) -> list[tuple[float, float]]:
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            a, _, b = line.partition(",")
            try:
                rows.append((float(a), float(b)))
            except ValueError:
                pass  # a line being written
    return rows


def _wait_rows(path: Path, pred, timeout: float) -> list[tuple[float, float]]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = _rows(path)
        if rows and pred(rows):
            return rows
        time.sleep(0.02)
    raise RuntimeError(f"condition on {path.name} not met within {timeout} s")


def bench_faults(quick: bool = False, seed: int = 1) -> dict:
    """Figures for ``ecopilot bench``: worst recorder-kill loss over >= 5 kills, worst fade after
    SIGKILL and SIGSTOP of the assistance."""
    rng = random.Random(seed)
    kills = 5 if quick else 8
    with tempfile.TemporaryDirectory() as tmp:
        trials = [recorder_kill_trial(Path(tmp), rng) for _ in range(kills)]
    fades_kill = [assist_fault_trial(signal.SIGKILL) for _ in range(1 if quick else 3)]
    fades_stop = [assist_fault_trial(signal.SIGSTOP) for _ in range(1 if quick else 3)]
    return {
        "fault_recorder_kill_lost_ms": max(t["lost_ms"] for t in trials),
        "fault_recorder_kill_window_ms": max(t["window_ms"] or 0.0 for t in trials),
        "fault_recorder_kills": len(trials),
        "fault_assist_kill_fade_ms": max(f["fade_ms"] for f in fades_kill),
        "fault_assist_stop_fade_ms": max(f["fade_ms"] for f in fades_stop),
        "fault_torque_bounded": all(f["bounded"] and f["stays_zero"] for f in fades_kill + fades_stop),
    }
