"""Sequence gaps of a recording, per topic and sender, tolerant of reordering (no zenoh, no I/O).

A message that arrives after later ones of the same sender (zenoh delivers in order on one
route, but a lab of several routers has several routes between two hosts: after a partition
heals, samples queued on the longer route arrive after fresh ones on the direct route) is a
**late** arrival that fills a hole, not a gap followed by a reset. :class:`SeqTracker` keeps, per
sender, the highest sequence number seen and the holes still open below it; a hole becomes a
gap (:class:`Gap`, what the recorder writes as a marker) once it has been open for ``window_ns``
of receive time (:meth:`SeqTracker.settle`), or when the file ends, with what is still missing
then. A message received again (the same sequence number and source stamp as one of the last
:data:`RECENT_KEPT` received: a route change can deliver a sample on both routes) is a
**duplicate**. A sequence number at or below the highest one that is neither is a **reset** (a
restarted publisher counts from 1 again): the sender's open holes are final at once and its
stream starts over.

Used by the recorder (:class:`services.recorder.writer.RecordingWriter`) and by ``ecopilot rec
info`` (:func:`services.recorder.tools.info`), so both count the same gaps.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field

#: receive time a hole stays open for late arrivals before it is stated as a gap [ns]
REORDER_WINDOW_NS = 3_000_000_000


@dataclass
class Gap:
    """A hole in one sender's sequence numbers.

    Attributes
    ----------
    topic, sender : where; last_seq_before, first_seq_after : the sequence numbers received either
    side when the hole was seen; missing : how many never arrived (final once settled);
    late : how many arrived late, out of order, and filled part of it; last_log_ns_before,
    first_log_ns_after : receive times either side when the hole was seen [ns, Unix epoch].
    """

    topic: str
    sender: str
    last_seq_before: int
    first_seq_after: int
    last_log_ns_before: int
    first_log_ns_after: int
    missing: int = 0
    late: int = 0
    #: still missing, as sorted disjoint inclusive ranges [lo, hi]
    ranges: list = field(default_factory=list, repr=False)

    def marker(self) -> dict:
        """The JSON marker / metadata of the gap (``silent_s``: receive silence either side [s])."""
        return {"topic": self.topic, "sender": self.sender, "last_seq_before": self.last_seq_before,
                "first_seq_after": self.first_seq_after, "missing": self.missing, "late": self.late,
                "last_log_ns_before": self.last_log_ns_before, "first_log_ns_after": self.first_log_ns_after,
                "silent_s": (self.first_log_ns_after - self.last_log_ns_before) / 1e9}

    def fill(self, seq: int) -> bool:
        """Take ``seq`` out of the missing ranges; True if it was missing."""
        i = bisect.bisect_right(self.ranges, [seq, float("inf")]) - 1
        if i < 0:
            return False
        lo, hi = self.ranges[i]
        if not lo <= seq <= hi:
            return False
        repl = ([[lo, seq - 1]] if seq > lo else []) + ([[seq + 1, hi]] if seq < hi else [])
        self.ranges[i:i + 1] = repl
        self.missing -= 1
        self.late += 1
        return True


#: received (seq, stamp) per sender kept to recognise a duplicate
RECENT_KEPT = 4096

#: settled gaps per sender kept to recognise a message later still than the window
_SETTLED_KEPT = 16


class _Sender:
    __slots__ = ("hi", "open", "settled", "recent", "order", "last_ns")

    def __init__(self, seq: int, stamp_ns: int, recv_ns: int = 0) -> None:
        self.hi = seq
        self.last_ns = recv_ns   # receive time of its latest message (0: seeded, none received)
        self.open: list[Gap] = []
        self.settled: list[Gap] = []
        self.recent: dict[int, int] = {}
        self.order: deque = deque()
        self.remember(seq, stamp_ns)

    def remember(self, seq: int, stamp_ns: int) -> None:
        self.recent[seq] = stamp_ns
        self.order.append(seq)
        if len(self.order) > RECENT_KEPT:   # each seq is remembered once per stream
            self.recent.pop(self.order.popleft(), None)


class SeqTracker:
    """Gaps of every (topic, sender) stream of a recording, in receive order.

    Parameters
    ----------
    window_ns : how long [ns of receive time] a hole waits for late arrivals before it is final.
    """

    def __init__(self, window_ns: int = REORDER_WINDOW_NS) -> None:
        self.window_ns = int(window_ns)
        self._streams: dict[tuple[str, str], _Sender] = {}
        self._open = 0
        #: per topic: late arrivals (filled a hole), arrivals into a gap already stated,
        #: duplicates, resets
        self.late: dict[str, int] = {}
        self.duplicates: dict[str, int] = {}
        self.late_after_gap: dict[str, int] = {}
        self.resets: dict[str, int] = {}

    @property
    def open_holes(self) -> int:
        return self._open

    def seed(self, topic: str, sender: str, seq: int, stamp_ns: int = 0) -> None:
        """Start the stream of (``topic``, ``sender``) at ``seq`` as if received (the last one of the
        trial's previous part: the first message of this part then states what the restart lost)."""
        self._streams[(topic, sender)] = _Sender(seq, stamp_ns)

    def observe(self, topic: str, sender: str, seq: int, recv_ns: int, prev_recv_ns: int,
                stamp_ns: int = 0) -> tuple[str, list[Gap]]:
        """One message ``seq`` (source stamp ``stamp_ns``) of ``sender`` on ``topic`` received at ``recv_ns``.

        ``prev_recv_ns`` is the receive time of the topic's previous message (for the gap's silence).

        Returns
        -------
        (kind, final) : kind is ``"first"``, ``"next"``, ``"hole"`` (a new hole opened below it),
            ``"late"`` (it filled an open hole), ``"late_after_gap"`` (it belongs to a gap already
            stated, later than the window: the gap's count stands), ``"duplicate"`` (received
            already) or ``"reset"``; ``final`` the gaps a reset made final.
        """
        k = (topic, sender)
        s = self._streams.get(k)
        if s is None:
            self._streams[k] = _Sender(seq, stamp_ns, recv_ns)
            return "first", []
        s.last_ns = max(s.last_ns, recv_ns)
        if seq == s.hi + 1:
            s.hi = seq
            s.remember(seq, stamp_ns)
            return "next", []
        if seq > s.hi:
            g = Gap(topic, sender, s.hi, seq, prev_recv_ns, recv_ns, missing=seq - s.hi - 1,
                    ranges=[[s.hi + 1, seq - 1]])
            s.open.append(g)
            self._open += 1
            s.hi = seq
            s.remember(seq, stamp_ns)
            return "hole", []
        if s.recent.get(seq) == stamp_ns:
            self.duplicates[topic] = self.duplicates.get(topic, 0) + 1
            return "duplicate", []
        for g in s.open:
            if g.fill(seq):
                self.late[topic] = self.late.get(topic, 0) + 1
                s.remember(seq, stamp_ns)
                return "late", []
        for g in s.settled:
            if any(lo <= seq <= hi for lo, hi in g.ranges):
                self.late_after_gap[topic] = self.late_after_gap.get(topic, 0) + 1
                return "late_after_gap", []
        # at or below the highest, in no open hole: the publisher started over
        final = s.open
        self._open -= len(final)
        self._streams[k] = _Sender(seq, stamp_ns, recv_ns)
        self.resets[topic] = self.resets.get(topic, 0) + 1
        return "reset", [g for g in final if g.missing > 0]

    def silent_at_end(self, end_ns: int, min_silence_ns: int, is_step) -> list[dict]:
        """The streams of the topics ``is_step(topic)`` accepts, silent for at least
        ``min_silence_ns`` before ``end_ns``.

        A hole is seen only when a later message arrives: what a sender published after its last
        message received, until the file ends (a partition the trial's end came into), leaves no
        hole. A stream of a topic that is published every step and stops that long before the end
        is stated instead, as a silence (its count is unknown: nothing after it says how many).

        Returns
        -------
        list of dict
            ``topic``, ``sender``, ``last_seq``, ``last_log_ns``, ``end_log_ns``, ``silent_s``,
            ordered by ``last_log_ns``.
        """
        out = []
        for (topic, sender), s in self._streams.items():
            if s.last_ns and end_ns - s.last_ns >= min_silence_ns and is_step(topic):
                out.append({"topic": topic, "sender": sender, "last_seq": s.hi, "last_log_ns": s.last_ns,
                            "end_log_ns": int(end_ns), "silent_s": (end_ns - s.last_ns) / 1e9})
        return sorted(out, key=lambda x: x["last_log_ns"])

    def settle(self, now_ns: int | None = None) -> list[Gap]:
        """The holes open for at least the window at ``now_ns`` (all of them if None), now final.

        Holes filled completely by late arrivals are dropped (nothing was lost); the others are
        returned, in the order they were seen.
        """
        if not self._open:
            return []
        out: list[Gap] = []
        for s in self._streams.values():
            if not s.open:
                continue
            keep = []
            for g in s.open:
                if now_ns is None or now_ns - g.first_log_ns_after >= self.window_ns or g.missing == 0:
                    if g.missing > 0:
                        out.append(g)
                        s.settled = (s.settled + [g])[-_SETTLED_KEPT:]
                else:
                    keep.append(g)
            self._open -= len(s.open) - len(keep)
            s.open = keep
        out.sort(key=lambda g: g.first_log_ns_after)
        return out
