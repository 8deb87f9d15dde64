"""Helpers for the tests that start real processes (router, nodes, simulators).

Readiness is waited on, never slept for: a line a process prints (:class:`Lines`,
:func:`wait_line`), data another process wrote (:func:`wait_for` on a predicate), a zenoh
router answering (:func:`spawn_router`). Every helper that starts something returns it, and the
test stops it (:func:`stop`) in a ``finally``.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: the reference simulator (the UDP adapter's peer), its channel map
UDP_SIM = REPO / "deploy" / "udp_reference_sim.py"
UDP_MAP = REPO / "deploy" / "udp_channels.toml"

#: an assistance stand-in on the bus: ``python -c ASSIST RIG ROUTER TORQUE [free]`` answers every
#: vehicle state with ``TORQUE`` [N m] (``free``: publishes it at 1 kHz instead), alive as
#: ``assistance``; prints ``READY`` once its publisher is matched
ASSIST = r"""
import sys, time
from schemas import assist_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import declare_alive, wait_matching
from services.bus.typed import TypedPublisher, TypedSubscriber
rig, router, torque = sys.argv[1], sys.argv[2], float(sys.argv[3])
free = len(sys.argv) > 4 and sys.argv[4] == "free"
s = open_session(router)
def on_state(msg, key, ns):
    pub.put(assist_pb2.AssistCommand(torque=torque, step=msg.step))
pub = TypedPublisher(s, keys.assist_command(rig), assist_pb2.AssistCommand, sender="assistance")
sub = TypedSubscriber(s, keys.vehicle_state(rig), vehicle_pb2.VehicleState, on_state)
tok = declare_alive(s, rig, "assistance")
wait_matching(pub, 20)
print("READY", flush=True)
while True:
    if free:
        time.sleep(0.001)
        pub.put(assist_pb2.AssistCommand(torque=torque))
    else:
        time.sleep(1)
"""


def env(**extra: str) -> dict[str, str]:
    """This environment with this tree first on ``PYTHONPATH`` (so subprocesses import it)."""
    return {**os.environ, "PYTHONPATH": str(REPO), **extra}


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port free now (TCP by default)."""
    with socket.socket(socket.AF_INET, kind) as so:
        so.bind(("127.0.0.1", 0))
        return so.getsockname()[1]


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def wait_for(pred, timeout: float, what: str, poll: float = 0.02):
    """``pred()``'s first truthy value within ``timeout`` [s], else an AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"{what}: not within {timeout} s")


class Lines:
    """A process's text stream read to its end by a thread (the pipe never fills);
    ``wait(pattern)`` returns the first line matching the regular expression."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._t.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def wait(self, pattern: str, timeout: float, proc=None) -> str:
        rx = re.compile(pattern)

        def found():
            hit = next((x for x in list(self.lines) if rx.search(x)), None)
            if hit is None and proc is not None and proc.poll() is not None:
                self._t.join(1.0)   # what it printed before exiting
                hit = next((x for x in list(self.lines) if rx.search(x)), None)
                if hit is None:
                    raise AssertionError(f"exited {proc.returncode} before {pattern!r}:\n" + self.text(40))
            return hit

        return wait_for(found, timeout, f"{pattern!r} in\n" + self.text(40))

    def text(self, last: int | None = None) -> str:
        lines = list(self.lines)
        return "".join(lines[-last:] if last else lines)


def lines_of(proc: subprocess.Popen) -> Lines:
    """The :class:`Lines` reader of ``proc.stdout`` (one per process, made on first use)."""
    if getattr(proc, "lines", None) is None:
        proc.lines = Lines(proc.stdout)
    return proc.lines


def wait_line(proc: subprocess.Popen, pattern: str, timeout: float = 30.0) -> str:
    """The first line of ``proc``'s stdout matching ``pattern`` (an error if it exits first)."""
    return lines_of(proc).wait(pattern, timeout, proc)


def spawn(args: list[str], **kw) -> subprocess.Popen:
    """Start ``args`` in this tree (cwd, :func:`env`), stdout piped as text unless said otherwise."""
    kw.setdefault("stdout", subprocess.PIPE)
    kw.setdefault("env", env())
    return subprocess.Popen(args, text=True, cwd=REPO, **kw)


def spawn_python(*args: str, **kw) -> subprocess.Popen:
    """:func:`spawn` of this interpreter: ``spawn_python("-m", "services.recorder.node", ...)``."""
    return spawn([sys.executable, *args], **kw)


def spawn_router(rig: str, lease_ms: int = 1000, **kw):
    """An embedded zenoh router on a free loopback port, answering when returned
    (:func:`services.runtime.router.spawn_router`; ``.endpoint``, ``.stop()``)."""
    from services.runtime.router import spawn_router as spawn

    return spawn(rig=rig, lease_ms=lease_ms, **kw)


#: The adapter as a lab PC runs it (``deploy/lab/simulator.toml``, ``adapter.rt_priority``): SCHED_FIFO,
#: so that the other processes of a test on 2 cores cannot delay its fades. Refused (no permission),
#: the adapter says so in its ready line and runs with the default policy.
ADAPTER_RT = ("--rt-priority", "50")


def simulator_fifo(proc: subprocess.Popen, priority: int = 60) -> str:
    """Give the reference simulator (a stand-in for a simulator on its own PC) SCHED_FIFO
    ``priority``, above the adapter's: nothing on this machine but the kernel (or the VM's host)
    keeps it from running, so its own send times are the clock a stall is measured on
    (:func:`frozen_s`). Returns ``fifo:<priority>`` or why it was refused."""
    import os

    try:
        for tid in os.listdir(f"/proc/{proc.pid}/task"):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
        return f"fifo:{priority}"
    except (OSError, AttributeError) as exc:
        return f"fifo-refused({exc.__class__.__name__})"


def frozen_s(send_log: Path, t0: float, t1: float, period: float) -> float:
    """Time in [t0, t1] [s, monotonic] the reference simulator did not run: the sum over its send
    times' gaps longer than 3 periods of what exceeds one period. With the simulator at the top
    priority (:func:`simulator_fifo`) that is the machine frozen (the kernel, the VM's host), not
    the adapter: a stalled adapter leaves the simulator sending and the torques not coming back."""
    ts = []
    for ln in send_log.read_text().splitlines() if send_log.exists() else []:
        try:
            ts.append(float(ln))
        except ValueError:
            pass
    ts = [t for t in ts if t0 - 3 * period <= t <= t1]
    return sum(b - a - period for a, b in zip(ts, ts[1:]) if b - a > 3 * period and b > t0)


def udp_port(ready_line: str) -> int:
    """The UDP port in an adapter's ``ecopilot-adapter ready ... udp=HOST:PORT`` line."""
    m = re.search(r"udp=[\d.]+:(\d+)", ready_line)
    assert m, f"no udp=HOST:PORT in {ready_line!r}"
    return int(m.group(1))


def spawn_assist(rig: str, endpoint: str, torque: float, free: bool = False) -> subprocess.Popen:
    """The :data:`ASSIST` stand-in, returned once ready."""
    p = spawn_python("-c", ASSIST, rig, endpoint, str(torque), *(["free"] if free else []))
    try:
        wait_line(p, r"^READY")
    except BaseException:
        stop(p)
        raise
    return p


def torque_log(path: Path) -> list[tuple[float, float]]:
    """The reference simulator's ``--torque-log``: (monotonic time [s], torque [N m]) rows; a line
    being written is skipped."""
    rows = []
    for ln in path.read_text().splitlines() if path.exists() else []:
        parts = ln.split(",")
        if len(parts) == 2:
            try:
                rows.append((float(parts[0]), float(parts[1])))
            except ValueError:
                pass
    return rows


def stop(*procs: subprocess.Popen | None, timeout: float = 10.0) -> None:
    """SIGTERM each process still running (in the order given), wait ``timeout`` [s], then SIGKILL
    it (its whole process group when it leads one, ``start_new_session=True``)."""
    for p in procs:
        if p is None or p.poll() is not None:
            continue
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            try:
                leads = os.getpgid(p.pid) == p.pid
            except ProcessLookupError:
                leads = False
            if leads:
                os.killpg(p.pid, signal.SIGKILL)
            else:
                p.kill()
            p.wait()
