"""Recording tools behind ``ecopilot rec``: :func:`info`, :func:`export` and :func:`trim`.

Every file is opened through :func:`services.recorder.reader.check_recording`, so a torn,
in-progress or foreign file is a one-line :class:`~services.recorder.reader.RecordingError`
naming ``ecopilot recover`` before anything is written.

* :func:`info`: duration, topics with message counts, rates (``rate_hz``: publications per
  second from ``header.seq`` over the source stamps, so lost messages count; ``receive_rate_hz``:
  messages recorded per second of receive time), messages missing by sequence number per (topic, sender) from ``header.seq``, the drop counters the
  services report in their health and latency messages (every ``ServiceHealth``/``LatencyStats``
  field whose name says it counts drops or losses; ``None`` when the schema has none), trial
  markers (``session/control`` START_TRIAL / STOP_TRIAL, paired into trials), safety events,
  metadata and attachments; the recorder's own gap markers (``gap_markers``: topic, messages
  missing, receive silence ``silent_s`` [s], where ``t_s`` [s from the first message]; their sum
  ``missing_stated``) and the clock offsets measured at the trial's start (``clock_offsets``: the
  reference host and, per host, ``offset_ms`` and its bound ``error_ms``), or None.
* :func:`export`: one table per topic, or one table on the time base of one topic (as-of join:
  each other topic's latest sample at or before the row, never a later one), as CSV or Parquet
  (pyarrow). Protobuf fields are flattened (``header.sim_time``, ``curvatures_ahead.3``), enums
  by name, with the unit the ``.proto`` comment gives in brackets: ``lateral_offset_cg[m]``.
* :func:`trim`: a time window into a new file with every schema, channel, metadata record and
  attachment of the source, plus a ``trim`` metadata record saying where it came from.
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from services.errors import InputError

from .gaps import SeqTracker
from .reader import _READ_ERRORS, _damaged, check_recording, command_name, iter_raw, message_classes, resolve_topic
from .writer import GAP_SUFFIX, SILENCE_SUFFIX

SCHEMA_DIR = Path(__file__).resolve().parents[2] / "schemas"
#: A field of a health or latency message counts drops if its name matches this.
DROP_FIELD = re.compile(r"(drop|lost|overrun|discard)", re.IGNORECASE)
_UNIT = re.compile(r"\[([^\[\]]+)\]")
_FIELD = re.compile(r"^\s*(?:repeated\s+|optional\s+)?[\w.]+\s+(\w+)\s*=\s*\d+\s*;")
_UNITS: dict[str, dict[str, str]] = {}
#: gap markers ``rec info`` prints one per line (``--json`` has them all)
GAPS_SHOWN = 10


# ---------------------------------------------------------------------------- units from the .proto files
def field_units() -> dict[str, dict[str, str]]:
    """``{"ecopilot.v1.VehicleState": {"slip_angle": "rad", ...}}`` from the comments of ``schemas/*.proto``.

    A field's unit is the last ``[...]`` in the comment block right above it (``[-]``,
    dimensionless, gives none). Fields without a bracketed unit are absent.
    """
    if _UNITS:
        return _UNITS
    for proto in sorted(SCHEMA_DIR.glob("*.proto")):
        package, stack, comment = "", [], []
        for line in proto.read_text().splitlines():
            s = line.strip()
            if s.startswith("package "):
                package = s[len("package "):].rstrip(";").strip()
            elif s.startswith("//"):
                comment.append(s[2:])
                continue
            elif s.startswith(("message ", "enum ")):
                stack.append((s.split()[0], s.split()[1]))
            elif s.startswith("}"):
                if stack:
                    stack.pop()
            elif stack and stack[-1][0] == "message":
                m = _FIELD.match(s)
                if m:
                    units = _UNIT.findall(" ".join(comment))
                    if units and units[-1].strip() not in ("-", "", "i", "j", "k", "n"):   # not an index
                        full = ".".join([package] + [name for _k, name in stack])
                        _UNITS.setdefault(full, {})[m.group(1)] = units[-1].strip()
            comment = []
    return _UNITS


# ---------------------------------------------------------------------------- flattening
_PLANS: dict[str, list] = {}


def _plan(desc, prefix: str) -> list:
    """Per message type, once: ``(kind, attribute, column, converter, sub-plan)`` for each field."""
    unit_of = field_units().get(desc.full_name, {})
    ops = []
    for fd in desc.fields:
        unit = unit_of.get(fd.name)
        suffix = f"[{unit}]" if unit else ""
        conv = _enum_name(fd) if fd.type == FieldDescriptor.TYPE_ENUM else \
            (lambda v: bytes(v).hex()) if fd.type == FieldDescriptor.TYPE_BYTES else None
        if fd.is_repeated:
            if fd.type != FieldDescriptor.TYPE_MESSAGE:   # no repeated sub-messages in the schemas today
                ops.append(("rep", fd.name, (prefix + fd.name, suffix), conv, None))
        elif fd.type == FieldDescriptor.TYPE_MESSAGE:
            ops.append(("msg", fd.name, None, None, _plan(fd.message_type, prefix + fd.name + ".")))
        else:
            ops.append(("one", fd.name, prefix + fd.name + suffix, conv, None))
    return ops


def _enum_name(fd):
    names = {v.number: v.name for v in fd.enum_type.values}
    return lambda v: names.get(int(v), int(v))


def _run(ops: list, msg: Message, out: dict[str, object]) -> None:
    for kind, attr, col, conv, sub in ops:
        v = getattr(msg, attr)
        if kind == "one":
            out[col] = conv(v) if conv else v
        elif kind == "msg":
            _run(sub, v, out)
        else:
            name, suffix = col
            for i, x in enumerate(v):
                out[f"{name}.{i}{suffix}"] = conv(x) if conv else x


def flatten(msg: Message) -> dict[str, object]:
    """One message as ``{column: value}``: nested fields dotted, repeated ones numbered, enums by
    name, units of the ``.proto`` comments in brackets (``header.sim_time``, ``speed[m/s]``)."""
    name = msg.DESCRIPTOR.full_name
    ops = _PLANS.get(name)
    if ops is None:
        ops = _PLANS[name] = _plan(msg.DESCRIPTOR, "")
    out: dict[str, object] = {}
    _run(ops, msg, out)
    return out


# ---------------------------------------------------------------------------- info
def _rate(first: int | None, last: int | None, n: int) -> float | None:
    if n < 2 or first is None or last is None or last <= first:
        return None
    return (n - 1) / ((last - first) / 1e9)


def _short(topic: str) -> str:
    parts = topic.split("/")
    return "/".join(parts[2:]) if len(parts) > 2 and parts[0] == "ecopilot" else topic


@dataclass
class _Topic:
    messages: int = 0
    first_log: int | None = None
    last_log: int | None = None
    first_pub: int | None = None
    last_pub: int | None = None
    gaps: int = 0
    resets: int = 0

    def __post_init__(self) -> None:
        #: sender -> [first seq, first stamp, last seq, last stamp] of its current stream
        self.streams: dict[str, list[int]] = {}

    def publication_rate(self) -> float | None:
        """Publications per second from ``header.seq`` over the source stamps, summed over senders
        (lost messages count: they were published); messages over the publish-time span when the
        messages carry no sequence numbers."""
        rates = [(q1 - q0) / ((s1 - s0) / 1e9) for q0, s0, q1, s1 in self.streams.values() if q1 > q0 and s1 > s0]
        if rates:
            return sum(rates)
        return _rate(self.first_pub, self.last_pub, self.messages)


def info(path: str | Path) -> dict:
    """Summary of a finished recording (see the module doc); JSON-ready (``None`` = not known)."""
    from schemas import health_pb2, metrics_pb2, safety_pb2, session_pb2

    p = check_recording(path)
    classes = message_classes()
    with open(p, "rb") as f:
        try:
            r = make_reader(f, validate_crcs=True)
            header = r.get_header()
            summary = r.get_summary()
            meta_recs = list(r.iter_metadata())
            meta_names = [m.name for m in meta_recs]
            att = [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)} for a in r.iter_attachments()]
        except _READ_ERRORS as exc:
            raise _damaged(p, exc) from None
    st = summary.statistics
    counts = dict(st.channel_message_counts) if st else {}
    channels = {cid: ch for cid, ch in summary.channels.items()}
    per: dict[str, _Topic] = {ch.topic: _Topic() for ch in channels.values()}
    seqs = SeqTracker()   # the recorder's own rule: late (out-of-order) arrivals are not gaps
    markers: list[dict] = []
    gaps: list[dict] = []
    silences: list[dict] = []
    events: list[dict] = []
    drops: dict[str, dict] = {}
    t0 = st.message_start_time if st and st.message_count else None
    with open(p, "rb") as f:
        for schema, channel, msg in iter_raw(p, f):
            t = per[channel.topic]
            t.messages += 1
            if t.first_log is None:
                t.first_log, t.first_pub = msg.log_time, msg.publish_time
            t.last_log = msg.log_time
            t.first_pub = min(t.first_pub, msg.publish_time)
            t.last_pub = max(t.last_pub or 0, msg.publish_time)
            if channel.topic.endswith("/" + GAP_SUFFIX):   # the recorder's own statement of a gap
                try:
                    g = json.loads(msg.data)
                    rel = (lambda ns: (int(ns) - t0) / 1e9 if t0 is not None and ns is not None else None)
                    gaps.append({**g, "topic": str(g["topic"]), "sender": str(g.get("sender", "")),
                                 "missing": int(g["missing"]), "silent_s": float(g["silent_s"]),
                                 "t_s": rel(g["first_log_ns_after"]), "from_s": rel(g.get("last_log_ns_before"))})
                except (ValueError, KeyError, TypeError) as exc:
                    raise _damaged(p, exc) from None
                continue
            if channel.topic.endswith("/" + SILENCE_SUFFIX):   # a stream silent until the end
                try:
                    g = json.loads(msg.data)
                    silences.append({"topic": str(g["topic"]), "sender": str(g.get("sender", "")),
                                     "last_seq": int(g["last_seq"]), "silent_s": float(g["silent_s"]),
                                     "t_s": ((int(g["last_log_ns"]) - t0) / 1e9 if t0 is not None else None)})
                except (ValueError, KeyError, TypeError) as exc:
                    raise _damaged(p, exc) from None
                continue
            cls = classes.get(schema.name) if schema is not None and schema.encoding == "protobuf" else None
            if cls is None:
                continue
            try:
                m = cls.FromString(msg.data)
            except Exception as exc:
                raise _damaged(p, exc) from None
            h = getattr(m, "header", None)
            if h is not None and h.seq:
                kind, final = seqs.observe(channel.topic, h.sender, h.seq, msg.log_time, 0, h.stamp_ns)
                if kind == "reset":
                    t.resets += 1
                    for g in final:
                        per[g.topic].gaps += g.missing
                for g in seqs.settle(msg.log_time):
                    per[g.topic].gaps += g.missing
                stream = t.streams.get(h.sender)
                if stream is None or h.seq <= stream[2]:   # first or restarted stream: start over
                    t.streams[h.sender] = [h.seq, msg.publish_time, h.seq, msg.publish_time]
                else:
                    stream[2], stream[3] = h.seq, msg.publish_time
            rel = (msg.log_time - t0) / 1e9 if t0 is not None else None
            if isinstance(m, session_pb2.SessionControl):
                markers.append({"command": command_name(m.command), "trial": m.trial,
                                "participant": m.participant, "condition": m.condition, "note": m.operator_note,
                                "log_time_ns": msg.log_time, "t_s": rel, "topic": channel.topic})
            elif isinstance(m, safety_pb2.SafetyEvent):
                events.append({"kind": safety_pb2.SafetyEvent.Kind.Name(m.kind), "reason": m.reason,
                               "value": m.value, "limit": m.limit, "source": m.source, "sender": h.sender,
                               "log_time_ns": msg.log_time, "t_s": rel})
            elif isinstance(m, (health_pb2.ServiceHealth, metrics_pb2.LatencyStats)):
                drops[channel.topic] = _drop_counters(m, h.sender, rel)
    for g in seqs.settle(None):
        per[g.topic].gaps += g.missing
    topics_out = {}
    for cid, ch in sorted(channels.items(), key=lambda kv: kv[1].topic):
        t = per[ch.topic]
        sch = summary.schemas.get(ch.schema_id)
        expected = t.messages + t.gaps
        topics_out[ch.topic] = {
            "schema": sch.name if sch is not None else None, "encoding": ch.message_encoding,
            "messages": counts.get(cid, t.messages),
            "rate_hz": t.publication_rate(),
            "receive_rate_hz": _rate(t.first_log, t.last_log, t.messages),
            "first_s": (t.first_log - t0) / 1e9 if t.first_log is not None and t0 is not None else None,
            "last_s": (t.last_log - t0) / 1e9 if t.last_log is not None and t0 is not None else None,
            "gaps": t.gaps, "resets": t.resets,
            "drop_ratio": (t.gaps / expected) if expected else None,
        }
    start = st.message_start_time if st and st.message_count else None
    end = st.message_end_time if st and st.message_count else None
    return {
        "path": str(p), "bytes": p.stat().st_size, "torn": False, "profile": header.profile,
        "library": header.library, "messages": int(st.message_count) if st else 0,
        "start_ns": start, "end_ns": end, "duration_s": (end - start) / 1e9 if start is not None else 0.0,
        "topics": topics_out, "gaps_total": sum(v["gaps"] for v in topics_out.values()),
        "raw_channels": sorted(t for t in topics_out if t.endswith("/raw")),
        "trial_markers": markers, "trials": pair_trials(markers, end),
        "safety_events": {"count": len(events), "by_kind": _count(e["kind"] for e in events), "events": events},
        "drop_counters": drops, "metadata": meta_names, "attachments": att,
        "gap_markers": gaps, "missing_stated": sum(g["missing"] for g in gaps), "silences": silences,
        "clock_offsets": _clock_offsets(meta_recs),
        **_parts(p, markers, start, end),
    }


def _clock_offsets(records) -> dict | None:
    """The ``clock_offsets`` metadata (:func:`services.bus.clock.offsets_metadata`) in ms, or None."""
    rec = next((m for m in records if m.name == "clock_offsets"), None)
    if rec is None:
        return None
    from services.bus.clock import estimates_of_metadata

    md = dict(rec.metadata)
    hosts = {h: None if e is None else {"offset_ms": e.offset_ns / 1e6, "error_ms": e.error_ns / 1e6,
                                        "samples": e.samples}
             for h, e in estimates_of_metadata(md).items()}
    return {"reference_host": md.get("reference_host"), "measured_ns": md.get("measured_ns"), "hosts": hosts,
            "note": md.get("note")}


def _control_markers(p: Path) -> tuple[list[dict], int | None, int | None]:
    """The session-control markers of another file (for :func:`_parts`), its first and last log time."""
    from schemas import session_pb2

    out: list[dict] = []
    with open(p, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except _READ_ERRORS as exc:
            raise _damaged(p, exc) from None
    st = summary.statistics if summary else None
    topics = [c.topic for c in summary.channels.values() if c.topic.endswith("/session/control")] if summary else []
    if topics:
        with open(p, "rb") as f:
            for _s, ch, msg in iter_raw(p, f, topics):
                m = session_pb2.SessionControl.FromString(msg.data)
                out.append({"command": command_name(m.command), "trial": m.trial,
                            "participant": m.participant, "condition": m.condition, "note": m.operator_note,
                            "log_time_ns": msg.log_time, "topic": ch.topic})
    has = st is not None and st.message_count
    return out, (st.message_start_time if has else None), (st.message_end_time if has else None)


def _parts(p: Path, markers: list[dict], start: int | None, end: int | None) -> dict:
    """``parts`` (every file of the trial ``p`` is a part of, :func:`services.recorder.parts.trial_parts`)
    and ``trials_across_parts``: the trials paired over all parts in order (a START_TRIAL in part 1
    and its STOP_TRIAL in part 2 are one trial), with the parts each spans and the receive time
    lost between consecutive parts (no recorder running)."""
    from .parts import trial_parts

    found = trial_parts(p)
    if len(found) <= 1:
        return {"parts": [], "trials_across_parts": []}
    parts, every = [], []
    for k, q in found:
        if q.resolve() == p.resolve():
            mk, a, b = markers, start, end
        else:
            try:
                mk, a, b = _control_markers(check_recording(q))
            except InputError as exc:   # a torn or foreign sibling: named, not fatal for this file
                parts.append({"part": k, "path": str(q), "error": str(exc)})
                continue
        parts.append({"part": k, "path": str(q), "start_ns": a, "end_ns": b})
        every += [{**m, "part": k} for m in mk]
    ok = [x for x in parts if "error" not in x]
    trials = pair_trials(every, ok[-1]["end_ns"] if ok else None)
    for t in trials:
        span = [x for x in ok if x["end_ns"] is not None and x["start_ns"] is not None
                and x["end_ns"] >= t["start_ns"] and (t["end_ns"] is None or x["start_ns"] <= t["end_ns"])]
        t["parts"] = [x["part"] for x in span]
        t["lost_between_parts_s"] = sum(max(0, b["start_ns"] - a["end_ns"]) for a, b in zip(span, span[1:])) / 1e9
    return {"parts": parts, "trials_across_parts": trials}


def _drop_counters(m: Message, sender: str, rel: float | None) -> dict:
    """Last report of a health/latency topic: every counter of drops it carries (``None`` for
    ``dropped`` when its schema has no such field), plus its gap and decode-error counters."""
    names = [fd.name for fd in m.DESCRIPTOR.fields if DROP_FIELD.search(fd.name)]
    out: dict[str, object] = {"schema": m.DESCRIPTOR.name, "sender": sender, "at_s": rel}
    if names:
        for n in names:
            out[n] = int(getattr(m, n))
    else:
        out["dropped"] = None
    for n in ("sequence_gaps", "decode_errors"):
        if n in m.DESCRIPTOR.fields_by_name:
            out[n] = int(getattr(m, n))
    return out


def _count(items) -> dict[str, int]:
    out: dict[str, int] = {}
    for i in items:
        out[i] = out.get(i, 0) + 1
    return dict(sorted(out.items()))


def pair_trials(markers: list[dict], end_ns: int | None) -> list[dict]:
    """START_TRIAL .. the next STOP_TRIAL (or the end of the file: ``stopped`` False).

    Parameters
    ----------
    markers : list of dict
        ``session/control`` markers in file order (``command``, ``trial``, ``participant``,
        ``condition``, ``log_time_ns``).
    end_ns : int or None
        Log time of the file's last message [Unix ns] (the end of a trial never stopped).

    Returns
    -------
    list of dict
        ``{trial, participant, condition, start_ns, end_ns, stopped, duration_s}`` per trial.
    """
    trials: list[dict] = []
    cur = None
    for mk in markers:
        if mk["command"] == "START_TRIAL":
            if cur is not None:
                trials.append(cur)
            cur = {"trial": mk["trial"], "participant": mk["participant"], "condition": mk["condition"],
                   "start_ns": mk["log_time_ns"], "end_ns": end_ns, "stopped": False}
        elif mk["command"] == "STOP_TRIAL" and cur is not None:
            cur.update(end_ns=mk["log_time_ns"], stopped=True)
            trials.append(cur)
            cur = None
    if cur is not None:
        trials.append(cur)
    for t in trials:
        t["duration_s"] = (t["end_ns"] - t["start_ns"]) / 1e9 if t["end_ns"] is not None else None
    return trials


def format_info(rep: dict) -> str:
    """Human-readable :func:`info` (one screen)."""
    ln = [f"{rep['path']}: {rep['messages']} messages, {rep['duration_s']:.3f} s, {rep['bytes']} bytes, "
          f"finished (not torn), {rep['gaps_total']} messages missing by sequence number "
          f"({rep['missing_stated']} stated by gap markers)"]
    ln.append(f"  {'topic':40s} {'msgs':>8s} {'rate Hz':>9s} {'recv Hz':>9s} {'missing':>7s}  schema")
    for topic, t in rep["topics"].items():
        f = (lambda v: "-" if v is None else f"{v:.2f}")
        ln.append(f"  {topic:40s} {t['messages']:8d} {f(t['rate_hz']):>9s} {f(t['receive_rate_hz']):>9s} "
                  f"{t['gaps']:7d}  {t['schema'] or t['encoding']}")
    shown = rep["gap_markers"][:GAPS_SHOWN]
    for g in shown:
        at = "?" if g["t_s"] is None else f"{g['t_s']:.3f} s"
        since = "" if g.get("from_s") is None else f" (from {g['from_s']:.3f} s)"
        ln.append(f"  gap: {g['topic']} {g['missing']} missing, silent {g['silent_s']:.3f} s, at {at}{since}")
    if len(rep["gap_markers"]) > len(shown):
        ln.append(f"  ... and {len(rep['gap_markers']) - len(shown)} more gap markers (--json - lists them all)")
    for g in rep.get("silences", []):
        at = "?" if g["t_s"] is None else f"{g['t_s']:.3f} s"
        ln.append(f"  silent until the end: {g['topic']} from {g['sender']} after seq {g['last_seq']} at {at}, "
                  f"{g['silent_s']:.3f} s (lost, if it went on publishing)")
    clk = rep.get("clock_offsets")
    if clk is not None:
        parts = [f"{h} {v['offset_ms']:+.3f} ms (+- {v['error_ms']:.3f})" if v else f"{h} unreadable"
                 for h, v in sorted(clk["hosts"].items())]
        ln.append(f"  clock offsets to {clk['reference_host']}: " + (", ".join(parts) or clk.get("note") or "none"))
    for topic, d in sorted(rep["drop_counters"].items()):
        vals = ", ".join(f"{k}={'null' if v is None else v}" for k, v in d.items() if k not in ("schema", "sender", "at_s"))
        ln.append(f"  drops reported on {topic} ({d['schema']}, last report): {vals}")
    for t in rep["trials"]:
        end = "stopped" if t["stopped"] else "not stopped (file ends)"
        ln.append(f"  trial {t['trial']} {t['participant']}/{t['condition']}: {t['duration_s']:.3f} s, {end}")
    if not rep["trials"] and not rep.get("trials_across_parts"):
        other = ", ".join(f"{m['command']} at {m['t_s']:.3f} s" for m in rep["trial_markers"])
        ln.append("  no trials (no session/control START_TRIAL)" + (f"; markers: {other}" if other else ""))
    if rep.get("parts"):
        ln.append("  parts of this trial: " + ", ".join(f"{x['part']}: {Path(x['path']).name}" for x in rep["parts"]))
    for t in rep.get("trials_across_parts", []):
        end = "stopped" if t["stopped"] else "not stopped (last part ends)"
        dur = "?" if t["duration_s"] is None else f"{t['duration_s']:.3f} s"
        ln.append(f"  trial {t['trial']} {t['participant']}/{t['condition']} over parts "
                  f"{'+'.join(map(str, t['parts']))}: {dur}, {end}, {t['lost_between_parts_s']:.3f} s "
                  "without recorder between parts")
    se = rep["safety_events"]
    ln.append(f"  safety events: {se['count']}" + (f" ({', '.join(f'{k} {v}' for k, v in se['by_kind'].items())})"
                                                  if se["count"] else ""))
    ln.append(f"  metadata: {', '.join(rep['metadata']) or 'none'}; attachments: "
              f"{', '.join(a['name'] for a in rep['attachments']) or 'none'}")
    return "\n".join(ln)


# ---------------------------------------------------------------------------- windows
def trial_window(rep: dict, trial: int) -> tuple[int, int]:
    """``(start_ns, end_ns)`` of trial ``trial`` (its START_TRIAL to its STOP_TRIAL or the end)."""
    found = [t for t in rep["trials"] if t["trial"] == trial]
    if not found:
        have = ", ".join(str(t["trial"]) for t in rep["trials"]) or "none"
        raise InputError(f"--trial: {trial!r} has no START_TRIAL marker in {rep['path']!r} (trials: {have})")
    if len(found) > 1:
        raise InputError(f"--trial: {trial!r} was started {len(found)} times in {rep['path']!r}; trim by time instead")
    return found[0]["start_ns"], found[0]["end_ns"] + 1


def _summary(p: Path):
    with open(p, "rb") as f:
        try:
            return make_reader(f, validate_crcs=True).get_summary()
        except _READ_ERRORS as exc:
            raise _damaged(p, exc) from None


def _topics(p: Path, names: list[str] | None, all_topics: list[str]) -> list[str]:
    if not names:
        return all_topics
    return [resolve_topic(p, t) for t in names]


# ---------------------------------------------------------------------------- export
def _tables(p: Path, wanted: list[str], start_ns: int | None, end_ns: int | None, t0: int) -> dict[str, dict]:
    """``{topic: {"columns": [...], "rows": [dict, ...]}}`` of the decoded typed channels."""
    classes = message_classes()
    tables: dict[str, dict] = {}
    with open(p, "rb") as f:
        for schema, channel, msg in iter_raw(p, f, wanted, start_ns, end_ns):
            cls = classes.get(schema.name) if schema is not None and schema.encoding == "protobuf" else None
            if cls is None:
                continue   # raw and foreign channels: bytes, nothing to tabulate
            try:
                row = {"log_time_ns": msg.log_time, "publish_time_ns": msg.publish_time,
                       "t[s]": (msg.log_time - t0) / 1e9}
                row.update(flatten(cls.FromString(msg.data)))
            except Exception as exc:
                raise _damaged(p, exc) from None
            tab = tables.setdefault(channel.topic, {"columns": {}, "rows": []})
            for k in row:
                tab["columns"].setdefault(k, None)
            tab["rows"].append(row)
    for tab in tables.values():
        tab["columns"] = list(tab["columns"])
    return tables


def _merge(tables: dict[str, dict], base: str) -> dict:
    """As-of join on the log times of ``base``: every other topic's latest row at or before."""
    import bisect

    bt = tables[base]
    cols = list(bt["columns"])
    rows = [dict(r) for r in bt["rows"]]
    for topic, tab in tables.items():
        if topic == base:
            continue
        name = _short(topic)
        times = [r["log_time_ns"] for r in tab["rows"]]
        tcols = [c for c in tab["columns"] if c != "t[s]"]
        cols.extend(f"{name}/{c}" for c in tcols)
        for r in rows:
            i = bisect.bisect_right(times, r["log_time_ns"]) - 1
            src = tab["rows"][i] if i >= 0 else {}
            for c in tcols:
                r[f"{name}/{c}"] = src.get(c)
    return {"columns": cols, "rows": rows}


def _write_csv(tab: dict, path: Path) -> None:
    with open(path, "x", newline="") as f:
        w = csv.writer(f)
        w.writerow(tab["columns"])
        for r in tab["rows"]:
            w.writerow(["" if r.get(c) is None else repr(r[c]) if isinstance(r.get(c), float) else r[c]
                        for c in tab["columns"]])


def _write_parquet(tab: dict, path: Path, source: Path, topic: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = {c: [r.get(c) for r in tab["rows"]] for c in tab["columns"]}
    table = pa.table(data).replace_schema_metadata({"ecopilot.source": str(source), "ecopilot.topic": topic})
    with open(path, "xb") as f:   # never overwrite, like the recorder
        pq.write_table(table, f)


def export(path: str | Path, out_dir: str | Path, *, fmt: str = "csv", topics: list[str] | None = None,
           trial: int | None = None, merged: bool = False, base: str | None = None) -> list[Path]:
    """Write the typed channels of ``path`` as tables into the new directory ``out_dir``.

    One file per topic (``vehicle_state.csv`` for ``ecopilot/<rig>/vehicle/state``) or, with
    ``merged``, one file ``merged.<ext>`` on the time base of ``base`` (default ``vehicle/state``
    if recorded, else the first topic). Columns: ``log_time_ns``, ``publish_time_ns`` (Unix ns),
    ``t[s]`` (log time since the first message of the file) and the flattened fields.
    Returns the files written.

    Raises
    ------
    InputError
        Unknown format, topic or trial; ``out_dir`` exists; nothing to export.
    """
    p = check_recording(path)
    if fmt not in ("csv", "parquet"):
        raise InputError(f"--format: {fmt!r} is not one of csv, parquet")
    out = Path(out_dir)
    if out.exists():
        raise InputError(f"--out: {str(out)!r} exists; export writes a new directory (never overwrites)")
    summ = _summary(p)
    typed = sorted(ch.topic for ch in summ.channels.values() if ch.message_encoding == "protobuf")
    wanted = _topics(p, topics, typed)
    start_ns, end_ns = trial_window(info(p), trial) if trial is not None else (None, None)
    st = summ.statistics
    tables = _tables(p, wanted, start_ns, end_ns, st.message_start_time if st and st.message_count else 0)
    if not tables:
        raise InputError(f"recording {str(p)!r}: no decodable messages on {', '.join(wanted) or 'any topic'}"
                         + (f" in trial {trial}" if trial is not None else ""))
    if merged:
        if base is None:
            base = next((t for t in tables if t.endswith("/vehicle/state")), next(iter(tables)))
        else:
            base = resolve_topic(p, base)
        if base not in tables:
            raise InputError(f"--base: {base!r} has no messages in the window")
        tables = {"merged": _merge(tables, base)}
    out.mkdir(parents=True)
    written = []
    try:
        for topic, tab in tables.items():
            name = "merged" if topic == "merged" else _short(topic).replace("/", "_")
            f = out / f"{name}.{fmt}"
            if fmt == "csv":
                _write_csv(tab, f)
            else:
                _write_parquet(tab, f, p, topic if topic != "merged" else f"merged on {base}")
            written.append(f)
    except BaseException:   # no half-written export left behind
        shutil.rmtree(out, ignore_errors=True)
        raise
    return written


# ---------------------------------------------------------------------------- trim
@dataclass
class TrimReport:
    messages: int = 0
    channels: int = 0
    schemas: int = 0
    metadata: int = 0
    attachments: int = 0
    start_ns: int = 0
    end_ns: int = 0

    def as_dict(self) -> dict:
        return dict(vars(self))


def _seconds(name: str, v: float | None) -> float | None:
    if v is None:
        return None
    if not math.isfinite(v) or v < 0:
        raise InputError(f"{name}: {v!r} must be a finite time >= 0 s from the start of the recording")
    return float(v)


def trim(path: str | Path, dst: str | Path, *, start_s: float | None = None, end_s: float | None = None,
         trial: int | None = None, compression: str = "zstd") -> TrimReport:
    """Copy the messages with log time in ``[start, end)`` into the new file ``dst``.

    ``start_s``/``end_s`` are seconds after the first message of the file (either may be
    omitted), or ``trial`` picks a trial's window. Every schema, channel, metadata record and
    attachment is kept; a ``trim`` metadata record names the source and the window.

    Raises
    ------
    InputError
        A bad window, ``dst`` exists or is the input.
    """
    p = check_recording(path)
    dst = Path(dst)
    if dst.exists():
        raise InputError(f"OUT: {str(dst)!r} exists; trim never overwrites")
    s, e = _seconds("--start", start_s), _seconds("--end", end_s)
    if s is not None and e is not None and not e > s:
        raise InputError(f"--end: {e!r} must be after --start {s!r} s")
    st = _summary(p).statistics
    t0 = st.message_start_time if st and st.message_count else 0
    t1 = st.message_end_time if st and st.message_count else 0
    if trial is not None:
        if s is not None or e is not None:
            raise InputError("--trial: give either --trial or --start/--end, not both")
        lo, hi = trial_window(info(p), trial)
    else:
        lo = t0 + round(s * 1e9) if s is not None else t0
        hi = t0 + round(e * 1e9) if e is not None else t1 + 1
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    out = TrimReport(start_ns=lo, end_ns=hi)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "rb") as f:
        try:
            r = make_reader(f, validate_crcs=True)
            header = r.get_header()
            summary = r.get_summary()
            metas = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
            atts = list(r.iter_attachments())
        except _READ_ERRORS as exc:
            raise _damaged(p, exc) from None
    try:
        _copy(p, dst, comp, header, summary, metas, atts, lo, hi, t0, out)
    except BaseException:   # no half-written file left behind
        dst.unlink(missing_ok=True)
        raise
    return out


def _copy(p, dst, comp, header, summary, metas, atts, lo, hi, t0, out: TrimReport) -> None:
    with open(dst, "xb") as fo:
        w = Writer(fo, compression=comp)
        w.start(profile=header.profile, library=header.library or "ecopilot-rec-trim")
        smap = {0: 0}
        for sid, sch in sorted(summary.schemas.items()):
            smap[sid] = w.register_schema(sch.name, sch.encoding, sch.data)
            out.schemas += 1
        cmap = {}
        for cid, ch in sorted(summary.channels.items()):
            cmap[cid] = w.register_channel(ch.topic, ch.message_encoding, smap.get(ch.schema_id, 0), dict(ch.metadata))
            out.channels += 1
        with open(p, "rb") as f:
            for _schema, channel, msg in iter_raw(p, f, None, lo, hi):
                w.add_message(cmap[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
                out.messages += 1
        for name, data in metas:
            w.add_metadata(name, data)
            out.metadata += 1
        for a in atts:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
            out.attachments += 1
        w.add_metadata("trim", {"source": str(p), "start_ns": str(lo), "end_ns": str(hi),
                                "start_s": f"{(lo - t0) / 1e9:.9f}", "end_s": f"{(hi - t0) / 1e9:.9f}",
                                "messages": str(out.messages)})
        w.finish()
