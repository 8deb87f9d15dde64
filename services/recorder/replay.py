"""Republish a recording on the bus, at its recorded pace times ``rate`` or as fast as possible.

Payload bytes are republished unchanged (headers keep their original seq and stamps) on each
channel's topic; ``<key>/raw`` channels are republished on ``<key>`` only with ``include_raw``.
Topics can be moved to another rig (``rig=``) so a replay does not mix with a live rig.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from services.bus import keys
from services.errors import InputError

from .reader import check_recording, iter_raw


@dataclass
class ReplayReport:
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    span_s: float = 0.0


def parse_rate(text: str) -> float | None:
    """``"max"`` -> None (as fast as possible); otherwise a factor > 0 (1 = recorded pace)."""
    if str(text).strip().lower() == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        raise InputError(f"--rate: {text!r} is not a number or 'max'") from None
    if not rate > 0 or rate != rate or rate == float("inf"):
        raise InputError(f"--rate: {text!r} must be > 0 (or 'max')")
    return rate


def _target(topic: str, rig: str | None, include_raw: bool) -> str | None:
    """Key to republish a channel on, or None to skip it."""
    raw_tail = "/" + keys.RAW_SUFFIX
    if topic.endswith(raw_tail):
        if not include_raw:
            return None
        topic = topic[: -len(raw_tail)]
    if rig is not None:
        _, suffix = keys.split(topic)
        topic = f"{keys.ROOT}/{keys.check_chunk('rig', rig)}/{suffix}"
    return topic


def replay(path: str | Path, session, *, rate: float | None = 1.0, rig: str | None = None,
           include_raw: bool = False, topics: list[str] | None = None) -> ReplayReport:
    """Publish every message of ``path`` through ``session`` (BLOCK congestion control).

    Parameters
    ----------
    rate : pace factor on log time (2.0 = twice as fast); None = as fast as possible.
    rig : republish under ``ecopilot/<rig>/...`` instead of the recorded rig.
    include_raw : also republish undecodable payloads (fault reproduction).
    topics : only these channel topics.
    """
    import zenoh

    p = check_recording(path)
    pubs: dict[str, object] = {}
    rep = ReplayReport()
    t_wall0 = time.monotonic()
    t_log0 = None
    with open(p, "rb") as f:
        for _schema, channel, msg in iter_raw(p, f, topics):
            target = _target(channel.topic, rig, include_raw)
            if target is None:
                continue
            if t_log0 is None:
                t_log0 = msg.log_time
            if rate is not None:
                due = t_wall0 + (msg.log_time - t_log0) / 1e9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            pub = pubs.get(target)
            if pub is None:
                pub = pubs[target] = session.declare_publisher(
                    target, congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(msg.data)
            rep.messages += 1
            rep.per_topic[target] = rep.per_topic.get(target, 0) + 1
            rep.span_s = (msg.log_time - t_log0) / 1e9
    rep.wall_s = time.monotonic() - t_wall0
    for pub in pubs.values():
        pub.undeclare()
    return rep
