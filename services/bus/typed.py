"""Typed publish/subscribe on the ecopilot schemas.

* Every sample carries the zenoh encoding ``application/protobuf;ecopilot.v1.<Type>``
  (:func:`encoding_name`), so any client decodes it by its encoding alone (:func:`class_of_encoding`)
  and a subscriber tells a message of another type from the one it expects, even when both have
  the same field layout (``DriverInput`` decodes as an ``AssistCommand`` without an error).
* :class:`TypedPublisher` fills the header (``seq`` +1 per put, ``stamp_ns`` = ``time.time_ns()``,
  ``sender``, ``sim_time``), encodes and puts with its type's encoding and congestion control
  BLOCK by default (zenoh's default DROP loses samples silently; BLOCK is right for control and
  recorded data). :class:`RawPublisher` puts bytes of no known type (``application/octet-stream``).
* :class:`TypedSubscriber` decodes in zenoh's callback thread and hands the message to a callback
  or a queue. A sample whose encoding names another type is counted as ``wrong_type`` and not
  decoded; a sample without a type (``zenoh/bytes``, ``application/octet-stream``: a foreign
  publisher) is decoded strictly and counted as ``untyped``. Undecodable payloads, wrong message
  types (no header, unknown fields) and non-finite fields are counted and logged (rate limited),
  never raised; sequence gaps per sender are counted.
* :func:`non_finite_fields` lists the NaN/inf float fields of any message.
"""

from __future__ import annotations

import logging
import math
import operator
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError, Message
from google.protobuf.unknown_fields import UnknownFieldSet

from services.errors import InputError

M = TypeVar("M", bound=Message)
log = logging.getLogger("ecopilot.bus")

_FLOATS = (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT)


def non_finite_fields(msg: Message, prefix: str = "") -> list[str]:
    """Dotted names of the float/double fields of ``msg`` (nested, repeated, maps) that are NaN or inf.

    Repeated fields are named ``name[i]``, map entries ``name[key]`` (the key's repr). An empty
    list means every float field is finite.
    """
    bad: list[str] = []
    for fd, value in msg.ListFields():
        name = prefix + fd.name
        if fd.type in _FLOATS:
            if fd.is_repeated:
                bad.extend(f"{name}[{i}]" for i, v in enumerate(value) if not math.isfinite(v))
            elif not math.isfinite(value):
                bad.append(name)
        elif fd.type == FieldDescriptor.TYPE_MESSAGE:
            if fd.message_type.GetOptions().map_entry:   # a map: iterating it gives its keys
                vt = fd.message_type.fields_by_name["value"].type
                for k, v in value.items():
                    if vt in _FLOATS and not math.isfinite(v):
                        bad.append(f"{name}[{k!r}]")
                    elif vt == FieldDescriptor.TYPE_MESSAGE:
                        bad.extend(non_finite_fields(v, f"{name}[{k!r}]."))
            elif fd.is_repeated:
                for i, sub in enumerate(value):
                    bad.extend(non_finite_fields(sub, f"{name}[{i}]."))
            else:
                bad.extend(non_finite_fields(value, name + "."))
    return bad


def _finite_checker(desc) -> Callable[[Message], bool] | None:
    """A fast ``all float fields finite?`` test for messages of ``desc`` (None: use the slow path).

    It sums the float fields (nested messages recursively, repeated floats included): a NaN or
    an infinity makes the sum non-finite. A sum can also overflow with finite terms, so a
    non-finite sum only means "maybe": :func:`non_finite_fields` then gives the exact answer.
    """
    scalars, repeats, subs = [], [], []
    for fd in desc.fields:
        if fd.type in _FLOATS:
            (repeats if fd.is_repeated else scalars).append(fd.name)
        elif fd.type == FieldDescriptor.TYPE_MESSAGE:
            if fd.is_repeated:
                return None
            sub = _finite_checker(fd.message_type)
            if sub is None:
                return None
            subs.append((operator.attrgetter(fd.name), sub))
    get = operator.attrgetter(*scalars) if len(scalars) > 1 else None
    one = scalars[0] if len(scalars) == 1 else None
    isfinite = math.isfinite

    def check(msg: Message) -> bool:
        if get is not None:
            total = sum(get(msg))
        elif one is not None:
            total = getattr(msg, one)
        else:
            total = 0.0
        for name in repeats:
            total += sum(getattr(msg, name))
        if not isfinite(total):
            return False
        for attr, sub in subs:
            if not sub(attr(msg)):
                return False
        return True

    return check


_CHECKERS: dict[Any, Callable[[Message], bool] | None] = {}


def all_finite(msg: Message) -> bool:
    """True when every float/double field of ``msg`` is finite (fast path of :func:`non_finite_fields`)."""
    desc = msg.DESCRIPTOR
    try:
        check = _CHECKERS[desc]
    except KeyError:
        check = _CHECKERS[desc] = _finite_checker(desc)
    if check is not None and check(msg):
        return True
    return not non_finite_fields(msg)


#: Prefix of every ecopilot sample's zenoh encoding; the schema part is the protobuf full name.
PROTOBUF_ENCODING = "application/protobuf"
#: Encodings that say nothing about the type: decoded strictly as the key's type (foreign publishers).
UNTYPED_ENCODINGS = frozenset({"zenoh/bytes", "application/octet-stream", PROTOBUF_ENCODING})
RAW_ENCODING = "application/octet-stream"


def encoding_name(msg_type: type[Message]) -> str:
    """``application/protobuf;ecopilot.v1.<Type>``: the zenoh encoding of ``msg_type``'s samples."""
    return f"{PROTOBUF_ENCODING};{msg_type.DESCRIPTOR.full_name}"


_ENCODINGS: dict[type, Any] = {}


def encoding_of(msg_type: type[Message]):
    """The ``zenoh.Encoding`` of ``msg_type`` (cached)."""
    try:
        return _ENCODINGS[msg_type]
    except KeyError:
        import zenoh

        e = _ENCODINGS[msg_type] = zenoh.Encoding(encoding_name(msg_type))
        return e


def type_name_of_encoding(encoding: object) -> str | None:
    """Protobuf full name named by an encoding (``zenoh.Encoding`` or its string), or None if the
    encoding names no protobuf type (``zenoh/bytes``, ``application/octet-stream``, ``text/plain``)."""
    text = str(encoding)
    head, sep, schema = text.partition(";")
    if head != PROTOBUF_ENCODING or not sep or not schema:
        return None
    return schema


_CLASSES: dict[str, type[Message]] | None = None


def class_of_encoding(encoding: object) -> type[Message] | None:
    """The ecopilot protobuf class an encoding names (any message of ``schemas/*.proto``), or None."""
    global _CLASSES
    name = type_name_of_encoding(encoding)
    if name is None:
        return None
    if _CLASSES is None:
        import importlib
        import pkgutil

        import schemas

        classes: dict[str, type[Message]] = {}
        for mod in pkgutil.iter_modules(schemas.__path__):
            if mod.name.endswith("_pb2"):
                m = importlib.import_module(f"schemas.{mod.name}")
                for cls_name in m.DESCRIPTOR.message_types_by_name:
                    cls = getattr(m, cls_name)
                    classes[cls.DESCRIPTOR.full_name] = cls
        _CLASSES = classes
    return _CLASSES.get(name)


class DecodeFailure(ValueError):
    """A payload that is not a valid message of the expected type (reason in the message)."""


def decode(msg_type: type[M], payload: bytes, *, strict: bool = True) -> M:
    """Decode ``payload`` as ``msg_type``.

    With ``strict`` (default), a message without a ``header`` or with fields unknown to
    ``msg_type`` is rejected as a wrong type: protobuf alone would accept most wrong types.

    Raises
    ------
    DecodeFailure
    """
    try:
        msg = msg_type.FromString(payload)
    except DecodeError as exc:
        raise DecodeFailure(f"not a {msg_type.DESCRIPTOR.name}: {exc}") from None
    if strict:
        if _has_header(msg_type) and not msg.HasField("header"):
            raise DecodeFailure(f"not a {msg_type.DESCRIPTOR.name}: no header")
        if len(UnknownFieldSet(msg)):
            raise DecodeFailure(f"not a {msg_type.DESCRIPTOR.name}: unknown fields (wrong type?)")
    return msg


_HEADER: dict[type, bool] = {}


def _has_header(msg_type: type) -> bool:
    try:
        return _HEADER[msg_type]
    except KeyError:
        h = _HEADER[msg_type] = "header" in msg_type.DESCRIPTOR.fields_by_name
        return h


class _RateLimitedLog:
    """Log the first few events of a kind, then one in ``every``."""

    def __init__(self, first: int = 5, every: int = 1000) -> None:
        self.first, self.every = first, every

    def __call__(self, count: int, text: str, *args: Any) -> None:
        if count <= self.first or count % self.every == 0:
            log.warning(text + " (%d so far)", *args, count)


@dataclass
class SubscriberStats:
    """Counters of a subscriber (all since creation)."""

    received: int = 0
    delivered: int = 0
    decode_errors: int = 0      # not delivered for its payload (includes wrong_type)
    wrong_type: int = 0         # encoding named another type: not decoded
    untyped: int = 0            # no type in the encoding (foreign publisher): decoded strictly
    non_finite: int = 0
    sequence_gaps: int = 0
    sequence_resets: int = 0
    last_error: str = ""
    last_seq: dict[str, int] = field(default_factory=dict)


def count_gap(last_seq: dict[str, int], sender: str, seq: int) -> tuple[int, bool]:
    """Update ``last_seq[sender]`` with ``seq``; return (missing samples, reset?).

    A seq not above the last one is a reset (restarted publisher), not a gap.
    """
    prev = last_seq.get(sender)
    last_seq[sender] = seq
    if prev is None:
        return 0, False
    if seq <= prev:
        return 0, True
    return seq - prev - 1, False


class TypedPublisher(Generic[M]):
    """Publisher of one message type on one key.

    Parameters
    ----------
    session : zenoh.Session
    key : concrete key expression (build it with ``services.bus.keys``).
    msg_type : the protobuf class carried on ``key``.
    sender : name written in ``header.sender``.
    block : congestion control BLOCK (default) or DROP.
    priority : a ``zenoh.Priority``; None keeps the default (DATA).
    express : send without batching.
    """

    def __init__(self, session, key: str, msg_type: type[M], *, sender: str, block: bool = True,
                 priority=None, express: bool = False) -> None:
        import zenoh

        if not isinstance(sender, str) or not sender:
            raise InputError(f"sender: {sender!r} must be a non-empty service name")
        self.key, self.msg_type, self.sender = key, msg_type, sender
        kwargs: dict[str, Any] = {
            "congestion_control": zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            "express": express,
            "encoding": encoding_of(msg_type),
        }
        if priority is not None:
            kwargs["priority"] = priority
        self.publisher = session.declare_publisher(key, **kwargs)
        self._put = self.publisher.put
        self.seq = 0
        self._lock = threading.Lock()

    def put(self, msg: M, *, sim_time: float | None = None, keep_header: bool = False) -> int:
        """Fill the header and publish ``msg``; return the sequence number used.

        ``sim_time`` [s] sets ``header.sim_time``; ``keep_header`` publishes the header as given
        (replay).
        """
        if type(msg) is not self.msg_type and not isinstance(msg, self.msg_type):
            raise InputError(f"msg: {type(msg).__name__} on {self.key}, expected {self.msg_type.__name__}")
        with self._lock:
            h = msg.header
            if not keep_header:
                self.seq += 1
                seq = h.seq = self.seq
                h.stamp_ns = time.time_ns()
                if h.sender != self.sender:
                    h.sender = self.sender
                if sim_time is not None:
                    h.sim_time = sim_time
            else:
                seq = h.seq
            self._put(msg.SerializeToString())
        return seq

    def put_bytes(self, payload: bytes) -> None:
        """Publish bytes as ``msg_type`` (with its encoding): replay of recorded payloads,
        fault-injection tests."""
        self.publisher.put(bytes(payload))

    @property
    def matching(self) -> bool:
        """True when at least one subscriber matches (``matching_status.matching``)."""
        return bool(self.publisher.matching_status.matching)

    def undeclare(self) -> None:
        self.publisher.undeclare()


class RawPublisher:
    """Publisher of bytes of no known type on one key (encoding ``application/octet-stream``):
    replay of payloads recorded raw. Same options as :class:`TypedPublisher`."""

    def __init__(self, session, key: str, *, block: bool = True, priority=None, express: bool = False) -> None:
        import zenoh

        self.key = key
        kwargs: dict[str, Any] = {
            "congestion_control": zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            "express": express, "encoding": zenoh.Encoding(RAW_ENCODING)}
        if priority is not None:
            kwargs["priority"] = priority
        self.publisher = session.declare_publisher(key, **kwargs)

    def put_bytes(self, payload: bytes) -> None:
        self.publisher.put(bytes(payload))

    @property
    def matching(self) -> bool:
        return bool(self.publisher.matching_status.matching)

    def undeclare(self) -> None:
        self.publisher.undeclare()


class TypedSubscriber(Generic[M]):
    """Subscriber that decodes ``msg_type`` samples.

    Parameters
    ----------
    session : zenoh.Session
    key : key expression (may contain wildcards if all matches carry ``msg_type``).
    msg_type : protobuf class expected.
    callback : ``callback(msg, key, recv_ns)`` run on zenoh's thread (keep it short); if None,
        messages are queued and read with :meth:`recv`.
    drop_non_finite : do not deliver messages with NaN/inf float fields (counted either way; logged only when dropped).
    strict : reject wrong types (no header, unknown fields), see :func:`decode`. Samples whose
        encoding names another type are rejected either way (``stats.wrong_type``).
    maxsize : queue size when ``callback`` is None (0 = unbounded).
    """

    def __init__(self, session, key: str, msg_type: type[M],
                 callback: Callable[[M, str, int], None] | None = None, *,
                 drop_non_finite: bool = True, strict: bool = True, maxsize: int = 0) -> None:
        self.key, self.msg_type = key, msg_type
        self.stats = SubscriberStats()
        self._callback = callback
        self._queue: queue.Queue[tuple[M, str, int]] | None = None if callback else queue.Queue(maxsize)
        self._drop_non_finite, self._strict = drop_non_finite, strict
        self._warn = _RateLimitedLog()
        # a concrete key (no wildcard) is the key of every sample: no per-sample str()
        self._fixed_key = key if ("*" not in key and "$" not in key) else None
        self._header = _has_header(msg_type)
        self._encoding = encoding_of(msg_type)
        self._encoding_name = encoding_name(msg_type)
        self._gap_keys: dict[tuple[str, str], str] = {}
        self._closing = False
        self.subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        recv_ns = time.time_ns()
        st = self.stats
        st.received += 1
        key = self._fixed_key or str(sample.key_expr)
        enc = sample.encoding
        if enc != self._encoding:
            text = str(enc)
            if text not in UNTYPED_ENCODINGS:
                st.wrong_type += 1
                st.decode_errors += 1
                st.last_error = f"{key}: encoding {text}, expected {self._encoding_name}"
                self._warn(st.wrong_type, "%s: dropped a sample of encoding %s (expected %s)", key, text,
                           self._encoding_name)
                return
            st.untyped += 1
        try:
            msg = decode(self.msg_type, sample.payload.to_bytes(), strict=self._strict)
        except DecodeFailure as exc:
            st.decode_errors += 1
            st.last_error = f"{key}: {exc}"
            self._warn(st.decode_errors, "%s: dropped payload: %s", key, exc)
            return
        if not all_finite(msg):
            bad = non_finite_fields(msg)
            st.non_finite += 1
            st.last_error = f"{key}: non-finite {', '.join(bad)}"
            if self._drop_non_finite:   # a subscriber that takes them (undefined ratios) is not warned
                self._warn(st.non_finite, "%s: non-finite fields %s", key, ", ".join(bad))
                return
        if self._header:
            h = msg.header
            sender = h.sender
            try:
                gkey = self._gap_keys[(key, sender)]
            except KeyError:
                gkey = self._gap_keys[(key, sender)] = f"{key}|{sender}"
            gap, reset = count_gap(st.last_seq, gkey, h.seq)
            if gap:
                st.sequence_gaps += gap
            if reset:
                st.sequence_resets += 1
        st.delivered += 1
        if self._callback is not None:
            try:
                self._callback(msg, key, recv_ns)
            except Exception:  # a callback bug must not kill zenoh's thread silently
                if self._closing:   # a sample in flight at shutdown, answered on a closing session
                    log.debug("%s: callback of a sample in flight at undeclare failed", key, exc_info=True)
                else:
                    log.exception("%s: subscriber callback failed", key)
        else:
            assert self._queue is not None
            try:
                self._queue.put_nowait((msg, key, recv_ns))
            except queue.Full:
                st.last_error = f"{key}: queue full, dropped"

    def recv(self, timeout: float | None = None) -> M:
        """Next message (queue mode). Raises ``queue.Empty`` after ``timeout`` seconds."""
        if self._queue is None:
            raise InputError("recv: this subscriber was created with a callback")
        return self._queue.get(timeout=timeout)[0]

    def recv_with_key(self, timeout: float | None = None) -> tuple[M, str, int]:
        """Next ``(msg, key, recv_ns)`` (queue mode)."""
        if self._queue is None:
            raise InputError("recv: this subscriber was created with a callback")
        return self._queue.get(timeout=timeout)

    def undeclare(self) -> None:
        self._closing = True
        self.subscriber.undeclare()


def make_header_fields(msg: Message, *, seq: int, sender: str, sim_time: float = 0.0,
                       stamp_ns: int | None = None) -> Message:
    """Fill ``msg.header`` by hand (for code that does not use :class:`TypedPublisher`)."""
    h = msg.header
    h.seq, h.sender, h.sim_time = seq, sender, float(sim_time)
    h.stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
    return msg
