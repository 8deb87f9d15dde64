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
- :func:`assist_restart_trial`, :func:`sim_restart_trial`: SIGKILL the assistance and start it
  again / SIGKILL the simulator and start a new one (sequence numbers back at 1); measure at
  the simulator the resume through the ramp, with the adapter's ``SERVICE_RESTART`` events.
- :func:`clean_run_trial`: a clean 10 s real-time run, the adapter's events by kind (no
  ``BAD_MESSAGE`` may occur).
"""

from __future__ import annotations

import json
import math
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
    from ..runtime.router import spawn_router
    from ..runtime.harness import service_command
    from ..recorder.reader import iter_messages
    from ..recorder.recover import recover

    rig = f"fault{rng.randrange(10**6)}"
    raw, fixed, log = workdir / f"{rig}.mcap", workdir / f"{rig}_fixed.mcap", workdir / f"{rig}_stamps.json"
    router = spawn_router(rig=rig)
    rec = pub = None
    try:
        rec = subprocess.Popen(service_command("recorder", rig, router.endpoint, "--path", str(raw)),
                               stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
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
    from ..runtime.router import spawn_router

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
    out = {
        "fault_recorder_kill_lost_ms": max(t["lost_ms"] for t in trials),
        "fault_recorder_kill_window_ms": max(t["window_ms"] or 0.0 for t in trials),
        "fault_recorder_kills": len(trials),
        "fault_assist_kill_fade_ms": max(f["fade_ms"] for f in fades_kill),
        "fault_assist_stop_fade_ms": max(f["fade_ms"] for f in fades_stop),
        "fault_torque_bounded": all(f["bounded"] and f["stays_zero"] for f in fades_kill + fades_stop),
    }
    out.update(bench_restarts(quick=quick))  # restarts and false rejections (issue 10)
    return out


# ------------------------------------------------------------------ restarts and false rejections
# (issue 10: a restarted assistance or simulator is re-synchronised with an event and ramps back
# in from zero; a clean real-time run has no BAD_MESSAGE.) Kept apart from the trials above.

ASSIST_RESTARTABLE = r"""
import sys, threading, time
from schemas import assist_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import declare_alive
from services.bus.typed import TypedPublisher, TypedSubscriber
rig, router, torque = sys.argv[1], sys.argv[2], float(sys.argv[3])
s = open_session(router, lease_ms=1000)
pub = TypedPublisher(s, keys.assist_command(rig), assist_pb2.AssistCommand, sender="assistance")
tok = declare_alive(s, rig, "assistance")
first = threading.Event()
def on_state(msg, key, ns):
    pub.put(assist_pb2.AssistCommand(torque=torque, step=msg.step))
    if not first.is_set():
        first.set()
        print(f"FIRST {time.monotonic():.6f} seq={pub.seq}", flush=True)
sub = TypedSubscriber(s, keys.vehicle_state(rig), vehicle_pb2.VehicleState, on_state)
while True:
    time.sleep(1)
"""


class _Events:
    """``safety/event`` of the adapter, collected in this process (bus session of its own)."""

    def __init__(self, endpoint: str, rig: str) -> None:
        from schemas import safety_pb2
        from services.bus import keys
        from services.bus.config import open_session
        from services.bus.typed import TypedSubscriber

        self.kinds = safety_pb2.SafetyEvent.Kind
        self.items: list[tuple[float, int, str, str]] = []
        self.session = open_session(endpoint)
        self.sub = TypedSubscriber(self.session, keys.safety_event(rig), safety_pb2.SafetyEvent,
                                   lambda m, k, n: self.items.append((time.monotonic(), m.kind, m.source,
                                                                      m.reason)))

    def of(self, kind: str, after: float = -1.0) -> list[tuple[float, int, str, str]]:
        k = self.kinds.Value(kind)
        return [e for e in list(self.items) if e[1] == k and e[0] > after]

    def count(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for _, k, _, _ in list(self.items):
            out[self.kinds.Name(k)] = out.get(self.kinds.Name(k), 0) + 1
        return out

    def wait(self, kind: str, after: float, pred, timeout: float) -> list:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            evs = self.of(kind, after)
            if pred(evs):
                return evs
            time.sleep(0.02)
        raise RuntimeError(f"no {kind} event as expected within {timeout} s: {self.count()}")

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _start_adapter(rig: str, endpoint: str, procs: list) -> int:
    adapter = subprocess.Popen(
        [sys.executable, "-m", "services.adapters.node", "--rig", rig, "--router", endpoint,
         "--source", "udp", "--udp-listen", "127.0.0.1:0", "--channel-map",
         str(REPO / "deploy" / "udp_channels.toml")],
        stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
    procs.append(adapter)
    ready = _readline(adapter, "ecopilot-adapter ready")
    return int(ready.split("udp=", 1)[1].split()[0].rsplit(":", 1)[1])


def _start_sim(port: int, log: Path, duration: float, procs: list) -> tuple[subprocess.Popen, float]:
    sim = subprocess.Popen([sys.executable, str(SIM), "--adapter", f"127.0.0.1:{port}", "--rate", "1000",
                            "--duration", str(duration), "--torque-log", str(log)],
                           stdout=subprocess.PIPE, text=True, cwd=REPO)
    procs.append(sim)
    _readline(sim, "READY")
    return sim, time.monotonic()  # its first datagram follows the READY line


def _start_assist(rig: str, endpoint: str, torque: float, procs: list) -> tuple[subprocess.Popen, float]:
    """An assistance answering each vehicle state; returns it and the time of its first command."""
    a = subprocess.Popen([sys.executable, "-c", ASSIST_RESTARTABLE, rig, endpoint, str(torque)],
                         stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
    procs.append(a)
    line = _readline(a, "FIRST")
    return a, float(line.split()[1])


def _rise_per_sample(rows: list[tuple[float, float]]) -> float:
    return max((abs(b) - abs(a) for (_, a), (_, b) in zip(rows, rows[1:])), default=0.0)


def _ramp_excess(rows: list[tuple[float, float]], rate: float) -> float:
    """Largest ``|q| - rate * (t - t0)`` [N m] over the rows, t0 the last row with zero torque
    before it: how far the torque got above a ramp from zero at ``rate`` [N m/s] (<= 0 for a
    ramp; a cut during the ramp freezes the supervisor's envelope, so this bound still holds)."""
    t0, worst = None, -math.inf
    for t, q in rows:
        if q == 0.0:
            t0 = t
        elif t0 is not None:
            worst = max(worst, abs(q) - rate * (t - t0))
    return worst


def assist_restart_trial(torque: float = 2.0, timeout: float = 30.0) -> dict:
    """SIGKILL the assistance, start it again (its sequence numbers start again at 1), measure at
    the simulator: the fade to zero, the time from its first new command until its torque is
    applied again (``resume_ms``: accepted, the ramp has begun) and until the request is reached
    (``ramp_ms``: the ramp from zero at the ISO rise rate, longer when the loaded machine makes
    the watchdogs cut meanwhile), and the largest rise per received sample (a ramp, not a step)."""
    from ..adapters.safety import SafetyConfig
    from ..runtime.router import spawn_router

    rig = f"assistrestart{os.getpid()}{int(time.time() * 1e3) % 100000}"
    router = spawn_router(rig=rig, lease_ms=1000)
    procs: list[subprocess.Popen] = []
    events = _Events(router.endpoint, rig)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "torque.csv"
        try:
            port = _start_adapter(rig, router.endpoint, procs)
            _start_sim(port, log, 120, procs)
            first, _ = _start_assist(rig, router.endpoint, torque, procs)
            _wait_rows(log, lambda r: len(r) > 100 and all(abs(x[1] - torque) < 1e-9 for x in r[-50:]), timeout)
            t_kill = time.monotonic()
            first.send_signal(signal.SIGKILL)
            first.wait(10)
            rows = _wait_rows(log, lambda r: any(t > t_kill and q == 0.0 for t, q in r), timeout)
            t_zero = next(t for t, q in rows if t > t_kill and q == 0.0)
            _, t_first = _start_assist(rig, router.endpoint, torque, procs)
            rows = _wait_rows(log, lambda r: any(t > t_first and abs(q - torque) < 1e-9 for t, q in r), timeout)
            t_back = next(t for t, q in rows if t > t_first and abs(q - torque) < 1e-9)
            after = [(t, q) for t, q in rows if t_zero <= t <= t_back]
            t_nonzero = next(t for t, q in after if q != 0.0)
            # the loss is a stale input (liveliness token gone), the return of a process whose
            # commands number from 1 again a restart
            restarts = events.wait("SERVICE_RESTART", t_kill, lambda e: len(e) >= 1, timeout)
            lost = [x for x in events.of("STALE_INPUT", t_kill) if "liveliness" in x[3]]
            during: dict[str, int] = {}
            for t, k, src, _ in list(events.items):
                if t_first <= t <= t_back:
                    name = f"{events.kinds.Name(k)}/{src}"
                    during[name] = during.get(name, 0) + 1
            return {
                "fade_ms": (t_zero - t_kill) * 1e3,
                "resume_ms": (t_nonzero - t_first) * 1e3,    # first new command -> torque again (ramp)
                "ramp_ms": (t_back - t_first) * 1e3,         # first new command -> request reached
                "max_rise_per_sample": _rise_per_sample(after),
                "ramp_excess": _ramp_excess(after, SafetyConfig().ramp_rate),
                "ramp_rate": SafetyConfig().ramp_rate,
                "bounded": all(abs(q) <= abs(torque) + 1e-9 for _, q in rows if q is not None),
                "restart_events": [r for _, _, _, r in lost + restarts],
                "events_during_resume": during,
            }
        finally:
            for p in reversed(procs):
                _stop(p)
            events.close()
            router.stop()


def sim_restart_trial(torque: float = 1.0, timeout: float = 30.0) -> dict:
    """The simulator crashes (SIGKILL) and a new one starts (its UDP sequence back at 1, a new
    port): the time from its first datagram until it receives the adapter's datagrams again
    (resync) and until the assistance torque is applied again; the adapter's restart events."""
    from ..adapters.safety import SafetyConfig
    from ..runtime.router import spawn_router

    rig = f"simrestart{os.getpid()}{int(time.time() * 1e3) % 100000}"
    router = spawn_router(rig=rig, lease_ms=1000)
    procs: list[subprocess.Popen] = []
    events = _Events(router.endpoint, rig)
    with tempfile.TemporaryDirectory() as tmp:
        log1, log2 = Path(tmp) / "torque1.csv", Path(tmp) / "torque2.csv"
        try:
            port = _start_adapter(rig, router.endpoint, procs)
            sim1, _ = _start_sim(port, log1, 120, procs)
            _start_assist(rig, router.endpoint, torque, procs)
            # the torque reached the first simulator (its log is written in 8 KiB blocks), and its
            # sequence is far past the reorder window
            rows1 = _wait_rows(log1, lambda r: len(r) > 200 and abs(r[-1][1] - torque) < 1e-9, timeout)
            t_crash = time.monotonic()
            sim1.send_signal(signal.SIGKILL)
            sim1.wait(10)
            sim2, t_start2 = _start_sim(port, log2, 120, procs)
            rows = _wait_rows(log2, lambda r: any(abs(q - torque) < 1e-9 for _, q in r), timeout)
            t_reply = rows[0][0]
            t_nonzero = next(t for t, q in rows if q != 0.0)
            t_back = next(t for t, q in rows if abs(q - torque) < 1e-9)
            restarts = events.wait("SERVICE_RESTART", t_crash, lambda e: any(x[2] == "driver" for x in e),
                                   timeout)
            return {
                "resync_ms": (t_reply - t_start2) * 1e3,       # first reply to the new simulator
                "resume_ms": (t_nonzero - t_start2) * 1e3,     # assistance torque applied again
                "back_ms": (t_back - t_start2) * 1e3,          # request reached (after the ramp)
                "max_rise_per_sample": _rise_per_sample(rows),
                "ramp_excess": _ramp_excess([(t, q) for t, q in rows if t <= t_back], SafetyConfig().ramp_rate),
                "restart_events": [r for _, _, src, r in restarts if src == "driver"],
                "bounded": all(abs(q) <= abs(torque) + 1e-9 for _, q in rows1 + rows),
            }
        finally:
            for p in reversed(procs):
                _stop(p)
            events.close()
            router.stop()


def clean_run_trial(duration: float = 10.0, torque: float = 1.5, timeout: float = 30.0) -> dict:
    """A clean real-time run (UDP simulator at 1 kHz, an assistance answering each vehicle state)
    of ``duration`` seconds once the torque is applied: the adapter's SafetyEvents by kind
    (``BAD_MESSAGE`` must be 0: nothing in a clean run is a bad message)."""
    from ..runtime.router import spawn_router

    rig = f"cleanrun{os.getpid()}{int(time.time() * 1e3) % 100000}"
    router = spawn_router(rig=rig, lease_ms=1000)
    procs: list[subprocess.Popen] = []
    events = _Events(router.endpoint, rig)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "torque.csv"
        try:
            port = _start_adapter(rig, router.endpoint, procs)
            sim, _ = _start_sim(port, log, duration + timeout, procs)
            _start_assist(rig, router.endpoint, torque, procs)
            rows = _wait_rows(log, lambda r: any(abs(q - torque) < 1e-9 for _, q in r), timeout)
            t0 = next(t for t, q in rows if abs(q - torque) < 1e-9)
            rows = _wait_rows(log, lambda r: r[-1][0] >= t0 + duration, duration + timeout)
            # the events published up to the end of the window have arrived (same session order)
            time.sleep(0.2)
            window = [e for e in list(events.items) if t0 <= e[0] <= t0 + duration + 0.2]
            kinds = events.kinds
            by_kind: dict[str, int] = {}
            for _, k, src, _ in window:
                name = f"{kinds.Name(k)}/{src}"
                by_kind[name] = by_kind.get(name, 0) + 1
            bad = sum(1 for _, k, _, _ in window if k == kinds.Value("BAD_MESSAGE"))
            return {
                "duration_s": duration,
                "bad_message": bad,
                "events": by_kind,
                "samples": sum(1 for t, _ in rows if t0 <= t <= t0 + duration),
                "bounded": all(abs(q) <= abs(torque) + 1e-9 for _, q in rows),
            }
        finally:
            for p in reversed(procs):
                _stop(p)
            events.close()
            router.stop()


def bench_restarts(quick: bool = False) -> dict:
    """Figures for ``ecopilot bench`` (part of :func:`bench_faults`): worst resume after an
    assistance SIGKILL + restart and after a simulator restart, and the BAD_MESSAGE events of a
    clean 10 s real-time run (must be 0)."""
    n = 1 if quick else 3
    assist = [assist_restart_trial() for _ in range(n)]
    sims = [sim_restart_trial() for _ in range(n)]
    clean = clean_run_trial(10.0)
    return {
        "fault_assist_restart_resume_ms": max(a["resume_ms"] for a in assist),
        "fault_assist_restart_ramp_ms": max(a["ramp_ms"] for a in assist),
        "fault_assist_restart_fade_ms": max(a["fade_ms"] for a in assist),
        "fault_sim_restart_resync_ms": max(s["resync_ms"] for s in sims),
        "fault_sim_restart_resume_ms": max(s["resume_ms"] for s in sims),
        "fault_false_rejections": clean["bad_message"],
        "fault_restart_torque_bounded": all(x["bounded"] for x in assist + sims + [clean]),
    }


# ------------------------------------------------------------------ faults of the wheel adapter itself
WHEEL_ASSIST = r"""
import sys, time
from schemas import assist_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import declare_alive, wait_matching
from services.bus.typed import TypedPublisher
rig, router, torque = sys.argv[1], sys.argv[2], float(sys.argv[3])
s = open_session(router)
pub = TypedPublisher(s, keys.assist_command(rig), assist_pb2.AssistCommand, sender="assistance")
tok = declare_alive(s, rig, "assistance")
wait_matching(pub, 30)
print("READY", flush=True)
t_next = time.monotonic()
while True:
    pub.put(assist_pb2.AssistCommand(torque=torque))
    t_next += 0.001
    d = t_next - time.monotonic()
    if d > 0:
        time.sleep(d)
    else:
        t_next = time.monotonic()
"""


class WheelFaultRig:
    """Router, fake FF device server (in this process: the device boundary), the adapter process
    on ``--source fake-wheel --fake-wheel-socket`` and an assistance asking for more than the cap.

    Use as a context manager; :meth:`at_cap` waits until the device plays the capped torque.
    Attributes: ``server`` (:class:`~services.adapters.wheel_fake.FakeFFServer`), ``adapter``
    (Popen), ``level_cap`` (device level of the cap), ``rig``, ``router``, ``service``.
    """

    def __init__(self, cap: float = 2.0, ask: float = 5.0, rate: float = 500.0, timeout: float = 30.0) -> None:
        from ..adapters.wheel import WheelCalibration

        self.cap, self.ask, self.rate, self.timeout = cap, ask, rate, timeout
        self.level_cap = WheelCalibration().level(cap)
        self.rig = f"wheelfault{os.getpid()}{int(time.time() * 1e3) % 100000}"
        self.service = "wheel-adapter"
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "WheelFaultRig":
        from ..adapters.wheel_fake import FakeFFServer
        from ..runtime.router import spawn_router

        self._tmp = tempfile.TemporaryDirectory()
        self.router = spawn_router(rig=self.rig, lease_ms=1000)
        try:
            self.server = FakeFFServer(str(Path(self._tmp.name) / "ff.sock")).start()
            self.adapter = subprocess.Popen(
                [sys.executable, "-m", "services.adapters.node", "--rig", self.rig, "--router", self.router.endpoint,
                 "--source", "fake-wheel", "--fake-wheel-socket", self.server.path, "--rate", str(self.rate),
                 "--torque-cap", str(self.cap)], stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
            self.procs.append(self.adapter)
            _readline(self.adapter, "ecopilot-adapter ready", self.timeout)
            assist = subprocess.Popen([sys.executable, "-c", WHEEL_ASSIST, self.rig, self.router.endpoint,
                                       str(self.ask)], stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env())
            self.procs.append(assist)
            _readline(assist, "READY", self.timeout)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        for p in reversed(self.procs):
            _stop(p)
        self.server.stop() if hasattr(self, "server") else None
        self.router.stop()
        self._tmp.cleanup()

    def at_cap(self, hold: float = 0.1) -> None:
        """Readiness on the device: it has played the capped level for ``hold`` s (RuntimeError if never)."""
        deadline = time.monotonic() + self.timeout
        since = None
        while time.monotonic() < deadline:
            if self.server.force() == self.level_cap:
                since = since or time.monotonic()
                if time.monotonic() - since >= hold:
                    return
            else:
                since = None
            self.server.wait(lambda d: False, 0.005)
        raise RuntimeError(f"device never held level {self.level_cap} (now {self.server.force()})")

    def wait_zero(self, t_fault: float, timeout: float = 5.0) -> float:
        """Time [ms] from ``t_fault`` (monotonic) to zero force at the device; inf if it never came."""
        if not self.server.wait(lambda d: d.zero_since() is not None, timeout):
            return float("inf")
        return (self.server.zero_since() - t_fault) * 1e3


def adapter_fault_trial(sig: int, cap: float = 2.0, timeout: float = 30.0) -> dict:
    """Inject ``sig`` into the wheel adapter playing the cap; torque measured at the fake device.

    SIGSTOP: time to zero at the device (the effect's replay length runs out), then SIGCONT.
    SIGHUP/SIGQUIT/SIGTERM/SIGINT: sent while the reply to an upload is withheld (the signal lands
    inside ``write()``); time to zero, exit code, effect erased. SIGKILL: time to zero (the server
    sees the 'event file' close and erases the effect, as the kernel does).

    Returns ``zero_ms``, ``bounded`` (the device never exceeded the capped level), and per kind
    ``exit_code``, ``erased``, ``deadlock`` (did not exit within 5 s), ``stays_zero``.
    """
    with WheelFaultRig(cap=cap, timeout=timeout) as rig:
        srv = rig.server
        rig.at_cap()
        out: dict = {"signal": signal.Signals(sig).name}
        if sig == signal.SIGSTOP:
            t0 = time.monotonic()
            rig.adapter.send_signal(sig)
            out["zero_ms"] = rig.wait_zero(t0)
            # the stopped adapter refreshes nothing: the device stays at zero while it is stopped
            srv.wait(lambda d: False, 0.3)
            out["stays_zero"] = srv.zero_since() is not None
            t_cont = time.monotonic()
            rig.adapter.send_signal(signal.SIGCONT)
            out["resumed"] = srv.wait(lambda d: d.force() == rig.level_cap, timeout)
            with srv.lock:  # the device force after SIGCONT: it ramps up again from zero
                tf = [(t - t_cont, f) for t, f in srv.dev.forces if t >= t_cont]
            fs = [f for _t, f in tf]
            n = fs.index(rig.level_cap) + 1 if rig.level_cap in fs else len(fs)
            out["resume_forces"] = fs[:n]
            out["resume_forces_t"] = [t for t, _f in tf[:n]]   # s since SIGCONT (same monotonic clock)
        else:
            catchable = sig != signal.SIGKILL
            if catchable:
                srv.hold_next_upload()
                if not srv.held.wait(timeout):
                    raise RuntimeError("no upload to hold")
            t0 = time.monotonic()
            rig.adapter.send_signal(sig)
            if catchable:
                srv.request_while_held.wait(3.0)  # the handler talks to the device (or never does)
                srv.resume()
            try:
                out["exit_code"] = rig.adapter.wait(5.0)
                out["deadlock"] = False
            except subprocess.TimeoutExpired:
                out["exit_code"], out["deadlock"] = None, True
            out["zero_ms"] = rig.wait_zero(t0)
            with srv.lock:  # what made it zero: a device call at that instant, else the replay expiry
                z = srv.dev.zero_since()
                out["zero_cause"] = next((c[0] for t, c in reversed(srv.dev.timed) if t == z), "expiry")
            snap = srv.snapshot()
            calls = [c[0] for c in snap["calls"]]
            out["erased"] = snap["effects"] == 0 and ("erase" in calls or calls[-1] == "close")
            out["erased_by_adapter"] = "erase" in calls
            out["last_calls"] = [" ".join(map(str, c)) for c in snap["calls"][-4:]]
        out["bounded"] = srv.snapshot()["max_abs"] <= rig.level_cap
        return out


def bench_faults_adapter(quick: bool = False) -> dict:
    """Figures for ``ecopilot bench`` (part of ``--only bench_faults``): the wheel adapter itself
    at the cap, SIGSTOP -> zero at the device [ms] and SIGHUP during an upload -> zero [ms], worst
    over the trials, with the torque bounded and the effect erased."""
    n = 1 if quick else 3
    stops = [adapter_fault_trial(signal.SIGSTOP) for _ in range(n)]
    hups = [adapter_fault_trial(signal.SIGHUP) for _ in range(n)]
    return {
        "fault_adapter_stop_torque_ms": max(r["zero_ms"] for r in stops),
        "fault_adapter_hup_torque_ms": max(r["zero_ms"] for r in hups),
        "fault_adapter_trials": len(stops) + len(hups),
        "fault_adapter_ok": all(r["bounded"] for r in stops + hups) and all(r["stays_zero"] for r in stops)
        and all(r["exit_code"] == 128 + signal.SIGHUP and r["erased_by_adapter"] for r in hups),
    }
