"""A lab of several hosts on one Linux machine: network namespaces joined by an emulated switch.

Each host is a network namespace (``mh<id>-sim``, ``-ctl``, ``-rec``: unique per run) with its own
loopback and one interface ``lab0`` carrying the host's lab address (``10.10.0.10``, ``.20``,
``.30``, the addresses of ``deploy/lab/``). The ``lab0`` interfaces are TAP devices whose other
side is a switch process in the root namespace (``python -m services.bench.netlab hub``), which
forwards Ethernet frames between them and, per host uplink, adds delay, jitter and loss or cuts
the host off (a partition). It does in user space what ``tc netem`` on a veth does, because the
kernels this runs on do not all ship ``sch_netem`` (:func:`netem_available` says whether this
one does; the switch is used either way, so every run measures the same thing).

Impairment model: a frame sent by host ``i`` is delayed by ``delay_i + U(-jitter_i, +jitter_i)``
and dropped with probability ``loss_i`` on host ``i``'s uplink (as netem on ``i``'s egress);
frames keep their order per uplink (no reordering). A partitioned host's frames are dropped in
both directions.

Nothing here is used by the services; tests and ``ecopilot bench`` use it.
"""

from __future__ import annotations

import fcntl
import heapq
import json
import os
import random
import select
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

#: the hosts of deploy/lab/ and their lab addresses
HOSTS = {"sim": "10.10.0.10", "ctl": "10.10.0.20", "rec": "10.10.0.30"}
LAB_IFACE = "lab0"
_TUNSETIFF = 0x400454CA
_IFF_TAP = 0x0002
_IFF_NO_PI = 0x1000


def _run(argv: list[str], check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, check=check, timeout=20)


def namespaces_permitted() -> tuple[bool, str]:
    """Whether this process may build the namespace lab; ``(False, reason)`` if not."""
    if sys.platform != "linux":
        return False, f"network namespaces need Linux, this is {sys.platform}"
    if os.geteuid() != 0:
        return False, "network namespaces need root (ip netns add)"
    if shutil.which("ip") is None:
        return False, "iproute2 (ip) is not installed"
    if not os.path.exists("/dev/net/tun"):
        return False, "/dev/net/tun is missing (TAP devices of the emulated switch)"
    name = f"mhprobe{os.getpid()}"
    r = _run(["ip", "netns", "add", name], check=False)
    if r.returncode != 0:
        return False, f"ip netns add refused: {r.stderr.strip()}"
    _run(["ip", "netns", "del", name], check=False)
    return True, ""


def netem_available() -> tuple[bool, str]:
    """Whether ``tc qdisc ... netem`` works in a namespace here (information for reports)."""
    if shutil.which("tc") is None:
        return False, "tc is not installed"
    name = f"mhnetem{os.getpid()}"
    if _run(["ip", "netns", "add", name], check=False).returncode != 0:
        return False, "ip netns add refused"
    try:
        _run(["ip", "-n", name, "link", "add", "v0", "type", "veth", "peer", "name", "v1"], check=False)
        r = _run(["ip", "netns", "exec", name, "tc", "qdisc", "add", "dev", "v0", "root", "netem",
                  "delay", "5ms", "2ms", "loss", "1%"], check=False)
        return (r.returncode == 0), (r.stderr.strip() or "ok")
    finally:
        _run(["ip", "netns", "del", name], check=False)


# --------------------------------------------------------------------------------------------
# the switch process
@dataclass
class _Port:
    name: str
    fd: int
    delay: float = 0.0      # s
    jitter: float = 0.0     # s
    loss: float = 0.0       # probability
    cut: bool = False
    last_due: float = 0.0
    frames_in: int = 0
    dropped_loss: int = 0
    dropped_cut: int = 0
    delivered: int = 0


def _open_tap(name: str) -> int:
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, _TUNSETIFF, struct.pack("16sH", name.encode(), _IFF_TAP | _IFF_NO_PI))
    return fd


def hub_main(taps: list[str], seed: int = 1) -> int:
    """Run the switch on TAP devices ``taps`` (created here); commands on stdin, JSON replies on stdout.

    Commands: ``link I DELAY_MS JITTER_MS LOSS`` (host uplink I, loss in [0, 1]), ``cut I``,
    ``heal I``, ``stats``, ``quit``. Prints ``hub ready`` once the devices exist.
    """
    rng = random.Random(seed)
    ports = [_Port(t, _open_tap(t)) for t in taps]
    by_fd = {p.fd: i for i, p in enumerate(ports)}
    macs: dict[bytes, int] = {}
    queue: list[tuple[float, int, int, bytes]] = []   # (due, seq, out port, frame)
    seq = 0
    print("hub ready", flush=True)
    stdin = sys.stdin.fileno()
    os.set_blocking(stdin, False)
    buf = b""
    rfds = [stdin] + [p.fd for p in ports]
    while True:
        now = time.monotonic()
        timeout = max(0.0, queue[0][0] - now) if queue else 0.5
        readable, _, _ = select.select(rfds, [], [], timeout)
        for fd in readable:
            if fd == stdin:
                chunk = os.read(stdin, 4096)
                if not chunk:
                    return 0
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    reply = _hub_command(ports, line.decode().split())
                    if reply is None:
                        return 0
                    print(json.dumps(reply), flush=True)
                continue
            i = by_fd[fd]
            src = ports[i]
            for _ in range(64):
                try:
                    frame = os.read(fd, 65536)
                except BlockingIOError:
                    break
                except OSError:   # the device went away (namespace deleted)
                    rfds = [x for x in rfds if x != fd]
                    break
                if len(frame) < 14:
                    continue
                src.frames_in += 1
                macs[frame[6:12]] = i
                dst = macs.get(frame[0:6])
                outs = [dst] if dst is not None and dst != i else [j for j in range(len(ports)) if j != i]
                if src.cut:
                    src.dropped_cut += 1
                    continue
                if src.loss > 0.0 and rng.random() < src.loss:
                    src.dropped_loss += 1
                    continue
                t = time.monotonic()
                due = t + src.delay + (rng.uniform(-src.jitter, src.jitter) if src.jitter else 0.0)
                due = max(due, src.last_due, t)   # no reordering on an uplink
                src.last_due = due
                for j in outs:
                    seq += 1
                    heapq.heappush(queue, (due, seq, j, frame))
        now = time.monotonic()
        while queue and queue[0][0] <= now:
            _, _, j, frame = heapq.heappop(queue)
            dst = ports[j]
            if dst.cut:
                dst.dropped_cut += 1
                continue
            try:
                os.write(dst.fd, frame)
                dst.delivered += 1
            except OSError:   # interface down or queue full: a lost frame, as on a wire
                pass


def _hub_command(ports: list[_Port], words: list[str]) -> dict | None:
    try:
        if not words:
            return {"ok": True}
        cmd = words[0]
        if cmd == "quit":
            return None
        if cmd == "stats":
            return {"ok": True, "ports": [{"name": p.name, "frames_in": p.frames_in, "dropped_loss": p.dropped_loss,
                                           "dropped_cut": p.dropped_cut, "delivered": p.delivered,
                                           "delay_ms": p.delay * 1e3, "jitter_ms": p.jitter * 1e3,
                                           "loss": p.loss, "cut": p.cut} for p in ports]}
        p = ports[int(words[1])]
        if cmd == "link":
            p.delay, p.jitter, p.loss = float(words[2]) / 1e3, float(words[3]) / 1e3, float(words[4])
        elif cmd == "cut":
            p.cut = True
        elif cmd == "heal":
            p.cut = False
        else:
            return {"ok": False, "error": f"unknown command {cmd!r}"}
        return {"ok": True, "t": time.monotonic()}
    except (IndexError, ValueError) as exc:
        return {"ok": False, "error": str(exc)}


# --------------------------------------------------------------------------------------------
# the lab (used by tests and the bench)
@dataclass
class NetLab:
    """Three host namespaces on an emulated switch; always :meth:`close` it (or use ``with``).

    Attributes
    ----------
    ns : host -> namespace name; addr : host -> lab address.
    """

    hosts: tuple = ("sim", "ctl", "rec")
    seed: int = 1
    ns: dict = field(default_factory=dict)
    addr: dict = field(default_factory=dict)
    procs: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.id = f"mh{os.getpid() % 100000}{uuid.uuid4().hex[:4]}"
        self._hub: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._replies: list[dict] = []
        self._cond = threading.Condition()

    # ---- set-up / tear-down ---------------------------------------------------------------
    def open(self) -> "NetLab":
        try:
            taps = [f"{self.id}{h[0]}" for h in self.hosts]
            self._hub = subprocess.Popen([sys.executable, "-m", "services.bench.netlab", "hub", "--seed", str(self.seed)]
                                         + taps, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                         start_new_session=True)
            line = self._hub.stdout.readline()
            if line.strip() != "hub ready":
                raise RuntimeError(f"switch did not start: {line!r}")
            threading.Thread(target=self._pump, daemon=True).start()
            for h, tap in zip(self.hosts, taps):
                name = f"{self.id}-{h}"
                _run(["ip", "netns", "add", name])
                self.ns[h] = name
                self.addr[h] = HOSTS[h]
                _run(["ip", "link", "set", tap, "netns", name])
                _run(["ip", "-n", name, "link", "set", tap, "name", LAB_IFACE])
                _run(["ip", "-n", name, "addr", "add", f"{HOSTS[h]}/24", "dev", LAB_IFACE])
                _run(["ip", "-n", name, "link", "set", LAB_IFACE, "up"])
                _run(["ip", "-n", name, "link", "set", "lo", "up"])
        except BaseException:
            self.close()
            raise
        return self

    def _pump(self) -> None:
        for line in self._hub.stdout:
            with self._cond:
                self._replies.append(json.loads(line))
                self._cond.notify_all()

    def close(self) -> None:
        """Kill every process of the namespaces, delete them, stop the switch (idempotent)."""
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        for name in list(self.ns.values()):
            r = _run(["ip", "netns", "pids", name], check=False)
            for pid in r.stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _run(["ip", "netns", "del", name], check=False)
        self.ns.clear()
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        if self._hub is not None:
            if self._hub.poll() is None:
                self._hub.kill()
            self._hub.wait()
            self._hub = None

    def __enter__(self) -> "NetLab":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- processes -------------------------------------------------------------------------
    def spawn(self, host: str, argv: list[str], *, cwd: str | Path, log: str | Path | None = None,
              env: dict | None = None, stdout=None, stdin=None) -> subprocess.Popen:
        """Start ``argv`` in ``host``'s namespace (own process group), output to ``log`` or ``stdout``."""
        e = dict(os.environ)
        e.update(env or {})
        e.setdefault("PYTHONUNBUFFERED", "1")
        out = open(log, "ab") if log is not None else (stdout if stdout is not None else subprocess.DEVNULL)
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[host]] + list(argv), cwd=str(cwd), env=e,
                             stdout=out, stderr=subprocess.STDOUT if log is not None else None,
                             stdin=stdin if stdin is not None else subprocess.DEVNULL, start_new_session=True,
                             text=stdout is subprocess.PIPE)
        self.procs.append(p)
        return p

    # ---- impairments -------------------------------------------------------------------------
    def _command(self, line: str) -> dict:
        with self._cond:
            n = len(self._replies)
            self._hub.stdin.write(line + "\n")
            self._hub.stdin.flush()
            if not self._cond.wait_for(lambda: len(self._replies) > n, 5.0):
                raise RuntimeError(f"switch did not answer {line!r}")
            reply = self._replies[n]
        if not reply.get("ok"):
            raise RuntimeError(f"switch: {reply}")
        return reply

    def impair(self, host: str, delay_ms: float = 0.0, jitter_ms: float = 0.0, loss: float = 0.0) -> float:
        """Delay, jitter [ms] and loss probability on ``host``'s uplink; returns the monotonic time set."""
        return self._command(f"link {self.hosts.index(host)} {delay_ms} {jitter_ms} {loss}")["t"]

    def partition(self, host: str) -> float:
        """Cut ``host`` off the lab network (both directions); returns the monotonic time of the cut."""
        return self._command(f"cut {self.hosts.index(host)}")["t"]

    def heal(self, host: str) -> float:
        return self._command(f"heal {self.hosts.index(host)}")["t"]

    def stats(self) -> dict[str, dict]:
        return {h: p for h, p in zip(self.hosts, self._command("stats")["ports"])}


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m services.bench.netlab")
    sub = p.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hub", help="the emulated switch (root namespace)")
    h.add_argument("taps", nargs="+")
    h.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    if args.cmd == "hub":
        signal.signal(signal.SIGTERM, lambda *a: os._exit(0))
        return hub_main(args.taps, args.seed)
    return 2


if __name__ == "__main__":
    sys.exit(main())
