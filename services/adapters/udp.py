"""UDP simulator adapter: versioned datagrams of little-endian float64 channels.

The format follows the style of SCANeR studio's RT_GATEWAY export channels (a
flat array of doubles per datagram) with a small header so that a receiver can
reject what it does not understand.

Datagram layout, format version 1 (all little-endian)::

    offset  size  type      field
    0       4     char[4]   magic  b"ECPL"
    4       2     uint16    version (1)
    6       2     uint16    direction: 0 = simulator -> adapter, 1 = adapter -> simulator
    8       8     uint64    sequence number (per sender, +1 per datagram, starts at 1)
    16      4     uint32    channel count N
    20      4     uint32    reserved (0)
    24      8*N   float64   channel values, in the order of the channel map

The channel map (``deploy/udp_channels.toml``) lists, for each direction, the
channels in datagram order; each channel maps one float64 to one contract field
with ``si = scale * raw + offset`` (so a simulator in degrees or right-positive
converts at the boundary). Malformed datagrams - too short, too long, bad
magic, wrong version or direction, a channel count other than the map's, a
non-finite value, an older sequence number - are counted by reason, logged
(at most once a second per reason) and ignored. A sequence number back at 1 (or
far below the last) is a restarted simulator: counted in ``UdpCodec.restarts``
and accepted (the supervisor records the restart and ramps the torque in).

Fields a ``sim_to_adapter`` channel may map to: ``t``, ``driver_torque``,
``angle``, ``rate``, ``curvature``, ``s``, ``curvature_ahead`` (with a
``distance`` key [m]), ``vehicle.<VehicleState field>``, ``ignore``.
Fields an ``adapter_to_sim`` channel may map to: ``torque`` (after the safety
supervisor), ``t`` (adapter time), ``mode`` (0 active, 1 cut), ``seq``.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from ..errors import InputError
from ..tomlio import read_toml
from .contract import VEHICLE_FIELDS, InputFrame, OutputFrame
from .safety import REORDER_WINDOW

log = logging.getLogger(__name__)

MAGIC = b"ECPL"
VERSION = 1
SIM_TO_ADAPTER = 0
ADAPTER_TO_SIM = 1
HEADER = struct.Struct("<4sHHQII")
#: Header size in bytes (24).
HEADER_SIZE = HEADER.size
#: Largest channel count accepted (a datagram stays below 64 KiB).
MAX_CHANNELS = 4096

IN_FIELDS = ("t", "driver_torque", "angle", "rate", "curvature", "s", "curvature_ahead", "ignore")
OUT_FIELDS = ("torque", "t", "mode", "seq")
#: Reasons a datagram is rejected (keys of :attr:`UdpCodec.rejected`).
REJECT_REASONS = ("short", "long", "magic", "version", "direction", "count", "non_finite", "reordered")


def encode(seq: int, values: "list[float] | tuple[float, ...]", direction: int = SIM_TO_ADAPTER) -> bytes:
    """Build one datagram (header + little-endian float64 values)."""
    n = len(values)
    return HEADER.pack(MAGIC, VERSION, direction, seq, n, 0) + struct.pack(f"<{n}d", *values)


@dataclass(frozen=True)
class Channel:
    """One float64 channel: ``si = scale * raw + offset``.

    Attributes
    ----------
    name : str
        Channel name at the simulator (free text, documentation).
    field : str
        Contract field (see module docstring).
    scale, offset : float
        Linear conversion to SI, left-positive.
    distance : float
        Preview distance [m] for ``curvature_ahead`` channels (else 0).
    """

    name: str
    field: str
    scale: float = 1.0
    offset: float = 0.0
    distance: float = 0.0


@dataclass(frozen=True)
class ChannelMap:
    """Both directions of the channel mapping (loaded from TOML)."""

    inputs: tuple[Channel, ...]
    outputs: tuple[Channel, ...]
    version: int = VERSION

    @property
    def has_vehicle(self) -> bool:
        """True when the simulator sends vehicle-state channels."""
        return any(c.field.startswith("vehicle.") for c in self.inputs)

    @property
    def has_road(self) -> bool:
        """True when the simulator sends the road curvature."""
        return any(c.field == "curvature" for c in self.inputs)

    @classmethod
    def from_toml(cls, path: str | Path) -> "ChannelMap":
        """Load a channel map file; errors name the file, the channel and the value."""
        p = Path(path)
        data = read_toml(p, "channel map")
        return cls.from_mapping(data, where=str(p))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "channel map") -> "ChannelMap":
        """Build from a parsed TOML document (see ``deploy/udp_channels.toml``)."""
        version = data.get("format_version", VERSION)
        if version != VERSION:
            raise InputError(f"{where}: format_version = {version!r}, this adapter speaks {VERSION}")
        unknown = sorted(set(data) - {"format_version", "sim_to_adapter", "adapter_to_sim"})
        if unknown:
            raise InputError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}")
        ins = cls._channels(data, "sim_to_adapter", where, inputs=True)
        outs = cls._channels(data, "adapter_to_sim", where, inputs=False)
        if not any(c.field == "t" for c in ins):
            raise InputError(f"{where}: [sim_to_adapter] needs a channel with field = 't' (simulator time)")
        if not any(c.field == "torque" for c in outs):
            raise InputError(f"{where}: [adapter_to_sim] needs a channel with field = 'torque'")
        return cls(ins, outs, version)

    @staticmethod
    def _channels(data: Mapping[str, Any], table: str, where: str, inputs: bool) -> tuple[Channel, ...]:
        sec = data.get(table)
        if not isinstance(sec, Mapping) or not isinstance(sec.get("channels"), list):
            raise InputError(f"{where}: [{table}] must have a 'channels' array")
        out: list[Channel] = []
        seen: set[str] = set()
        for i, ch in enumerate(sec["channels"]):
            at = f"{where}: {table}.channels[{i}]"
            if not isinstance(ch, Mapping):
                raise InputError(f"{at} must be a table, got {ch!r}")
            bad = sorted(set(ch) - {"name", "field", "scale", "offset", "distance", "unit"})
            if bad:
                raise InputError(f"{at}: unknown key(s) {', '.join(map(repr, bad))}")
            fld = ch.get("field")
            ok = (fld in IN_FIELDS or (isinstance(fld, str) and fld.startswith("vehicle.")
                                        and fld[8:] in VEHICLE_FIELDS)) if inputs else fld in OUT_FIELDS
            if not ok:
                allowed = IN_FIELDS + tuple(f"vehicle.{v}" for v in VEHICLE_FIELDS) if inputs else OUT_FIELDS
                raise InputError(f"{at}: field = {fld!r} unknown; allowed: {', '.join(allowed)}")
            vals = {}
            for k, default in (("scale", 1.0), ("offset", 0.0), ("distance", 0.0)):
                v = ch.get(k, default)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise InputError(f"{at}: {k} = {v!r} is not a finite number")
                vals[k] = float(v)
            if vals["scale"] == 0.0:
                raise InputError(f"{at}: scale = 0 is not invertible")
            if fld == "curvature_ahead" and vals["distance"] <= 0.0:
                raise InputError(f"{at}: curvature_ahead needs distance > 0, got {vals['distance']!r}")
            key = f"{fld}@{vals['distance']}" if fld == "curvature_ahead" else fld
            if fld != "ignore" and key in seen:
                raise InputError(f"{at}: field {fld!r} mapped twice")
            seen.add(key)
            out.append(Channel(str(ch.get("name", fld)), fld, **vals))
        if not out:
            raise InputError(f"{where}: [{table}] has no channels")
        if len(out) > MAX_CHANNELS:
            raise InputError(f"{where}: [{table}] has {len(out)} channels, at most {MAX_CHANNELS}")
        return tuple(out)


class UdpCodec:
    """Decode simulator datagrams into :class:`InputFrame` and encode outputs (no sockets).

    Attributes
    ----------
    rejected : dict
        Count of rejected datagrams per reason (:data:`REJECT_REASONS`).
    accepted : int
        Count of decoded datagrams.
    restarts : int
        Count of simulator restarts detected: a sequence number back at 1, or more than
        :data:`~services.adapters.safety.REORDER_WINDOW` below the last one, re-synchronises
        the stream (a datagram just a few behind is a reordered one and is rejected).
    last_restart : tuple or None
        ``(new sequence, last sequence before it)`` of the latest restart.
    """

    def __init__(self, cmap: ChannelMap) -> None:
        self.map = cmap
        self.rejected = {r: 0 for r in REJECT_REASONS}
        self.accepted = 0
        self.restarts = 0
        self.last_restart: tuple[int, int] | None = None
        self._last_seq = 0
        self._out_seq = 0
        self._last_log: dict[str, float] = {}
        n_in = len(cmap.inputs)
        self._in_struct = struct.Struct(f"<{n_in}d")
        self._in_len = HEADER_SIZE + 8 * n_in
        ahead = sorted((c.distance, i) for i, c in enumerate(cmap.inputs) if c.field == "curvature_ahead")
        self._ahead = ahead

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -math.inf) >= 1.0:
            self._last_log[reason] = now
            log.warning("udp datagram ignored (%s): %s [%d so far]", reason, detail, self.rejected[reason])

    def decode(self, data: bytes) -> InputFrame | None:
        """Return the frame of a valid datagram, or None (counted, logged) for a malformed one."""
        n = len(data)
        if n < HEADER_SIZE:
            self._reject("short", f"{n} bytes < header {HEADER_SIZE}")
            return None
        magic, version, direction, seq, count, _ = HEADER.unpack_from(data)
        if magic != MAGIC:
            self._reject("magic", f"magic {magic!r} != {MAGIC!r}")
            return None
        if version != self.map.version:
            self._reject("version", f"version {version} != {self.map.version}")
            return None
        if direction != SIM_TO_ADAPTER:
            self._reject("direction", f"direction {direction} != {SIM_TO_ADAPTER}")
            return None
        if count != len(self.map.inputs):
            self._reject("count", f"channel count {count} != {len(self.map.inputs)} in the map")
            return None
        if n < self._in_len:
            self._reject("short", f"{n} bytes < {self._in_len} for {count} channels")
            return None
        if n > self._in_len:
            self._reject("long", f"{n} bytes > {self._in_len} for {count} channels")
            return None
        raw = self._in_struct.unpack_from(data, HEADER_SIZE)
        vals = []
        for c, r in zip(self.map.inputs, raw):
            v = c.scale * r + c.offset
            if not math.isfinite(v):
                self._reject("non_finite", f"channel {c.name!r} = {r!r}")
                return None
            vals.append(v)
        if seq <= self._last_seq:
            if not (seq < self._last_seq and (seq <= 1 or self._last_seq - seq > REORDER_WINDOW)):
                self._reject("reordered", f"sequence {seq} <= last {self._last_seq}")
                return None
            # back at 1 (or far below): a restarted simulator, not a reordered datagram; resync
            self.restarts += 1
            self.last_restart = (int(seq), int(self._last_seq))
            log.warning("udp simulator restarted: sequence %d after %d, re-synchronised [%d restarts]",
                        seq, self._last_seq, self.restarts)
        self._last_seq = seq
        self.accepted += 1
        f = InputFrame(t=0.0, seq=int(seq))
        for c, v in zip(self.map.inputs, vals):
            fld = c.field
            if fld in ("ignore", "curvature_ahead"):
                continue
            if fld.startswith("vehicle."):
                f.vehicle[fld[8:]] = v
            else:
                setattr(f, fld, v)
        if self._ahead:
            f.preview_distances = tuple(d for d, _ in self._ahead)
            f.curvatures_ahead = tuple(vals[i] for _, i in self._ahead)
        return f

    def encode_output(self, out: OutputFrame) -> bytes:
        """Datagram (direction 1) carrying the adapter's output channels."""
        self._out_seq += 1
        vals = []
        for c in self.map.outputs:
            si = {"torque": out.torque, "t": out.t, "mode": 0.0 if out.mode == "active" else 1.0,
                  "seq": float(out.seq)}[c.field]
            vals.append((si - c.offset) / c.scale)
        return encode(self._out_seq, vals, ADAPTER_TO_SIM)


def parse_endpoint(text: str, field: str) -> tuple[str, int]:
    """``"host:port"`` -> (host, port); raises InputError naming ``field``."""
    host, sep, port = str(text).rpartition(":")
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not sep or not host or not 0 <= p <= 65535:
        raise InputError(f"{field} must be 'host:port', got {text!r}")
    return host, p


#: A sequence this far below the highest seen (or back to 1) is a sender restart (UdpSource accounting).
RESTART_GAP = 1000


class UdpSource:
    """A simulator reached over UDP; implements :class:`~services.adapters.contract.Source`.

    Parameters
    ----------
    cmap : ChannelMap
        Channel mapping.
    listen : str
        ``"host:port"`` the adapter binds (port 0: any free port, see :attr:`address`).
    send_to : str or None
        ``"host:port"`` of the simulator; None: reply to the sender of the last valid datagram.
    max_queue : int
        Frames kept for the caller when it falls behind; older ones are dropped (counted).

    Every datagram received is either returned by :meth:`read` (in arrival order, one per
    call) or counted in :attr:`dropped`; datagrams the simulator sent that never arrived
    (kernel buffer overflow, network) are counted from the sequence numbers.
    """

    name = "udp"

    def __init__(self, cmap: ChannelMap, listen: str = "127.0.0.1:0", send_to: str | None = None,
                 max_queue: int = 1000) -> None:
        if max_queue < 1:
            raise InputError(f"udp max_queue must be >= 1, got {max_queue!r}")
        self.codec = UdpCodec(cmap)
        self.has_vehicle = cmap.has_vehicle
        self.has_road = cmap.has_road
        self._listen = parse_endpoint(listen, "udp.listen")
        self._send_to = parse_endpoint(send_to, "udp.send_to") if send_to else None
        self._peer: tuple[str, int] | None = self._send_to
        self._sock: socket.socket | None = None
        self.sent = 0
        self.max_queue = int(max_queue)
        self._queue: deque[InputFrame] = deque()
        self.datagrams = 0      # every datagram received from the socket
        self.returned = 0       # frames handed to the caller by read()
        self.invalid = 0        # decoded but failing InputFrame.check()
        self.overflow = 0       # queued frames discarded: the caller fell max_queue behind, or close()
        self._epoch_max = 0     # highest sequence seen since the last sender restart
        self._epoch_count = 0   # datagrams with a readable header seen since then
        self._lost_before = 0   # lost in earlier epochs
        self.sender_restarts = 0

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        if self._sock is None:
            raise InputError("udp source is not open")
        return self._sock.getsockname()[:2]

    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            s.bind(self._listen)
        except OSError as exc:
            s.close()
            raise InputError(f"udp.listen {self._listen[0]}:{self._listen[1]} cannot be bound: {exc}") from None
        s.setblocking(False)
        self._sock = s

    @property
    def lost(self) -> int:
        """Datagrams the simulator numbered but that never arrived (sequence gaps) [-]."""
        return self._lost_before + max(0, self._epoch_max - self._epoch_count)

    @property
    def dropped(self) -> int:
        """Datagrams never returned by :meth:`read`: rejected by the codec (by reason in
        ``codec.rejected``), invalid frames, queue overflow, and lost in transit [-]."""
        return sum(self.codec.rejected.values()) + self.invalid + self.overflow + self.lost

    def drop_counts(self) -> dict[str, int]:
        """The parts of :attr:`dropped`."""
        return {"rejected": sum(self.codec.rejected.values()), "invalid": self.invalid,
                "overflow": self.overflow, "lost": self.lost}

    @property
    def pending(self) -> int:
        """Frames received and not yet returned."""
        return len(self._queue)

    def _count_seq(self, data: bytes) -> None:
        """Sequence accounting on every datagram (malformed ones included: they used a sequence
        number at the sender). A sequence far below the highest seen (or 1) is a sender
        restart: a new epoch starts."""
        if len(data) >= HEADER_SIZE and data[:4] == MAGIC:
            seq = HEADER.unpack_from(data)[3]
            if seq < self._epoch_max and (seq == 1 or self._epoch_max - seq > RESTART_GAP):
                self._lost_before += max(0, self._epoch_max - self._epoch_count)
                self._epoch_max = self._epoch_count = 0
                self.sender_restarts += 1
            if seq > self._epoch_max:
                self._epoch_max = seq
        self._epoch_count += 1   # an unreadable datagram still used a number at the sender

    def _drain(self) -> None:
        """Receive every datagram waiting in the socket into the queue (decoded, checked)."""
        sock, q = self._sock, self._queue
        while True:
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:   # e.g. ICMP port unreachable after a send to a gone simulator
                log.debug("udp receive: %s", exc)
                return
            self.datagrams += 1
            self._count_seq(data)
            f = self.codec.decode(data)
            if f is None:
                continue
            try:
                f.check()
            except InputError as exc:
                self.invalid += 1
                log.warning("udp frame ignored: %s", exc)
                continue
            if self._send_to is None:
                self._peer = addr
            q.append(f)
            if len(q) > self.max_queue:
                q.popleft()
                self.overflow += 1

    def read(self, timeout: float) -> InputFrame | None:
        """The oldest frame not yet returned (None if none arrives within ``timeout`` s).

        Drains the socket into a queue first, so every datagram is returned once, in order,
        or counted in :attr:`dropped`.
        """
        assert self._sock is not None, "open() first"
        self._drain()
        if self._queue:
            self.returned += 1
            return self._queue.popleft()
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            select.select([self._sock], [], [], left)
            self._drain()
            if self._queue:
                self.returned += 1
                return self._queue.popleft()

    def write(self, out: OutputFrame) -> None:
        """Send the bounded torque to the simulator (dropped until a peer is known)."""
        if self._sock is None or self._peer is None:
            return
        try:
            self._sock.sendto(self.codec.encode_output(out), self._peer)
            self.sent += 1
        except OSError as exc:  # the simulator is gone: keep going, the watchdog on its side acts
            log.warning("udp send to %s failed: %s", self._peer, exc)

    def close(self) -> None:
        """Send a final zero torque to the simulator and close the socket (idempotent)."""
        if self._sock is None:
            return
        try:
            self.write(OutputFrame(torque=0.0, t=time.monotonic(), mode="estop"))
        finally:
            self._drain()            # what arrived but will never be returned is counted as dropped
            self.overflow += len(self._queue)
            self._queue.clear()
            self._sock.close()
            self._sock = None
