"""A minimal Foxglove WebSocket protocol client on a plain socket (RFC 6455, client side).

For tests and headless checks of the live view, with no dependency beyond the standard library::

    python -m services.liveview.wsclient ws://127.0.0.1:8765 --topic vehicle/state --count 5

It performs the opening handshake (checking ``Sec-WebSocket-Accept`` and the chosen subprotocol),
reads text frames as JSON (``serverInfo``, ``advertise``, ...) and binary frames as the server
messages of the protocol (opcode 1 = message data: ``u8 opcode, u32 subscription id, u64 log time
ns`` little endian, then the payload), answers pings, sends masked text frames (``subscribe``).
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import os
import socket
import struct
import sys
import time
from dataclasses import dataclass
from urllib.parse import urlparse

#: Subprotocols offered, preferred first. foxglove-sdk 0.30 accepts only ``foxglove.sdk.v1``;
#: ``foxglove.websocket.v1`` is the name of the older ws-protocol servers.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
OP_CONT, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
#: Binary server opcode of message data.
MESSAGE_DATA = 0x01


class WSError(ConnectionError):
    """Handshake refused, protocol violation or connection closed."""


@dataclass(frozen=True)
class MessageData:
    subscription_id: int
    log_time: int  # ns
    payload: bytes


class FoxgloveWSClient:
    """Connect to ``url`` (``ws://host:port``) and speak the Foxglove protocol."""

    def __init__(self, url: str, *, timeout: float = 10.0, subprotocols=SUBPROTOCOLS) -> None:
        u = urlparse(url)
        if u.scheme != "ws" or not u.hostname or not u.port:
            raise WSError(f"url: {url!r} is not ws://<host>:<port>")
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout)
        self._buf = b""
        self.subprotocol = self._handshake(u.hostname, u.port, u.path or "/", list(subprotocols), timeout)
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self._next_sub = 1

    # ------------------------------------------------------------------ raw socket
    def _read_exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self._buf)))
            if not chunk:
                raise WSError("connection closed by the server")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _handshake(self, host: str, port: int, path: str, protos: list[str], timeout: float) -> str:
        key = base64.b64encode(os.urandom(16)).decode()
        req = (f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: {', '.join(protos)}\r\n\r\n")
        self.sock.sendall(req.encode())
        deadline = time.monotonic() + timeout
        while b"\r\n\r\n" not in self._buf:
            if time.monotonic() > deadline:
                raise WSError("no handshake response")
            chunk = self.sock.recv(4096)
            if not chunk:
                raise WSError(f"handshake refused: {self._buf.decode(errors='replace').strip()!r}")
            self._buf += chunk
        head, self._buf = self._buf.split(b"\r\n\r\n", 1)
        lines = head.decode(errors="replace").split("\r\n")
        if not lines[0].startswith("HTTP/1.1 101"):
            raise WSError(f"handshake refused: {lines[0]!r} {self._buf.decode(errors='replace')!r}")
        hdr = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
        accept = base64.b64encode(hashlib.sha1(key.encode() + _GUID).digest()).decode()
        if hdr.get("sec-websocket-accept") != accept:
            raise WSError("handshake: wrong Sec-WebSocket-Accept")
        proto = hdr.get("sec-websocket-protocol", "")
        if proto not in protos:
            raise WSError(f"handshake: server chose subprotocol {proto!r}, offered {protos}")
        return proto

    def _send_frame(self, opcode: int, data: bytes) -> None:
        n = len(data)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack("!Q", n)
        mask = os.urandom(4)
        masked = bytes(b ^ mask[i & 3] for i, b in enumerate(data))
        self.sock.sendall(head + mask + masked)

    def _recv_frame(self) -> tuple[bool, int, bytes]:
        b0, b1 = self._read_exact(2)
        fin, opcode = bool(b0 & 0x80), b0 & 0x0F
        if b1 & 0x80:
            raise WSError("server frames must not be masked")
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack("!H", self._read_exact(2))
        elif n == 127:
            (n,) = struct.unpack("!Q", self._read_exact(8))
        return fin, opcode, self._read_exact(n)

    def recv(self, timeout: float | None = None) -> tuple[int, bytes]:
        """Next complete data message ``(OP_TEXT | OP_BINARY, data)``; answers pings.

        Raises ``socket.timeout`` (``TimeoutError``) if nothing complete arrives within ``timeout``.
        """
        self.sock.settimeout(timeout)
        parts: list[bytes] = []
        first_op = None
        while True:
            fin, op, data = self._recv_frame()
            if op == OP_PING:
                self._send_frame(OP_PONG, data)
                continue
            if op == OP_PONG:
                continue
            if op == OP_CLOSE:
                code = struct.unpack("!H", data[:2])[0] if len(data) >= 2 else None
                raise WSError(f"closed by the server (code {code}) {data[2:].decode(errors='replace')}")
            if op != OP_CONT:
                first_op = op
            parts.append(data)
            if fin:
                if first_op is None:
                    raise WSError("continuation frame without a first frame")
                return first_op, b"".join(parts)

    # ------------------------------------------------------------------ Foxglove protocol
    def send_json(self, obj: dict) -> None:
        self._send_frame(OP_TEXT, json.dumps(obj).encode())

    def subscribe(self, channel_id: int) -> int:
        """Subscribe to an advertised channel; returns the subscription id."""
        sid = self._next_sub
        self._next_sub += 1
        self.send_json({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": int(channel_id)}]})
        return sid

    def next_event(self, timeout: float | None = None):
        """Next server message: a dict for JSON ops (``advertise`` updates :attr:`channels`,
        ``serverInfo`` sets :attr:`server_info`), a :class:`MessageData`, or ``(opcode, bytes)``
        for other binary messages."""
        op, data = self.recv(timeout)
        if op == OP_TEXT:
            msg = json.loads(data)
            kind = msg.get("op")
            if kind == "serverInfo":
                self.server_info = msg
            elif kind == "advertise":
                for ch in msg.get("channels", []):
                    self.channels[int(ch["id"])] = ch
            elif kind == "unadvertise":
                for cid in msg.get("channelIds", []):
                    self.channels.pop(int(cid), None)
            return msg
        if len(data) >= 13 and data[0] == MESSAGE_DATA:
            sid, log_time = struct.unpack_from("<IQ", data, 1)
            return MessageData(sid, log_time, data[13:])
        return (data[0] if data else -1, data[1:])

    def channel_by_topic(self, topic: str) -> dict | None:
        return next((c for c in self.channels.values() if c["topic"] == topic), None)

    def close(self) -> None:
        try:
            self._send_frame(OP_CLOSE, struct.pack("!H", 1000))
        except OSError:
            pass
        self.sock.close()

    def __enter__(self) -> "FoxgloveWSClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.liveview.wsclient", description=__doc__.splitlines()[0])
    p.add_argument("url", help="ws://host:port of the live view")
    p.add_argument("--topic", action="append", default=[], help="topic (or suffix) to subscribe (repeatable)")
    p.add_argument("--count", type=int, default=5, help="messages to print before leaving")
    p.add_argument("--timeout", type=float, default=10.0, help="give up after this many seconds [s]")
    args = p.parse_args(argv)
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    try:
        cli = FoxgloveWSClient(args.url, timeout=args.timeout)
    except (OSError, WSError) as exc:
        print(f"wsclient: error: {exc}", file=sys.stderr)
        return 2
    decoders: dict[int, tuple[str, object]] = {}
    subscribed: set[int] = set()
    shown = 0
    deadline = time.monotonic() + args.timeout
    with cli:
        while shown < args.count and time.monotonic() < deadline:
            try:
                ev = cli.next_event(timeout=max(0.01, deadline - time.monotonic()))
            except (TimeoutError, socket.timeout):
                break
            if isinstance(ev, dict) and ev.get("op") == "advertise":
                for ch in ev["channels"]:
                    print(f"channel {ch['id']} {ch['topic']} {ch['encoding']} {ch.get('schemaName')}")
                    if ch["id"] in subscribed or not any(ch["topic"].endswith(t) for t in args.topic):
                        continue
                    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
                    pool = descriptor_pool.DescriptorPool()
                    for f in fds.file:
                        pool.Add(f)
                    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))
                    decoders[cli.subscribe(ch["id"])] = (ch["topic"], cls)
                    subscribed.add(ch["id"])
            elif isinstance(ev, MessageData) and ev.subscription_id in decoders:
                topic, cls = decoders[ev.subscription_id]
                msg = cls.FromString(ev.payload)
                text = str(msg).replace("\n", " ")
                print(f"{ev.log_time} {topic} {text}")
                shown += 1
    return 0 if shown >= args.count else 1


if __name__ == "__main__":
    sys.exit(main())
