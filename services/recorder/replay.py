"""Republish a recording on the bus, at its recorded pace times ``rate`` or as fast as possible,
and wait until it is delivered before returning.

Payload bytes are republished unchanged (headers keep their original seq and stamps) on each
channel's topic, through :mod:`services.bus.typed` with the encoding of the channel's schema
(``application/protobuf;ecopilot.v1.<Type>``); ``<key>/raw`` channels are republished on ``<key>``
(encoding ``application/octet-stream``) only with ``include_raw``. Topics can be moved to another
rig (``rig=``) so a replay does not mix with a live rig.

Delivery: zenoh has no end-to-end acknowledgement, and a session closed right after its last put
loses what is still queued (``--rate max`` once lost its last 0.8 s at a second recorder, which
then reported ``gaps=0``: a lost tail is not a gap). So before the first message the replay waits
until every topic has a matching subscriber (``wait_s``), and after the last one it asks every
recorder of the target rig (queryable ``ecopilot/<rig>/received/<name>``, which replies what it has
written and flushed per key) until each has the replayed count on each topic, or until
``confirm_timeout_s`` pass without progress. The report says what was sent per topic and what
was not confirmed, by whom.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.bus import keys
from services.errors import InputError

from .reader import check_recording, iter_raw


@dataclass
class ReplayReport:
    """What a replay sent and what its recorders confirmed.

    Attributes
    ----------
    messages : messages published.
    per_topic : messages published per bus key.
    wall_s, span_s : wall time of the publishing [s], recorded log-time span replayed [s].
    no_subscriber : keys that had no matching subscriber after ``wait_s`` (published anyway).
    confirmers : recorder name -> per key samples it confirmed (written and flushed) of this replay.
    unconfirmed : recorder name -> per key samples it did not confirm (missing) when the wait ended.
    confirm_s : wall time spent waiting for the confirmations [s].
    """

    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    span_s: float = 0.0
    no_subscriber: list[str] = field(default_factory=list)
    confirmers: dict[str, dict[str, int]] = field(default_factory=dict)
    unconfirmed: dict[str, dict[str, int]] = field(default_factory=dict)
    confirm_s: float = 0.0

    @property
    def confirmed(self) -> bool:
        """True when at least one recorder answered and every recorder confirmed every message."""
        return bool(self.confirmers) and not self.unconfirmed

    def as_dict(self) -> dict:
        return {"messages": self.messages, "per_topic": dict(sorted(self.per_topic.items())),
                "wall_s": self.wall_s, "span_s": self.span_s, "no_subscriber": self.no_subscriber,
                "confirmers": self.confirmers, "unconfirmed": self.unconfirmed,
                "confirmed": self.confirmed, "confirm_s": self.confirm_s}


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


def received_counts(session, rigs: set[str], timeout: float = 2.0) -> dict[str, dict[str, int]]:
    """Ask every ``ecopilot/<rig>/received/*`` queryable: recorder name -> samples per key written
    and flushed. Replies that are not the recorder's JSON are ignored."""
    out: dict[str, dict[str, int]] = {}
    for rig in sorted(rigs):
        for reply in session.get(keys.received_all(rig), timeout=timeout):
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            try:
                doc = json.loads(ok.payload.to_bytes())
                name = f"{rig}/{doc['service']}"
                out[name] = {str(k): int(v) for k, v in doc["received"].items()}
            except (ValueError, KeyError, TypeError):
                continue
    return out


def _wait_matching(pubs: dict, wait_s: float) -> list[str]:
    """Wait up to ``wait_s`` for every publisher to match a subscriber; the keys that did not."""
    deadline = time.monotonic() + wait_s
    for pub in pubs.values():
        while not pub.matching and time.monotonic() < deadline:
            time.sleep(0.01)
    return sorted({pub.key for pub in pubs.values() if not pub.matching})


def replay(path: str | Path, session, *, rate: float | None = 1.0, rig: str | None = None,
           include_raw: bool = False, topics: list[str] | None = None, wait_s: float = 5.0,
           confirm_timeout_s: float = 10.0) -> ReplayReport:
    """Publish every message of ``path`` through ``session`` (BLOCK congestion control), then wait
    for the recorders of the target rig to confirm them.

    Parameters
    ----------
    rate : pace factor on log time (2.0 = twice as fast); None = as fast as possible.
    rig : republish under ``ecopilot/<rig>/...`` instead of the recorded rig.
    include_raw : also republish undecodable payloads (fault reproduction).
    topics : only these channel topics.
    wait_s : how long to wait for a matching subscriber on every topic before the first message [s].
    confirm_timeout_s : stop waiting for confirmations after this long without progress [s]
        (0: do not wait).
    """
    from mcap.reader import make_reader

    from services.bus.typed import RawPublisher, TypedPublisher, class_of_encoding, PROTOBUF_ENCODING

    if not wait_s >= 0 or not confirm_timeout_s >= 0:
        raise InputError(f"wait: {wait_s!r} / {confirm_timeout_s!r} s must be >= 0")
    p = check_recording(path)
    with open(p, "rb") as f:
        summary = make_reader(f).get_summary()
    pubs: dict[str, object] = {}     # channel topic -> publisher
    for ch in summary.channels.values():
        if topics is not None and ch.topic not in topics:
            continue
        target = _target(ch.topic, rig, include_raw)
        if target is None:
            continue
        schema = summary.schemas.get(ch.schema_id)
        cls = (class_of_encoding(f"{PROTOBUF_ENCODING};{schema.name}")
               if schema is not None and schema.encoding == "protobuf" else None)
        pubs[ch.topic] = (TypedPublisher(session, target, cls, sender="replay") if cls is not None
                          else RawPublisher(session, target))
    rep = ReplayReport()
    rigs = {keys.split(pub.key)[0] for pub in pubs.values()}
    try:
        rep.no_subscriber = _wait_matching(pubs, wait_s) if pubs else []
        base = received_counts(session, rigs) if confirm_timeout_s > 0 and pubs else {}
        retry_until = time.monotonic() + 1.0   # a recorder matched but its queryable not yet known here
        while not base and confirm_timeout_s > 0 and len(rep.no_subscriber) < len(
                {pub.key for pub in pubs.values()}) and time.monotonic() < retry_until:
            time.sleep(0.05)
            base = received_counts(session, rigs)
        t_wall0 = time.monotonic()
        t_log0 = None
        with open(p, "rb") as f:
            for _schema, channel, msg in iter_raw(p, f, topics):
                pub = pubs.get(channel.topic)
                if pub is None:
                    continue
                if t_log0 is None:
                    t_log0 = msg.log_time
                if rate is not None:
                    due = t_wall0 + (msg.log_time - t_log0) / 1e9 / rate
                    delay = due - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                pub.put_bytes(msg.data)
                rep.messages += 1
                rep.per_topic[pub.key] = rep.per_topic.get(pub.key, 0) + 1
                rep.span_s = (msg.log_time - t_log0) / 1e9
        rep.wall_s = time.monotonic() - t_wall0
        if base:
            _confirm(session, rigs, base, rep, confirm_timeout_s)
    finally:
        for pub in pubs.values():
            pub.undeclare()
    return rep


def _confirm(session, rigs: set[str], base: dict[str, dict[str, int]], rep: ReplayReport,
             timeout_s: float) -> None:
    """Poll the recorders of ``base`` until each confirms ``rep.per_topic`` or ``timeout_s`` pass
    without progress; fill ``rep.confirmers`` and ``rep.unconfirmed``."""
    t0 = time.monotonic()
    last_progress, last_total = t0, -1
    while True:
        now_counts = received_counts(session, rigs)
        confirmed: dict[str, dict[str, int]] = {}
        missing: dict[str, dict[str, int]] = {}
        total = 0
        for name, before in base.items():
            after = now_counts.get(name, {})
            got = {k: min(n, max(0, after.get(k, 0) - before.get(k, 0))) for k, n in rep.per_topic.items()}
            confirmed[name] = got
            total += sum(got.values())
            short = {k: n - got[k] for k, n in rep.per_topic.items() if got[k] < n}
            if short:
                missing[name] = short
        now = time.monotonic()
        if total > last_total:
            last_total, last_progress = total, now
        if not missing or now - last_progress > timeout_s:
            break
        time.sleep(0.05)
    rep.confirmers, rep.unconfirmed = confirmed, missing
    rep.confirm_s = time.monotonic() - t0
