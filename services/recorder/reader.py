"""Read recordings back: decoded messages by topic, or columns as numpy arrays.

For the identification and metrics rooms::

    from services.recorder.reader import topic_arrays
    st = topic_arrays("recordings/x.mcap", "vehicle/state")
    st["log_time"], st["header.sim_time"], st["lateral_offset_cg"]   # 1-D numpy arrays

Topics are given as a full key (``ecopilot/sim/vehicle/state``) or a suffix (``vehicle/state``,
which must match the topic of one rig only). Messages are decoded with the classes of
``schemas/`` (by the full protobuf name of the channel's schema).

Every function here opens its file through :func:`check_recording`, the one place that tells a
finished recording from a torn or still-recording one (no footer, no summary, a chunk that does
not decompress) and from something that is not MCAP at all (empty, bad magic). It raises
:class:`TornRecordingError` (the message names ``ecopilot recover``) or
:class:`NotRecordingError`, both :class:`services.errors.InputError`, so every command that reads
through this module (identify, metrics, replay, rec) prints one line instead of a traceback.
"""

from __future__ import annotations

import importlib
import pkgutil
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader

from services.errors import InputError

MAGIC = b"\x89MCAP0\r\n"
#: What mcap's readers raise on a damaged file (a truncated record surfaces as struct.error,
#: a bad compressed chunk as the decompressor's error, a bad CRC as McapError).
try:   # a zeroed zstd frame raises zstandard's own error, not one of the above
    from zstandard import ZstdError as _ZstdError
except ImportError:  # pragma: no cover - zstandard is a dependency of mcap's zstd support
    _ZstdError = McapError
_READ_ERRORS = (McapError, struct.error, EOFError, ValueError, KeyError, RuntimeError, OSError, _ZstdError)


class RecordingError(InputError):
    """A recording that cannot be read as a finished MCAP file (the message says why)."""


class NotRecordingError(RecordingError):
    """Not an MCAP file at all: empty, or bad magic bytes."""


class TornRecordingError(RecordingError):
    """An MCAP file without its footer/summary (recorder killed, disk full, or still recording),
    or with a damaged chunk: ``ecopilot recover`` rewrites what is readable into a new file."""


def _torn(p: Path, why: str) -> TornRecordingError:
    return TornRecordingError(
        f"recording: {str(p)!r} {why}; if it is still being recorded wait for the recorder to finish, "
        f"otherwise repair a copy with `ecopilot recover {p} {p.with_name(p.stem + '-recovered.mcap')}`")


def check_recording(path: str | Path) -> Path:
    """The path of a finished MCAP recording, or a one-line :class:`RecordingError`.

    Checks, cheapest first: the file exists and is not empty, starts with the MCAP magic, ends
    with it (a torn or in-progress file does not: the footer is written last), and its summary
    section (schemas, channels, statistics, chunk index) reads back.

    Raises
    ------
    InputError
        The file does not exist (or is a directory).
    NotRecordingError
        Empty, or not MCAP (bad magic).
    TornRecordingError
        No footer or an unreadable summary; the message names ``ecopilot recover``.
    """
    p = Path(path)
    if p.is_dir():
        raise NotRecordingError(f"recording: {str(p)!r} is a directory, not an MCAP recording (give one "
                                f".mcap file; `ecopilot study index DIR` reads a folder)")
    if not p.is_file():
        raise InputError(f"recording: {str(p)!r} does not exist")
    size = p.stat().st_size
    if size == 0:
        raise NotRecordingError(f"recording: {str(p)!r} is empty (0 bytes), not an MCAP recording")
    with open(p, "rb") as f:
        head = f.read(8)
        if head != MAGIC:
            raise NotRecordingError(f"recording: {str(p)!r} is not an MCAP file (starts with {head[:8]!r}, "
                                    f"not the MCAP magic)")
        f.seek(max(0, size - 8))
        tail = f.read(8)
        if size < 2 * len(MAGIC) + 8 or tail != MAGIC:
            raise _torn(p, f"is torn or still being recorded (ends without the MCAP footer, {size} bytes)")
        f.seek(0)
        try:
            summary = make_reader(f).get_summary()
        except _READ_ERRORS as exc:
            raise _torn(p, f"has an unreadable summary ({type(exc).__name__})") from None
        if summary is None:
            raise _torn(p, "has no summary section (written by a streaming writer or cut short)")
    return p


def _damaged(p: Path, exc: BaseException) -> TornRecordingError:
    return _torn(p, f"is damaged inside ({type(exc).__name__}: {str(exc)[:80]})")

_NUMERIC = {FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT, FieldDescriptor.TYPE_INT64,
            FieldDescriptor.TYPE_UINT64, FieldDescriptor.TYPE_INT32, FieldDescriptor.TYPE_UINT32,
            FieldDescriptor.TYPE_SINT32, FieldDescriptor.TYPE_SINT64, FieldDescriptor.TYPE_FIXED32,
            FieldDescriptor.TYPE_FIXED64, FieldDescriptor.TYPE_BOOL, FieldDescriptor.TYPE_ENUM}
_CLASSES: dict[str, type[Message]] = {}


def message_classes() -> dict[str, type[Message]]:
    """Full protobuf name (``ecopilot.v1.VehicleState``) -> class, for every module in ``schemas``."""
    if not _CLASSES:
        import schemas

        for mod in pkgutil.iter_modules(schemas.__path__):
            if mod.name.endswith("_pb2"):
                m = importlib.import_module(f"schemas.{mod.name}")
                for name in m.DESCRIPTOR.message_types_by_name:
                    cls = getattr(m, name)
                    _CLASSES[cls.DESCRIPTOR.full_name] = cls
    return _CLASSES


@dataclass(frozen=True)
class Record:
    """One decoded message of a recording."""

    topic: str
    message: Message
    log_time: int      # receive time, Unix ns
    publish_time: int  # source stamp, Unix ns


def _open(path: str | Path) -> Path:
    return check_recording(path)


def topics(path: str | Path) -> dict[str, int]:
    """Channel topic -> message count, from the file's summary."""
    with open(_open(path), "rb") as f:
        summary = make_reader(f).get_summary()
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}


def resolve_topic(path: str | Path, topic: str) -> str:
    """Full channel topic for a key or a ``<suffix>`` such as ``vehicle/state``."""
    names = topics(path)
    if topic in names:
        return topic
    matches = [t for t in names if t.endswith("/" + topic) and t.count("/") == topic.count("/") + 2]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise InputError(f"topic: {topic!r} not in {str(path)!r} (has {', '.join(sorted(names)) or 'none'})")
    raise InputError(f"topic: {topic!r} matches several rigs in {str(path)!r}: {', '.join(sorted(matches))}")


def iter_messages(path: str | Path, topic_list: list[str] | None = None) -> Iterator[Record]:
    """Decoded messages in log-time order (raw and unknown channels are skipped)."""
    classes = message_classes()
    p = _open(path)
    wanted = None if topic_list is None else [resolve_topic(p, t) for t in topic_list]
    with open(p, "rb") as f:
        for schema, channel, msg in iter_raw(p, f, wanted):
            if schema is None or schema.encoding != "protobuf":
                continue
            cls = classes.get(schema.name)
            if cls is None:
                continue
            try:
                decoded = cls.FromString(msg.data)
            except DecodeError as exc:
                raise _damaged(p, exc) from None
            yield Record(channel.topic, decoded, msg.log_time, msg.publish_time)


def iter_raw(p: Path, f, topic_list: list[str] | None = None, start_ns: int | None = None,
             end_ns: int | None = None):
    """``(schema, channel, message)`` of mcap's reader in log-time order, read errors of a damaged
    file raised as :class:`TornRecordingError`. ``p`` is the checked path, ``f`` its open file;
    ``start_ns`` inclusive, ``end_ns`` exclusive (log time, Unix ns)."""
    bounds = {k: v for k, v in (("starting_at", start_ns), ("ending_before", end_ns)) if v is not None}
    it = make_reader(f, validate_crcs=True).iter_messages(topics=topic_list, log_time_order=True, **bounds)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except _READ_ERRORS as exc:
            raise _damaged(p, exc) from None
        yield item


def _columns(cls: type[Message], prefix: str = "") -> list[tuple[str, list[str]]]:
    cols: list[tuple[str, list[str]]] = []
    for fd in cls.DESCRIPTOR.fields:
        if fd.is_repeated:
            continue
        if fd.type == FieldDescriptor.TYPE_MESSAGE:
            subcls = message_classes()[fd.message_type.full_name]
            cols.extend((prefix + fd.name + "." + n, [fd.name, *path]) for n, path in _columns(subcls))
        elif fd.type in _NUMERIC:
            cols.append((prefix + fd.name, [fd.name]))
    return cols


def topic_arrays(path: str | Path, topic: str, fields: list[str] | None = None) -> dict[str, np.ndarray]:
    """Columns of one topic as 1-D arrays of equal length, in log-time order.

    Always has ``log_time`` and ``publish_time`` (int64, Unix ns); then every numeric scalar field
    (nested ones dotted: ``header.sim_time``, ``indicators.t_co``), as float64 (uint64 fields as
    uint64, bool as bool), or only ``fields`` if given.

    Raises
    ------
    InputError
        For an unknown topic or field name.
    """
    key = resolve_topic(path, topic)
    log_t: list[int] = []
    pub_t: list[int] = []
    rows: list[Message] = []
    for rec in iter_messages(path, [key]):
        log_t.append(rec.log_time)
        pub_t.append(rec.publish_time)
        rows.append(rec.message)
    out: dict[str, np.ndarray] = {"log_time": np.asarray(log_t, dtype=np.int64),
                                  "publish_time": np.asarray(pub_t, dtype=np.int64)}
    if not rows:
        return out
    cls = type(rows[0])
    cols = _columns(cls)
    names = [c[0] for c in cols]
    if fields is not None:
        unknown = [f for f in fields if f not in names]
        if unknown:
            raise InputError(f"fields: {unknown!r} not in {cls.DESCRIPTOR.name} (has {', '.join(names)})")
        cols = [c for c in cols if c[0] in fields]
    for name, fpath in cols:
        values = []
        for m in rows:
            v = m
            for part in fpath:
                v = getattr(v, part)
            values.append(v)
        fd = cls.DESCRIPTOR
        for part in fpath[:-1]:
            fd = fd.fields_by_name[part].message_type
        ftype = fd.fields_by_name[fpath[-1]].type
        dtype = (np.uint64 if ftype in (FieldDescriptor.TYPE_UINT64, FieldDescriptor.TYPE_FIXED64)
                 else bool if ftype == FieldDescriptor.TYPE_BOOL else np.float64)
        out[name] = np.asarray(values, dtype=dtype)
    return out


def metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """MCAP metadata records by name (``session``, ``recorder``, ...)."""
    p = _open(path)
    with open(p, "rb") as f:
        try:
            return {m.name: dict(m.metadata) for m in make_reader(f, validate_crcs=True).iter_metadata()}
        except _READ_ERRORS as exc:
            raise _damaged(p, exc) from None


def attachments(path: str | Path) -> dict[str, bytes]:
    """MCAP attachments by name."""
    p = _open(path)
    with open(p, "rb") as f:
        try:
            return {a.name: bytes(a.data) for a in make_reader(f, validate_crcs=True).iter_attachments()}
        except _READ_ERRORS as exc:
            raise _damaged(p, exc) from None


def command_name(value: int) -> str:
    """A SessionControl command's name; an unknown value (a bad or newer publisher) is
    ``UNKNOWN_<n>``, never an exception: the recorder records what it gets and does not die of
    it (a garbage command 99 killed it, its file torn), the tools report it."""
    from schemas import session_pb2

    try:
        return session_pb2.SessionControl.Command.Name(value)
    except ValueError:
        return f"UNKNOWN_{int(value)}"
