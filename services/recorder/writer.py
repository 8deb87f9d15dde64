"""MCAP recording core (no zenoh): raw payloads in, a Foxglove-readable MCAP file out.

* every key of the table (``schemas/README.md``) becomes a channel with its protobuf schema
  (the FileDescriptorSet is embedded, so Foxglove decodes it natively);
* ``log_time`` = receive time and ``publish_time`` = ``header.stamp_ns``, both Unix epoch ns;
* the sample's zenoh encoding (``application/protobuf;ecopilot.v1.<Type>``) is checked against the
  key's type: a sample of another type is kept raw (counted ``wrong_type``), never decoded as the
  key's type; a key outside the table is recorded typed when its encoding names an ecopilot type;
* payloads that do not decode as the key's type (or keys outside the table without a known type)
  are kept byte for byte on a schemaless channel ``<key>/raw``: nothing received is lost;
* per topic and sender, sequence gaps (missing ``header.seq``) are counted, and each gap is stated
  where it happened: a metadata record ``gap_<n>`` and a JSON marker message on the channel
  ``ecopilot/<rig>/recorder/gap`` (:data:`GAP_SUFFIX`; topic, sender, last seq before, first seq
  after, missing count, late count, receive times either side), so a partition is never a silent
  hole. Messages that arrive out of order (several routes between two hosts) fill their hole
  late and are not counted missing: a hole is stated once it has been open for
  ``reorder_window_ns`` of receive time (:mod:`services.recorder.gaps`), or at :meth:`close`;
  the marker's ``log_time`` is where the hole was seen;
* a stream of a step topic (:data:`services.bus.keys.STEP_TOPICS`) silent for
  :data:`TRAILING_SILENCE_NS` or more when the file is closed (a partition the trial's end came
  into: no later message shows a hole) is stated as a **silence**: metadata ``silence_<n>`` and
  a JSON message on ``ecopilot/<rig>/recorder/silence`` (:data:`SILENCE_SUFFIX`; topic, sender,
  last seq, its receive time, the end, ``silent_s``), counted ``silences`` in ``recorder``;
* session metadata are MCAP metadata records; configuration/model files are attachments;
* a file is never overwritten (created with ``O_EXCL``).

The recorder node queues raw bytes in zenoh's callbacks and calls :meth:`RecordingWriter.write_batch`
and :meth:`RecordingWriter.flush` from its main thread at least every 100 ms.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from google.protobuf import descriptor_pb2
from google.protobuf.message import Message
from mcap.writer import CompressionType, Writer

from services.bus import keys
from services.bus.typed import UNTYPED_ENCODINGS, DecodeFailure, class_of_encoding, decode, encoding_name
from services.errors import InputError

from .gaps import REORDER_WINDOW_NS, Gap, SeqTracker

PROFILE = "ecopilot"
RAW_ENCODING = "application/octet-stream"
_UNSAFE = re.compile(r"[^A-Za-z0-9-]+")
#: channel (``ecopilot/<rig>/<GAP_SUFFIX>``) of the JSON gap markers
GAP_SUFFIX = "recorder/gap"
#: channel (``ecopilot/<rig>/<SILENCE_SUFFIX>``) of the JSON silence markers
SILENCE_SUFFIX = "recorder/silence"
#: a step topic's stream silent this long [ns] at the end of a file is stated as a silence
TRAILING_SILENCE_NS = 1_000_000_000


def sanitize(field_name: str, value: object, max_len: int = 40) -> str:
    """File-name-safe part: letters, digits and '-' only (others become '-'), at most ``max_len``.

    Raises
    ------
    InputError
        If nothing usable remains (e.g. an empty participant pseudonym).
    """
    text = _UNSAFE.sub("-", str(value)).strip("-")[:max_len].strip("-")
    if not text:
        raise InputError(f"{field_name}: {value!r} gives an empty file-name part")
    return text


def trial_part(trial: int | str) -> str:
    """``t03`` for trial 3 (or ``"3"``, ``"03"``): ``t`` and at least two digits; a label that is not
    a number is kept sanitised (``tpractice``).

    Raises
    ------
    InputError
        A negative trial number, or a label with no usable character.
    """
    text = str(trial).strip()
    if text.lstrip("-").isdigit():
        n = int(text)
        if n < 0:
            raise InputError(f"trial: {trial!r} must be >= 0")
        return f"t{n:02d}"
    return "t" + sanitize("trial", text)


def recording_path(out_dir: str | Path, participant: str, condition: str, trial: int | str,
                   date: _dt.date | None = None, *, time_of_day: _dt.time | None = None,
                   part: int | None = None) -> Path:
    """THE recording name of every path (recorder node, ``ecopilot session``, ``ecopilot demo``)::

        <out_dir>/<participant>/<YYYY-MM-DD>[T<HHMMSS>]_<participant>_<condition>_t<NN>[_part<K>].mcap

    e.g. ``recordings/P07/2026-12-15_P07_shared50_t03.mcap``. One folder per participant (their
    data stay together and can be removed together); the name repeats the participant so a file
    copied out of its folder still says whose it is; date first so names sort by day; the trial as
    ``t`` + two digits so trials sort numerically. Parts are sanitised (letters, digits, '-':
    ``"shared 50%"`` -> ``shared-50``).

    Parameters
    ----------
    date : the day of the recording (default today, local time).
    time_of_day : keyword-only; adds ``THHMMSS`` to the date (several runs a day of the same
        trial, e.g. the demo).
    part : keyword-only; ``_part<K>`` for the K-th file of one trial (K >= 2; None or 1 adds
        nothing), e.g. a recorder restarted mid-trial.

    If the file exists, ``-2``, ``-3``, ... is appended before ``.mcap`` (never overwrites).

    Raises
    ------
    InputError
        A part that sanitises to nothing, a negative trial, a part number < 1.
    """
    p_name = sanitize("participant", participant)
    d = (date or _dt.date.today()).strftime("%Y-%m-%d")
    if time_of_day is not None:
        d += "T" + time_of_day.strftime("%H%M%S")
    fields = [d, p_name, sanitize("condition", condition), trial_part(trial)]
    if part is not None:
        if isinstance(part, bool) or not isinstance(part, int) or part < 1:
            raise InputError(f"part: {part!r} must be an integer >= 1")
        if part > 1:
            fields.append(f"part{part}")
    stem = "_".join(fields)
    out = Path(out_dir) / p_name
    path = out / f"{stem}.mcap"
    n = 1
    while path.exists():
        n += 1
        path = out / f"{stem}-{n}.mcap"
    return path


def file_descriptor_set(msg_type: type[Message]) -> bytes:
    """Serialized FileDescriptorSet of ``msg_type``'s file and all its dependencies."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = fds.file.add()
        fd.CopyToProto(proto)

    add(msg_type.DESCRIPTOR.file)
    return fds.SerializeToString()


@dataclass
class TopicStats:
    messages: int = 0
    raw: int = 0          # kept on <key>/raw (includes wrong_type)
    wrong_type: int = 0   # the sample's encoding named another type than the key's
    gaps: int = 0         # never received (final when the hole is stated)
    late: int = 0         # received out of order, filled a hole
    duplicates: int = 0   # received again (same seq and stamp), not written twice
    resets: int = 0
    bytes: int = 0
    first_log_ns: int = 0
    last_log_ns: int = 0


@dataclass
class RecordingStats:
    """What a recording received, per key (keys are the bus keys, not the ``/raw`` channels)."""

    topics: dict[str, TopicStats] = field(default_factory=dict)

    @property
    def messages(self) -> int:
        return sum(t.messages for t in self.topics.values())

    @property
    def raw(self) -> int:
        return sum(t.raw for t in self.topics.values())

    @property
    def gaps(self) -> int:
        return sum(t.gaps for t in self.topics.values())

    @property
    def wrong_type(self) -> int:
        return sum(t.wrong_type for t in self.topics.values())

    def received(self) -> dict[str, int]:
        """Samples written per bus key (typed and raw): what the recorder confirms to a replay."""
        return {k: t.messages + t.raw for k, t in self.topics.items()}

    def as_dict(self) -> dict:
        return {"messages": self.messages, "raw": self.raw, "wrong_type": self.wrong_type, "gaps": self.gaps,
                "topics": {k: vars(v) for k, v in sorted(self.topics.items())}}


class RecordingWriter:
    """Write bus payloads to a new MCAP file.

    Parameters
    ----------
    path : file to create; an existing file raises InputError (never overwritten).
    compression : "zstd" (default), "lz4" or "none".
    chunk_size : chunk size in bytes before a chunk is closed on its own; :meth:`flush` closes the
        chunk in progress anyway.
    metadata : session metadata, written as an MCAP metadata record named ``session``
        (values converted to ``str``).
    reorder_window_ns : receive time [ns] a sequence hole waits for late (out-of-order) arrivals
        before it is stated as a gap (:data:`services.recorder.gaps.REORDER_WINDOW_NS`).
    """

    def __init__(self, path: str | Path, *, compression: str = "zstd", chunk_size: int = 1 << 20,
                 metadata: dict[str, object] | None = None, reorder_window_ns: int = REORDER_WINDOW_NS) -> None:
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise InputError(f"compression: {compression!r} is not one of zstd, lz4, none")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise InputError(f"recording: {str(self.path)!r} exists; recordings are never overwritten") from None
        self._file: IO[bytes] = os.fdopen(fd, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp[compression])
        self._writer.start(profile=PROFILE, library="ecopilot-recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._types: dict[str, type[Message] | None] = {}
        self._encodings: dict[str, str] = {}
        self._seqs = SeqTracker(reorder_window_ns)
        self._latest_recv_ns = 0
        self.gap_markers: list[dict] = []
        self.silences: list[dict] = []
        self.stats = RecordingStats()
        self.closed = False
        if metadata:
            self.add_metadata("session", metadata)

    # ------------------------------------------------------------------ channels
    def _schema_id(self, msg_type: type[Message]) -> int:
        name = msg_type.DESCRIPTOR.full_name
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding="protobuf", data=file_descriptor_set(msg_type))
            self._schemas[name] = sid
        return sid

    def _channel(self, topic: str, msg_type: type[Message] | None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if msg_type is None:
                cid = self._writer.register_channel(topic=topic, message_encoding=RAW_ENCODING, schema_id=0)
            else:
                cid = self._writer.register_channel(topic=topic, message_encoding="protobuf",
                                                    schema_id=self._schema_id(msg_type))
            self._channels[topic] = cid
        return cid

    def _type_of(self, key: str) -> type[Message] | None:
        if key not in self._types:
            self._types[key] = keys.message_type(key)
        return self._types[key]

    def _check_encoding(self, key: str, encoding: str, msg_type: type[Message] | None,
                        st: TopicStats) -> tuple[type[Message] | None, bool]:
        """(type to decode with, wrong type?) for a sample of ``encoding`` on ``key``."""
        ok = self._encodings.get(key)
        if ok is None and msg_type is not None:
            ok = self._encodings[key] = encoding_name(msg_type)
        if encoding == ok or encoding in UNTYPED_ENCODINGS:
            return msg_type, False
        named = class_of_encoding(encoding)
        if msg_type is None and named is not None:   # a key outside the table, typed by its encoding
            self._types[key] = named
            self._encodings[key] = encoding
            return named, False
        st.wrong_type += 1
        return None, True

    # ------------------------------------------------------------------ data
    def write(self, key: str, payload: bytes, recv_ns: int, encoding: str | None = None) -> bool:
        """Record one payload received on ``key`` at ``recv_ns`` (Unix ns).

        ``encoding`` is the sample's zenoh encoding as a string (None: not known, decode as the
        key's type). A sample whose encoding names another type goes to ``<key>/raw``.

        Returns True if it went to the typed channel (or was a duplicate of a sample written
        there already: counted, not written again), False if to ``<key>/raw``.
        """
        st = self.stats.topics.get(key)
        if st is None:
            st = self.stats.topics[key] = TopicStats(first_log_ns=recv_ns)
        prev_log_ns = st.last_log_ns
        st.last_log_ns = recv_ns
        if recv_ns > self._latest_recv_ns:
            self._latest_recv_ns = recv_ns
        st.bytes += len(payload)
        msg_type = self._type_of(key)
        if encoding is not None:
            msg_type, _wrong = self._check_encoding(key, encoding, msg_type, st)
        msg = None
        if msg_type is not None:
            try:
                msg = decode(msg_type, payload)
            except DecodeFailure:
                msg = None
        if msg is None:
            st.raw += 1
            self._writer.add_message(self._channel(keys.raw_channel(key), None), log_time=recv_ns,
                                     data=payload, publish_time=recv_ns, sequence=st.raw & 0xFFFFFFFF)
            return False
        h = msg.header
        if h.seq:   # 0: not sequenced
            kind, final = self._seqs.observe(key, h.sender, h.seq, recv_ns, prev_log_ns, h.stamp_ns)
            if kind == "duplicate":   # the same sample again (delivered on two routes): kept once
                st.duplicates += 1
                return True
            if kind in ("late", "late_after_gap"):
                st.late += 1
            elif kind == "reset":
                st.resets += 1
                for g in final:
                    self._gap_marker(g)
        st.messages += 1
        self._writer.add_message(self._channel(key, msg_type), log_time=recv_ns, data=payload,
                                 publish_time=h.stamp_ns or recv_ns, sequence=h.seq & 0xFFFFFFFF)
        return True

    def continue_from(self, last: dict[tuple[str, str], tuple[int, int, int]]) -> None:
        """Continue the sequence accounting of a previous part of the same trial: ``last`` maps
        (key, sender) to (seq, stamp_ns, log_ns) of its last message, so each stream's first
        message here is stated as a gap (marker, ``silent_s`` from the previous part's last one)
        if anything was lost in between (:mod:`services.recorder.parts`)."""
        for (key, sender), (seq, stamp_ns, log_ns) in last.items():
            self._seqs.seed(key, sender, seq, stamp_ns)
            st = self.stats.topics.get(key)
            if st is None:
                st = self.stats.topics[key] = TopicStats(first_log_ns=0)
            st.last_log_ns = max(st.last_log_ns, log_ns)

    def skip(self, key: str, msg: Message, recv_ns: int) -> None:
        """A message received on ``key`` but deliberately not kept (the recorder's repeated
        START_TRIAL): its sequence number counts as received, so it makes no gap."""
        h = msg.header
        if h.seq:
            self._seqs.observe(key, h.sender, h.seq, recv_ns, recv_ns, h.stamp_ns)

    def _gap_marker(self, gap: Gap) -> None:
        """State a final gap: count it, a metadata record ``gap_<n>`` and a marker message."""
        key, recv_ns, prev_log_ns = gap.topic, gap.first_log_ns_after, gap.last_log_ns_before
        self.stats.topics[key].gaps += gap.missing
        marker = gap.marker()
        self.gap_markers.append(marker)
        self.add_metadata(f"gap_{len(self.gap_markers)}", marker)
        cid = self._json_channel(f"{keys.ROOT}/{keys.split(key)[0]}/{GAP_SUFFIX}", "ecopilot.RecordingGap")
        self._writer.add_message(cid, log_time=recv_ns, publish_time=prev_log_ns or recv_ns,
                                 data=json.dumps(marker).encode(), sequence=len(self.gap_markers))

    def _json_channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._writer.register_schema(name=schema, encoding="jsonschema",
                                               data=json.dumps({"type": "object"}).encode())
            cid = self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                        schema_id=sid)
        return cid

    def state_silences(self) -> int:
        """State every step topic's stream silent for :data:`TRAILING_SILENCE_NS` at the latest
        receive time written (as at the end of the file); returns how many (called by :meth:`close`)."""
        def is_step(key: str) -> bool:
            try:
                return keys.split(key)[1] in keys.STEP_TOPICS
            except InputError:
                return False

        found = self._seqs.silent_at_end(self._latest_recv_ns, TRAILING_SILENCE_NS, is_step)
        for sil in found:
            self.silences.append(sil)
            self.add_metadata(f"silence_{len(self.silences)}", sil)
            cid = self._json_channel(f"{keys.ROOT}/{keys.split(sil['topic'])[0]}/{SILENCE_SUFFIX}",
                                     "ecopilot.RecordingSilence")
            self._writer.add_message(cid, log_time=sil["end_log_ns"], publish_time=sil["last_log_ns"],
                                     data=json.dumps(sil).encode(), sequence=len(self.silences))
        return len(found)

    def write_batch(self, batch: Iterable[tuple]) -> int:
        """Record ``(key, payload, recv_ns[, encoding])`` tuples in order; returns how many."""
        n = 0
        for item in batch:
            self.write(*item)
            n += 1
        return n

    def add_metadata(self, name: str, data: dict[str, object]) -> None:
        """An MCAP metadata record (string values)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       create_ns: int = 0) -> None:
        """An MCAP attachment (configuration file, model file)."""
        now = time.time_ns()
        self._writer.add_attachment(create_time=create_ns, log_time=now, name=name, media_type=media_type,
                                    data=bytes(data))

    def attach_file(self, path: str | Path) -> str:
        """Attach a file by path; returns its SHA-256 (hex)."""
        p = Path(path)
        if not p.is_file():
            raise InputError(f"attachment: {str(p)!r} does not exist")
        data = p.read_bytes()
        media = {".toml": "application/toml", ".json": "application/json", ".json5": "application/json5",
                 ".csv": "text/csv", ".txt": "text/plain"}.get(p.suffix.lower(), "application/octet-stream")
        self.add_attachment(p.name, data, media, create_ns=int(p.stat().st_mtime * 1e9))
        return hashlib.sha256(data).hexdigest()

    def settle_gaps(self, *, everything: bool = False) -> int:
        """State the holes open for the reorder window at the latest receive time written
        (``everything``: every open hole, as at the end of the file); returns how many."""
        gaps = self._seqs.settle(None if everything else self._latest_recv_ns)
        for g in gaps:
            self._gap_marker(g)
        return len(gaps)

    @property
    def open_holes(self) -> int:
        """Sequence holes still waiting for late arrivals (not yet counted in ``stats.gaps``)."""
        return self._seqs.open_holes

    def flush(self) -> None:
        """State the gaps whose window passed, close the chunk in progress and push it to the OS (no fsync)."""
        self.settle_gaps()
        self._writer.flush()

    def close(self, extra_metadata: dict[str, object] | None = None) -> RecordingStats:
        """Write the recorder statistics as metadata ``recorder``, the summary and footer; close."""
        if self.closed:
            return self.stats
        self.settle_gaps(everything=True)
        self.state_silences()
        meta = {"stats": json.dumps(self.stats.as_dict()), "messages": self.stats.messages,
                "raw": self.stats.raw, "wrong_type": self.stats.wrong_type, "gaps": self.stats.gaps,
                "gap_markers": len(self.gap_markers), "silences": len(self.silences),
                "finished_ns": time.time_ns()}
        meta.update(extra_metadata or {})
        self.add_metadata("recorder", meta)
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self.closed = True
        return self.stats
