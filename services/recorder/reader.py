"""Read recordings back: decoded messages by topic, or columns as numpy arrays.

For the identification and metrics rooms::

    from services.recorder.reader import topic_arrays
    st = topic_arrays("recordings/x.mcap", "vehicle/state")
    st["log_time"], st["header.sim_time"], st["lateral_offset_cg"]   # 1-D numpy arrays

Topics are given as a full key (``ecopilot/sim/vehicle/state``) or a suffix (``vehicle/state``,
which must match the topic of one rig only). Messages are decoded with the classes of
``schemas/`` (by the full protobuf name of the channel's schema).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message
from mcap.reader import make_reader

from services.errors import InputError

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


def _open(path: str | Path):
    p = Path(path)
    if not p.is_file():
        raise InputError(f"recording: {str(p)!r} does not exist")
    return p


def topics(path: str | Path) -> dict[str, int]:
    """Channel topic -> message count, from the file's summary."""
    with open(_open(path), "rb") as f:
        summary = make_reader(f).get_summary()
        if summary is None:
            raise InputError(f"recording: {str(path)!r} has no summary (torn? run ecopilot recover)")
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
    wanted = None if topic_list is None else [resolve_topic(path, t) for t in topic_list]
    with open(_open(path), "rb") as f:
        reader = make_reader(f)
        for schema, channel, msg in reader.iter_messages(topics=wanted, log_time_order=True):
            if schema is None or schema.encoding != "protobuf":
                continue
            cls = classes.get(schema.name)
            if cls is None:
                continue
            yield Record(channel.topic, cls.FromString(msg.data), msg.log_time, msg.publish_time)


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
    with open(_open(path), "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def attachments(path: str | Path) -> dict[str, bytes]:
    """MCAP attachments by name."""
    with open(_open(path), "rb") as f:
        return {a.name: bytes(a.data) for a in make_reader(f).iter_attachments()}
