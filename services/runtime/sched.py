"""Optional OS scheduling controls for the loop's processes (never required).

``--rt-priority N`` asks for ``SCHED_FIFO`` priority ``N`` (1..99), ``--cpus 0,1`` pins the
process to those CPUs, ``--nice N`` renices it. They are applied by :func:`apply` *before* the
zenoh session is opened, so zenoh's runtime threads (created then) inherit them. What was
refused (no permission, a CPU that does not exist) is reported, not raised: the service runs
with the default scheduling and says so in its ready line (``sched=...``).
"""

from __future__ import annotations

import os

from ..errors import InputError


def parse_cpus(value: str | None) -> list[int] | None:
    """``"0,1"`` or ``"0-1"`` -> ``[0, 1]``; None or ``""`` -> None."""
    if value is None or str(value).strip() == "":
        return None
    cpus: set[int] = set()
    try:
        for part in str(value).split(","):
            if "-" in part:
                lo, hi = part.split("-", 1)
                cpus.update(range(int(lo), int(hi) + 1))
            else:
                cpus.add(int(part))
    except ValueError:
        raise InputError(f"--cpus: {value!r} is not a CPU list like 0,1 or 0-1") from None
    if not cpus or min(cpus) < 0:
        raise InputError(f"--cpus: {value!r} is not a CPU list like 0,1 or 0-1")
    return sorted(cpus)


def _threads() -> list[int]:
    """Every thread of this process (Linux: ``/proc/self/task``), else just the caller (0).

    Linux applies a policy, an affinity and a nice value per thread: the threads already started
    when :func:`apply` runs (one an import started, say) would otherwise keep the default.
    """
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except (OSError, ValueError):
        return [0]


def _each_thread(fn) -> None:
    """``fn(tid)`` for every thread of this process; a thread that ended meanwhile is skipped."""
    for tid in _threads():
        try:
            fn(tid)
        except ProcessLookupError:
            pass


def apply(rt_priority: int = 0, cpus: list[int] | None = None, nice: int = 0) -> str:
    """Apply what is asked to the calling process, every thread it already has included; returns a
    report like ``fifo:20,cpus=0``."""
    done: list[str] = []
    if cpus:
        try:
            _each_thread(lambda tid: os.sched_setaffinity(tid, cpus))
            done.append("cpus=" + "+".join(map(str, cpus)))
        except (OSError, ValueError) as exc:
            done.append(f"cpus-refused({exc.__class__.__name__})")
    if nice:
        try:
            _each_thread(lambda tid: os.setpriority(os.PRIO_PROCESS, tid,
                                                    os.getpriority(os.PRIO_PROCESS, tid) + int(nice)))
            done.append(f"nice={int(nice)}")
        except OSError as exc:
            done.append(f"nice-refused({exc.__class__.__name__})")
    if rt_priority:
        if not 1 <= int(rt_priority) <= 99:
            raise InputError(f"--rt-priority: {rt_priority!r} is not in 1..99")
        try:
            _each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(rt_priority))))
            done.append(f"fifo:{int(rt_priority)}")
        except (OSError, AttributeError) as exc:
            done.append(f"fifo-refused({exc.__class__.__name__})")
    return ",".join(done) if done else "default"


def add_arguments(p) -> None:
    """The scheduling options of every loop process (service nodes, ping-pong)."""
    p.add_argument("--rt-priority", type=int, default=0,
                   help="SCHED_FIFO priority 1..99 (0: default scheduling); refused = reported, not fatal")
    p.add_argument("--cpus", default=None, help="pin to these CPUs, e.g. 0 or 0,1 (default: no pinning)")
    p.add_argument("--nice", type=int, default=0, help="renice by this much (default 0)")
