"""Typed publish/subscribe on the ecopilot schemas.

* :class:`TypedPublisher` fills the header (``seq`` +1 per put, ``stamp_ns`` = ``time.time_ns()``,
  ``sender``, ``sim_time``), encodes and puts with congestion control BLOCK by default (zenoh's
  default DROP loses samples silently; BLOCK is right for control and recorded data).
* :class:`TypedSubscriber` decodes in zenoh's callback thread and hands the message to a callback
  or a queue. Undecodable payloads, wrong message types (no header, unknown fields) and
  non-finite fields are counted and logged (rate limited), never raised; sequence gaps per
  sender are counted.
* :func:`non_finite_fields` lists the NaN/inf float fields of any message.
"""

from __future__ import annotations

import logging
import math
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
    """Dotted names of the float/double fields of ``msg`` (nested, repeated) that are NaN or inf.

    Repeated fields are named ``name[i]``. An empty list means every float field is finite.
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
            if fd.is_repeated:
                for i, sub in enumerate(value):
                    bad.extend(non_finite_fields(sub, f"{name}[{i}]."))
            else:
                bad.extend(non_finite_fields(value, name + "."))
    return bad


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
        if "header" in msg_type.DESCRIPTOR.fields_by_name and not msg.HasField("header"):
            raise DecodeFailure(f"not a {msg_type.DESCRIPTOR.name}: no header")
        if len(UnknownFieldSet(msg)):
            raise DecodeFailure(f"not a {msg_type.DESCRIPTOR.name}: unknown fields (wrong type?)")
    return msg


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
    decode_errors: int = 0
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
        }
        if priority is not None:
            kwargs["priority"] = priority
        self.publisher = session.declare_publisher(key, **kwargs)
        self.seq = 0
        self._lock = threading.Lock()

    def put(self, msg: M, *, sim_time: float | None = None, keep_header: bool = False) -> int:
        """Fill the header and publish ``msg``; return the sequence number used.

        ``sim_time`` [s] sets ``header.sim_time``; ``keep_header`` publishes the header as given
        (replay).
        """
        if not isinstance(msg, self.msg_type):
            raise InputError(f"msg: {type(msg).__name__} on {self.key}, expected {self.msg_type.__name__}")
        with self._lock:
            if not keep_header:
                self.seq += 1
                h = msg.header
                h.seq = self.seq
                h.stamp_ns = time.time_ns()
                h.sender = self.sender
                if sim_time is not None:
                    h.sim_time = float(sim_time)
            seq = msg.header.seq
            self.publisher.put(msg.SerializeToString())
        return seq

    def put_bytes(self, payload: bytes) -> None:
        """Publish raw bytes (replay of recorded payloads, fault-injection tests)."""
        self.publisher.put(bytes(payload))

    @property
    def matching(self) -> bool:
        """True when at least one subscriber matches (``matching_status.matching``)."""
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
    drop_non_finite : do not deliver messages with NaN/inf float fields (counted either way).
    strict : reject wrong types (no header, unknown fields), see :func:`decode`.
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
        self.subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        recv_ns = time.time_ns()
        st = self.stats
        st.received += 1
        key = str(sample.key_expr)
        try:
            msg = decode(self.msg_type, sample.payload.to_bytes(), strict=self._strict)
        except DecodeFailure as exc:
            st.decode_errors += 1
            st.last_error = f"{key}: {exc}"
            self._warn(st.decode_errors, "%s: dropped payload: %s", key, exc)
            return
        bad = non_finite_fields(msg)
        if bad:
            st.non_finite += 1
            st.last_error = f"{key}: non-finite {', '.join(bad)}"
            self._warn(st.non_finite, "%s: non-finite fields %s", key, ", ".join(bad))
            if self._drop_non_finite:
                return
        if "header" in self.msg_type.DESCRIPTOR.fields_by_name:
            h = msg.header
            gap, reset = count_gap(st.last_seq, f"{key}|{h.sender}", h.seq)
            st.sequence_gaps += gap
            st.sequence_resets += reset
        st.delivered += 1
        if self._callback is not None:
            try:
                self._callback(msg, key, recv_ns)
            except Exception:  # a callback bug must not kill zenoh's thread silently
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
        self.subscriber.undeclare()


def make_header_fields(msg: Message, *, seq: int, sender: str, sim_time: float = 0.0,
                       stamp_ns: int | None = None) -> Message:
    """Fill ``msg.header`` by hand (for code that does not use :class:`TypedPublisher`)."""
    h = msg.header
    h.seq, h.sender, h.sim_time = seq, sender, float(sim_time)
    h.stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
    return msg
