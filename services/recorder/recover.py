"""Repair a torn MCAP file (recorder killed mid-file).

The seeking reader cannot open a file without its footer; :class:`mcap.stream_reader.StreamReader`
reads it record by record up to the tear. Everything before the tear (schemas, channels,
messages of every complete chunk, metadata, attachments) is rewritten into a new, valid file;
the chunk in progress when the writer died is lost (at most one flush period with the recorder's
100 ms flushes).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from services.errors import InputError


@dataclass
class RecoverReport:
    """What :func:`recover` kept."""

    messages: int = 0
    channels: int = 0
    schemas: int = 0
    metadata: int = 0
    attachments: int = 0
    complete: bool = False          # the input had its footer (was not torn)
    error: str = ""                 # why reading stopped, if torn
    first_log_ns: int = 0
    last_log_ns: int = 0

    def as_dict(self) -> dict:
        return dict(vars(self))


def recover(src: str | Path, dst: str | Path, *, compression: str = "zstd") -> RecoverReport:
    """Read ``src`` up to its tear and write everything readable to the new file ``dst``.

    Raises
    ------
    InputError
        If ``src`` is missing or not an MCAP file, or ``dst`` exists (never overwritten).
    """
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise InputError(f"IN: {str(src)!r} does not exist")
    with open(src, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise InputError(f"IN: {str(src)!r} is not an MCAP file (bad magic)")
    if dst.exists():
        raise InputError(f"OUT: {str(dst)!r} exists; recover never overwrites")
    if src.resolve() == dst.resolve():
        raise InputError(f"OUT: {str(dst)!r} is the input file")
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    rep = RecoverReport()
    schema_map: dict[int, int] = {0: 0}
    channel_map: dict[int, int] = {}
    pending: list[Message] = []
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(dst, "xb") as out, open(src, "rb") as inp:
        w = Writer(out, compression=comp)
        started = False
        try:
            for rec in StreamReader(inp, validate_crcs=True, record_size_limit=1 << 31).records:
                if not started:
                    # keep the profile of the original header if it is the first record
                    from mcap.records import Header

                    if isinstance(rec, Header):
                        w.start(profile=rec.profile, library=rec.library or "ecopilot-recover")
                        started = True
                        continue
                    w.start(profile="", library="ecopilot-recover")
                    started = True
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                        rep.schemas += 1
                elif isinstance(rec, Channel):
                    if rec.id not in channel_map:
                        channel_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                                 schema_map.get(rec.schema_id, 0), dict(rec.metadata))
                        rep.channels += 1
                elif isinstance(rec, Message):
                    cid = channel_map.get(rec.channel_id)
                    if cid is None:
                        pending.append(rec)
                        continue
                    w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    rep.messages += 1
                    rep.first_log_ns = rec.log_time if rep.messages == 1 else min(rep.first_log_ns, rec.log_time)
                    rep.last_log_ns = max(rep.last_log_ns, rec.log_time)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                    rep.metadata += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                    rep.attachments += 1
                elif isinstance(rec, Footer):
                    rep.complete = True
        except Exception as exc:  # the tear: EOF, truncated record, bad CRC, bad compression frame
            rep.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        if not started:
            w.start(profile="", library="ecopilot-recover")
        w.add_metadata("recovered", {"source": str(src), "messages": str(rep.messages),
                                     "complete": str(rep.complete), "error": rep.error})
        w.finish()
    return rep
