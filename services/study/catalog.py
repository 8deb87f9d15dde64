"""The study catalogue: every recording's metadata and summary in one DuckDB file.

Why DuckDB: an embedded analytical database in one file (no server), SQL a lab can query
itself (``duckdb study.duckdb "SELECT ..."`` or from R/pandas), and Parquet/CSV export built in.

Tables (all in ``study.duckdb``):

* ``recordings``: one row per file found under the folder (every file, not only ``*.mcap``):
  ``path`` (relative to the indexed folder), ``sha256``, ``size``, ``mtime_ns``, ``status``
  (``ok``, ``torn``, ``not_mcap``, ``no_session``, ``duplicate``, ``error``) and ``reason``
  (one line, for every status but ``ok``), participant, condition, trial, practice, sharing,
  assistance, plan, ``condition_settings`` (JSON: the effective settings recorded with the trial),
  date, start/end/duration, stopped (STOP_TRIAL seen), rig, software version, host, sequence gaps,
  drops reported by the services, restarts, safety events, recovered (written by ``ecopilot
  recover``), part (``_part<K>``) and ``trial_key`` (parts of one trial share it); and, generic,
  one ``start_<field>`` column per field of the START_TRIAL message and one ``meta_<key>`` column
  per ``session`` metadata key that is not one of the standard columns (new fields show up as
  columns when present).
* ``trials`` (view): the recordings of one trial (parts joined): parts, total duration. A later
  part (no START_TRIAL, a STOP_TRIAL) has the window from its first message to its STOP_TRIAL.
* ``identifications``, ``indicators``, ``personal_designs``: filled by ``study identify`` and
  ``study design`` (see :mod:`services.study.batch`, :mod:`services.study.personal`).

Indexing is incremental: a file whose size and mtime are unchanged is skipped; otherwise it is
hashed, and a file whose SHA-256 is unchanged is skipped too; a changed file is re-read. A bad file
(torn, not MCAP, no session metadata) gets a row with its reason; nothing aborts the index.
"""

from __future__ import annotations

import dataclasses

import json
import re
import time
from pathlib import Path
from typing import Any, Callable

from ..errors import InputError
from ..identification.dataset import sha256_file

SCHEMA_VERSION = 1
_PART = re.compile(r"_part(\d+)(?:-\d+)?\.mcap$")
_NAME = re.compile(r"^(?P<date>\d{4}-\d{2}-\d{2})(?:T\d{6})?_(?P<participant>[A-Za-z0-9-]+)_(?P<condition>[A-Za-z0-9-]+)"
                   r"_t(?P<trial>\d+)")
_SAFE = re.compile(r"[^a-z0-9_]+")

BASE_COLUMNS = {
    "path": "VARCHAR PRIMARY KEY", "sha256": "VARCHAR", "size": "BIGINT", "mtime_ns": "BIGINT",
    "status": "VARCHAR", "reason": "VARCHAR", "participant": "VARCHAR", "condition": "VARCHAR",
    "trial": "INTEGER", "practice": "BOOLEAN", "sharing": "DOUBLE", "assistance": "BOOLEAN", "plan": "VARCHAR",
    "condition_settings": "VARCHAR", "date": "DATE", "start_ns": "BIGINT", "end_ns": "BIGINT",
    "duration_s": "DOUBLE", "trial_start_ns": "BIGINT", "trial_end_ns": "BIGINT", "trial_duration_s": "DOUBLE",
    "stopped": "BOOLEAN", "trials_in_file": "INTEGER", "rig": "VARCHAR", "software_version": "VARCHAR",
    "host": "VARCHAR", "operator_note": "VARCHAR", "messages": "BIGINT", "gaps": "BIGINT", "drops": "BIGINT",
    "restarts": "INTEGER", "safety_events": "INTEGER", "recovered": "BOOLEAN", "part": "INTEGER",
    "trial_key": "VARCHAR", "duplicate_of": "VARCHAR", "indexed_at": "TIMESTAMP",
}

DDL = [
    "CREATE TABLE IF NOT EXISTS catalogue_info (key VARCHAR PRIMARY KEY, value VARCHAR)",
    "CREATE TABLE IF NOT EXISTS recordings (" + ", ".join(f"{k} {v}" for k, v in BASE_COLUMNS.items()) + ")",
    """CREATE TABLE IF NOT EXISTS identifications (
        sha256 VARCHAR, orders VARCHAR, status VARCHAR, reason VARCHAR, order_used INTEGER,
        recommended_order INTEGER, mean_fit DOUBLE, fit_json VARCHAR, poles_json VARCHAR, zeros_json VARCHAR,
        gains_json VARCHAR, dc_gains_json VARCHAR, order_report_json VARCHAR, quality_json VARCHAR,
        model_path VARCHAR, samples INTEGER, wall_s DOUBLE, identified_at TIMESTAMP,
        PRIMARY KEY (sha256, orders))""",
    """CREATE TABLE IF NOT EXISTS indicators (
        sha256 VARCHAR, indicator VARCHAR, value DOUBLE, PRIMARY KEY (sha256, indicator))""",
    """CREATE TABLE IF NOT EXISTS personal_designs (
        participant VARCHAR PRIMARY KEY, source VARCHAR, gains_file VARCHAR, model_path VARCHAR,
        recording VARCHAR, stable BOOLEAN, input_modulus_margin DOUBLE, K DOUBLE[], accepted BOOLEAN)""",
    """CREATE OR REPLACE VIEW trials AS SELECT trial_key, participant, condition, trial, any_value(practice) AS practice,
        count(*) AS parts, sum(trial_duration_s) AS duration_s, min(trial_start_ns) AS start_ns,
        list(path ORDER BY coalesce(part, 1)) AS paths FROM recordings WHERE status = 'ok' GROUP BY ALL""",
]


def connect(db: str | Path, read_only: bool = False):
    """Open (create) the catalogue; returns a DuckDB connection with the tables made."""
    import duckdb

    p = Path(db)
    if read_only and not p.is_file():
        raise InputError(f"--db: {str(p)!r} does not exist (run `ecopilot study index DIR --db {p}` first)")
    p.parent.mkdir(parents=True, exist_ok=True)
    try:
        con = duckdb.connect(str(p), read_only=read_only)
    except duckdb.Error as exc:
        raise InputError(f"--db: {str(p)!r} cannot be opened as a DuckDB catalogue ({str(exc)[:120]})") from None
    if not read_only:
        for stmt in DDL:
            con.execute(stmt)
        con.execute("INSERT OR REPLACE INTO catalogue_info VALUES ('schema_version', ?)", [str(SCHEMA_VERSION)])
    return con


def _col(prefix: str, name: str) -> str:
    return prefix + _SAFE.sub("_", name.lower()).strip("_")


def _plan_of(attachments: dict[str, bytes]):
    """The plan attached to a recording (an attachment that parses as a plan), or None."""
    import tomllib

    from ..session.plan import parse_plan

    for name, data in attachments.items():
        if not name.endswith(".toml"):
            continue
        try:
            doc = tomllib.loads(data.decode())
        except (UnicodeDecodeError, tomllib.TOMLDecodeError):
            continue
        if "condition" in doc:
            try:
                return parse_plan(doc, name)
            except InputError:
                continue
    return None


_SMALL = ("/session/control", "/safety/event", "/metrics/latency")


def summarize(path: Path) -> tuple[dict, Any]:
    """What the catalogue needs of a finished recording, in one cheap pass: the file's summary
    section, the recorder's own statistics record (sequence gaps counted while recording) and the
    low-rate topics only (session control, safety events, health and latency reports), so the
    high-rate topics are never decoded. Falls back to :func:`services.recorder.tools.info` (every
    message decoded) for a file without the recorder's statistics (e.g. recovered or foreign).
    Returns ``(report, START_TRIAL message or None)``; the report has the keys of ``info`` used here.
    """
    from mcap.reader import make_reader

    from schemas import health_pb2, metrics_pb2, safety_pb2, session_pb2

    from ..recorder import reader
    from ..recorder.tools import DROP_FIELD, info, pair_trials

    p = reader.check_recording(path)
    meta = reader.metadata(p)
    rec = meta.get("recorder", {})
    with open(p, "rb") as f:
        summ = make_reader(f).get_summary()
    st = summ.statistics
    topics = [ch.topic for ch in summ.channels.values()]
    small = [t for t in topics if t.endswith(_SMALL) or "/health/" in t]
    start_msg = None
    if "gaps" not in rec:
        rep = info(p)
        if any(m["command"] == "START_TRIAL" for m in rep["trial_markers"]):
            for r in reader.iter_messages(p, [t for t in small if t.endswith("/session/control")]):
                if r.message.command == session_pb2.SessionControl.START_TRIAL:
                    start_msg = r.message
                    break
        return rep, start_msg
    start = st.message_start_time if st and st.message_count else None
    end = st.message_end_time if st and st.message_count else None
    markers, kinds, drops = [], {}, {}
    for r in (reader.iter_messages(p, small) if small else []):
        m = r.message
        if isinstance(m, session_pb2.SessionControl):
            markers.append({"command": session_pb2.SessionControl.Command.Name(m.command), "trial": m.trial,
                            "participant": m.participant, "condition": m.condition, "log_time_ns": r.log_time})
            if m.command == session_pb2.SessionControl.START_TRIAL and start_msg is None:
                start_msg = m
        elif isinstance(m, safety_pb2.SafetyEvent):
            k = safety_pb2.SafetyEvent.Kind.Name(m.kind)
            kinds[k] = kinds.get(k, 0) + 1
        elif isinstance(m, (health_pb2.ServiceHealth, metrics_pb2.LatencyStats)):
            drops[r.topic] = {fd.name: int(getattr(m, fd.name)) for fd in m.DESCRIPTOR.fields
                              if DROP_FIELD.search(fd.name)}
    trials = pair_trials(markers, end)   # as rec info pairs them
    rep = {"messages": int(st.message_count) if st else 0, "start_ns": start, "end_ns": end,
           "duration_s": (end - start) / 1e9 if start is not None else 0.0, "gaps_total": int(rec["gaps"]),
           "safety_events": {"count": sum(kinds.values()), "by_kind": kinds}, "drop_counters": drops,
           "trial_markers": markers, "trials": trials}
    return rep, start_msg


def read_recording(path: Path) -> dict[str, Any]:
    """Catalogue row of one file (without path/sha/size/mtime); never raises for a bad file."""
    from ..recorder import reader
    from ..recorder.tools import flatten

    row: dict[str, Any] = {"status": "ok", "reason": None}
    extra: dict[str, Any] = {}
    if path.suffix.lower() != ".mcap":
        try:
            reader.check_recording(path)
            row.update(status="not_mcap", reason=f"an MCAP file without the .mcap extension ({path.suffix or 'none'})")
        except reader.RecordingError:
            row.update(status="not_mcap", reason=f"not an MCAP recording (extension {path.suffix or 'none'})")
        return row
    try:
        rep, start_msg = summarize(path)
        meta = reader.metadata(path)
        atts = reader.attachments(path)
    except reader.TornRecordingError as exc:
        row.update(status="torn", reason=str(exc))
        _from_name(path, row)
        return row
    except reader.NotRecordingError as exc:
        row.update(status="not_mcap", reason=str(exc))
        return row
    except Exception as exc:   # anything else: listed with the reason, never aborts the index
        row.update(status="error", reason=f"{type(exc).__name__}: {str(exc)[:200]}")
        return row
    sess = meta.get("session", {})
    start = rep["start_ns"]
    row.update(messages=rep["messages"], start_ns=start, end_ns=rep["end_ns"], duration_s=rep["duration_s"],
               gaps=rep["gaps_total"], recovered="recovered" in meta,
               safety_events=rep["safety_events"]["count"],
               restarts=int(rep["safety_events"]["by_kind"].get("SERVICE_RESTART", 0)))
    drops = 0
    for d in rep["drop_counters"].values():
        drops += sum(int(v) for k, v in d.items() if k not in ("schema", "sender", "at_s", "sequence_gaps",
                                                             "decode_errors") and isinstance(v, int))
    row["drops"] = drops
    trials = rep["trials"]
    row["trials_in_file"] = len(trials)
    std = {"participant", "condition", "trial", "operator_note", "rig", "software_version", "host"}
    if sess:
        row.update(participant=sess.get("participant") or None, condition=sess.get("condition") or None,
                   rig=sess.get("rig"), software_version=sess.get("software_version"), host=sess.get("host"),
                   operator_note=sess.get("operator_note"))
        try:
            row["trial"] = int(sess.get("trial")) if sess.get("trial") not in (None, "", "None") else None
        except ValueError:
            row["trial"] = None
        for k, v in sess.items():
            if k not in std:
                extra[_col("meta_", k)] = v
    else:
        row.update(status="no_session", reason="no 'session' metadata record (not written by the ecopilot "
                                               "recorder?); participant/condition/trial taken from the file name")
        _from_name(path, row)
    if trials:
        t = trials[0]
        if row.get("trial") is None:
            row["trial"] = t["trial"]
        row.update(trial_start_ns=t["start_ns"], trial_end_ns=t["end_ns"], trial_duration_s=t["duration_s"],
                   stopped=bool(t["stopped"]))
        row["participant"] = row.get("participant") or t["participant"] or None
        row["condition"] = row.get("condition") or t["condition"] or None
        if row["status"] == "ok" and not t["stopped"]:
            row.update(reason="trial not stopped (no STOP_TRIAL): window runs to the end of the file")
    else:
        stops = [mk["log_time_ns"] for mk in rep["trial_markers"] if mk["command"] == "STOP_TRIAL"]
        if stops and start is not None:   # a later part of a trial (recorder restarted): its start .. STOP_TRIAL
            row.update(trial_start_ns=start, trial_end_ns=stops[0], trial_duration_s=(stops[0] - start) / 1e9,
                       stopped=True)
            if row["status"] == "ok":
                row.update(reason="no START_TRIAL marker (a later part of the trial?): the window runs from the "
                                  "start of the file to its STOP_TRIAL")
        else:
            row.update(trial_start_ns=start, trial_end_ns=rep["end_ns"], trial_duration_s=rep["duration_s"],
                       stopped=False)
            if row["status"] == "ok":
                row.update(reason="no START_TRIAL marker: the whole file is the trial window")
    # the START_TRIAL message itself, flattened: new fields (condition settings) become columns
    if start_msg is not None:
        for k, v in flatten(start_msg).items():
            if not k.startswith("header."):
                extra[_col("start_", k)] = v
    cs = meta.get("condition")
    settings: dict[str, Any] = {}
    if cs:
        for k, v in cs.items():
            try:
                settings[k] = json.loads(v)
            except ValueError:
                settings[k] = v
    plan = _plan_of(atts)
    if plan is not None:
        row["plan"] = plan.name
        try:
            cond = plan.condition(row["condition"]) if row.get("condition") else None
        except InputError:
            cond = None
        if cond is not None:
            row.update(sharing=cond.sharing, assistance=cond.assistance)
            settings.setdefault("assistance", cond.assistance)
            settings.setdefault("alpha", cond.sharing)
            settings.update({k: v for k, v in dataclasses.asdict(cond.settings).items()
                             if k not in settings and v not in (None, "")})
        if row.get("participant") and row.get("trial"):
            try:
                order = plan.order(row["participant"])
                if 1 <= row["trial"] <= len(order):
                    row["practice"] = order[row["trial"] - 1].practice
            except InputError:
                pass
    if "assistance" in settings and row.get("assistance") is None:
        row["assistance"] = bool(settings["assistance"])
    if "alpha" in settings and row.get("sharing") is None:
        row["sharing"] = float(settings["alpha"])
    row["condition_settings"] = json.dumps(settings, sort_keys=True) if settings else None
    if start:
        import datetime as _dt

        row["date"] = _dt.datetime.fromtimestamp(start / 1e9, _dt.timezone.utc).date()
    m = _PART.search(path.name)
    row["part"] = int(meta.get("session", {}).get("part") or (m.group(1) if m else 1))
    row["_extra"] = extra
    return row


def _from_name(path: Path, row: dict) -> None:
    m = _NAME.match(path.name)
    if m:
        row.setdefault("participant", m.group("participant"))
        row.setdefault("condition", m.group("condition"))
        row.setdefault("trial", int(m.group("trial")))


def _ensure_columns(con, extra: dict[str, Any]) -> None:
    have = {r[0] for r in con.execute("SELECT column_name FROM information_schema.columns "
                                      "WHERE table_name = 'recordings'").fetchall()}
    for k, v in extra.items():
        if k not in have:
            typ = "DOUBLE" if isinstance(v, float) else "BIGINT" if isinstance(v, int) and not isinstance(v, bool) \
                else "BOOLEAN" if isinstance(v, bool) else "VARCHAR"
            con.execute(f'ALTER TABLE recordings ADD COLUMN "{k}" {typ}')
            have.add(k)


def _files(root: Path, db: Path) -> list[Path]:
    skip = {db.resolve(), Path(str(db) + ".wal").resolve()}
    out = []
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.resolve() in skip or p.name.endswith((".duckdb", ".duckdb.wal")):
            continue
        if p.name.startswith(".") and p.name.endswith(".trial.json"):
            continue   # a recorder's state while it writes (services/recorder/parts.py), not data
        rel = p.relative_to(root)
        if rel.parts[0] in ("models", "personal", "exports", "distributed") or p.name == "virtual_study.json":
            continue   # the study's own outputs (distributed: the lab runs' profiles, logs, rig recordings)
        out.append(p)
    return out


def index(root: str | Path, db: str | Path, *, echo: Callable[[str], None] | None = None) -> dict:
    """Index every file under ``root`` into the catalogue ``db``; returns counts and wall time."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"DIR: {str(root)!r} is not a folder")
    t0 = time.perf_counter()
    con = connect(db)
    counts = {"files": 0, "new": 0, "changed": 0, "unchanged": 0, "removed": 0}
    by_status: dict[str, int] = {}
    seen = set()
    known = {r[0]: r[1:] for r in con.execute("SELECT path, sha256, size, mtime_ns FROM recordings").fetchall()}
    for p in _files(root, Path(db)):
        rel = str(p.relative_to(root))
        seen.add(rel)
        counts["files"] += 1
        st = p.stat()
        old = known.get(rel)
        if old is not None and old[1] == st.st_size and old[2] == st.st_mtime_ns:
            counts["unchanged"] += 1
            continue
        sha = sha256_file(p)
        if old is not None and old[0] == sha:
            con.execute("UPDATE recordings SET size = ?, mtime_ns = ? WHERE path = ?", [st.st_size, st.st_mtime_ns, rel])
            counts["unchanged"] += 1
            continue
        row = read_recording(p)
        extra = row.pop("_extra", {})
        row.update(path=rel, sha256=sha, size=st.st_size, mtime_ns=st.st_mtime_ns)
        if row.get("participant") and row.get("condition") and row.get("trial") is not None:
            row["trial_key"] = f"{row['participant']}|{row['condition']}|{row['trial']}"
        _ensure_columns(con, extra)
        cols = list(BASE_COLUMNS) + list(extra)
        vals = [row.get(c) for c in BASE_COLUMNS] + list(extra.values())
        vals[cols.index("indexed_at")] = None
        con.execute("DELETE FROM recordings WHERE path = ?", [rel])
        con.execute(f"INSERT INTO recordings ({', '.join(chr(34) + c + chr(34) for c in cols)}) VALUES "
                    f"({', '.join('?' for _ in cols)})", vals)
        con.execute("UPDATE recordings SET indexed_at = now() WHERE path = ?", [rel])
        counts["changed" if old is not None else "new"] += 1
        if echo:
            echo(f"{rel}: {row['status']}" + (f" ({row['reason']})" if row.get("reason") else ""))
    gone = [k for k in known if k not in seen]
    for rel in gone:   # a file that disappeared: kept, marked (nothing lost from the catalogue)
        con.execute("UPDATE recordings SET status = 'missing', reason = 'file no longer under the folder' "
                    "WHERE path = ?", [rel])
    counts["removed"] = len(gone)
    _mark_duplicates(con)
    con.execute("INSERT OR REPLACE INTO catalogue_info VALUES ('root', ?)", [str(root.resolve())])
    for s, n in con.execute("SELECT status, count(*) FROM recordings GROUP BY status ORDER BY status").fetchall():
        by_status[s] = n
    con.close()
    wall = time.perf_counter() - t0
    read = counts["new"] + counts["changed"]
    return {**counts, "by_status": by_status, "wall_s": wall,
            "recordings_per_s": read / wall if read and wall > 0 else None}


def _mark_duplicates(con) -> None:
    """Two files claiming the same part of the same trial: the later one is ``duplicate``."""
    con.execute("UPDATE recordings SET status = 'ok', duplicate_of = NULL, reason = NULL "
                "WHERE status = 'duplicate'")
    rows = con.execute("SELECT path, trial_key, coalesce(part, 1), coalesce(trial_start_ns, start_ns) FROM recordings "
                       "WHERE status = 'ok' AND trial_key IS NOT NULL ORDER BY 2, 3, 4, length(path), 1").fetchall()
    first: dict[tuple, str] = {}
    for path, key, part, _t in rows:
        k = (key, part)
        if k in first:
            con.execute("UPDATE recordings SET status = 'duplicate', duplicate_of = ?, reason = ? WHERE path = ?",
                        [first[k], f"same participant/condition/trial/part as {first[k]}", path])
        else:
            first[k] = path


LIST_COLUMNS = ("path", "status", "participant", "condition", "trial", "practice", "sharing", "duration_s", "gaps",
                "drops", "restarts", "safety_events", "recovered", "part", "reason")


def list_recordings(db: str | Path, participant: str | None = None, condition: str | None = None,
                    status: str | None = None) -> list[dict]:
    con = connect(db, read_only=True)
    where, args = [], []
    for col, v in (("participant", participant), ("condition", condition), ("status", status)):
        if v is not None:
            where.append(f"{col} = ?")
            args.append(v)
    sql = "SELECT * FROM recordings" + (" WHERE " + " AND ".join(where) if where else "") + \
        " ORDER BY participant NULLS LAST, trial NULLS LAST, path"
    cur = con.execute(sql, args)
    names = [d[0] for d in cur.description]
    rows = [dict(zip(names, r)) for r in cur.fetchall()]
    con.close()
    return rows
