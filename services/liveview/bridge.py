"""Core of the live view (no zenoh): bus payloads in, foxglove-sdk channels out.

Every key of the table (``schemas/README.md``) becomes a Foxglove channel named like the bus key
(the same topic names as the MCAP recordings), message encoding ``protobuf`` and as schema the
serialized FileDescriptorSet of its message type (built by the recorder room's
:func:`services.recorder.writer.file_descriptor_set`, so live view and recordings carry the same
schemas and a Foxglove layout works on both).

Threading: zenoh's callback only calls :meth:`Bridge.push` (append under a lock, O(1)); a worker
thread calls :meth:`Bridge.drain`, which decodes (validation: garbage, wrong types) and logs to the
foxglove-sdk channels. A channel with no WebSocket subscriber is not decoded at all
(``has_sinks``), so an idle live view costs only the queue.

The fixed topics of the rig are advertised at start (a layout can bind before the trial starts);
per-service topics (``health/<service>``) are advertised when first seen. Payloads that do not
decode as the key's type and keys outside the table are counted and not forwarded (Foxglove
could not decode them; the recorder keeps them on ``<key>/raw``).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from google.protobuf.message import Message

from services.bus import keys
from services.bus.typed import DecodeFailure, decode, non_finite_fields
from services.recorder.writer import file_descriptor_set

log = logging.getLogger("ecopilot.liveview")

#: Queue bound [messages]; beyond it new samples are dropped and counted (``dropped``).
DEFAULT_MAX_QUEUE = 200_000


@dataclass
class BridgeStats:
    """Counters since start [-]."""

    received: int = 0        # samples pushed by the zenoh callback
    forwarded: int = 0       # logged to a channel that had at least one WebSocket subscriber
    unwatched: int = 0       # valid key, but no client subscribed to its channel (not decoded)
    decode_errors: int = 0   # payloads that are not the key's message type
    non_finite: int = 0      # forwarded messages with NaN/inf fields (forwarded anyway)
    unknown_keys: int = 0    # keys outside the table
    dropped: int = 0         # queue full
    channels: int = 0


class Bridge:
    """Bus payloads to foxglove-sdk channels of one ``context``.

    Parameters
    ----------
    rig : rig name (key chunk).
    context : ``foxglove.Context`` the WebSocket server was started with.
    max_queue : bound of the queue between the zenoh callback and :meth:`drain` [messages].
    advertise_fixed : create the channels of every fixed topic of ``rig`` now.
    """

    def __init__(self, rig: str, context, *, max_queue: int = DEFAULT_MAX_QUEUE,
                 advertise_fixed: bool = True) -> None:
        import foxglove

        self._fox = foxglove
        self.rig = keys.check_chunk("rig", rig)
        self.context = context
        self.max_queue = int(max_queue)
        self.stats = BridgeStats()
        self._lock = threading.Lock()
        self._queue: list[tuple[str, bytes, int]] = []
        self._channels: dict[str, object] = {}
        self._types: dict[str, type[Message] | None] = {}
        self._schemas: dict[str, object] = {}
        if advertise_fixed:
            for suffix, cls in keys.TOPICS.items():
                self._channel(f"{keys.ROOT}/{rig}/{suffix}", cls)

    # ------------------------------------------------------------------ zenoh side
    def push(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Queue one sample (called on zenoh's thread; never blocks for long, never raises)."""
        with self._lock:
            self.stats.received += 1
            if len(self._queue) >= self.max_queue:
                self.stats.dropped += 1
                return
            self._queue.append((key, payload, recv_ns))

    # ------------------------------------------------------------------ worker side
    def _schema(self, cls: type[Message]):
        name = cls.DESCRIPTOR.full_name
        sch = self._schemas.get(name)
        if sch is None:
            sch = self._fox.Schema(name=name, encoding="protobuf", data=file_descriptor_set(cls))
            self._schemas[name] = sch
        return sch

    def _channel(self, key: str, cls: type[Message]):
        ch = self._channels.get(key)
        if ch is None:
            ch = self._fox.Channel(key, schema=self._schema(cls), message_encoding="protobuf",
                                   context=self.context)
            self._channels[key] = ch
            self.stats.channels = len(self._channels)
            log.info("advertised %s (%s)", key, cls.DESCRIPTOR.full_name)
        return ch

    def _type_of(self, key: str) -> type[Message] | None:
        if key not in self._types:
            self._types[key] = keys.message_type(key) if key.startswith(f"{keys.ROOT}/{self.rig}/") else None
        return self._types[key]

    def pending(self) -> int:
        with self._lock:
            return len(self._queue)

    def drain(self) -> int:
        """Forward everything queued; returns how many samples were handled."""
        with self._lock:
            batch, self._queue = self._queue, []
        st = self.stats
        for key, payload, recv_ns in batch:
            cls = self._type_of(key)
            if cls is None:
                st.unknown_keys += 1
                if st.unknown_keys <= 5 or st.unknown_keys % 1000 == 0:
                    log.warning("%s: not in the key table, not forwarded (%d so far)", key, st.unknown_keys)
                continue
            ch = self._channel(key, cls)
            if not ch.has_sinks():
                st.unwatched += 1
                continue
            try:
                msg = decode(cls, payload)
            except DecodeFailure as exc:
                st.decode_errors += 1
                if st.decode_errors <= 5 or st.decode_errors % 1000 == 0:
                    log.warning("%s: %s, not forwarded (%d so far)", key, exc, st.decode_errors)
                continue
            if non_finite_fields(msg):
                st.non_finite += 1
            ch.log(payload, log_time=recv_ns)
            st.forwarded += 1
        return len(batch)

    def topics(self) -> list[str]:
        """Keys that have a channel."""
        return sorted(self._channels)

    def close(self) -> None:
        """Close every channel (unadvertised to clients)."""
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass
