"""The parts of one trial: a trial recorder (``--trials``) restarted mid-trial writes the next part.

The recorder keeps a small state file per service (``<out>/.<name>.trial.json``: participant,
condition, trial, part, path, refreshed every second) while a trial file is open, and removes it
when the trial ends (STOP_TRIAL, the next START_TRIAL, or a stop by signal). A recorder that
starts and finds a fresh one (written within :data:`RESUME_WITHIN_S`: it was killed mid-trial and
restarted by the launcher) continues that trial:

* the previous part, torn by the kill, is recovered in place (:func:`recover_in_place`: the torn
  bytes are kept as ``<file>.torn``, the readable part rewritten under the file's own name);
* the last message of every (topic, sender) stream of that part (:func:`last_messages`) seeds the
  new part's gap accounting, so the first message of each stream in the new part is stated as a
  gap marker with what the restart lost (``silent_s``: the time without recorder);
* the new part is :func:`part_path` of part 1 (``..._t01_part2.mcap``, beside it), with the
  metadata record ``part`` (number, previous part, its last receive time, whether it was
  recovered).

A one-file recorder (no ``--trials``: ``ecopilot up``, ``ecopilot demo``) keeps the same state
beside its file (``--path``) or in ``--out``, and continues its file into the next part the same
way when the launcher restarts it (same command, same parent process: :func:`same_run`).

:func:`trial_parts` finds the parts of the trial a file belongs to (``ecopilot rec info`` shows
them as one trial).
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

#: a state file older than this [s] is a trial that ended without its recorder (not resumed)
RESUME_WITHIN_S = 60.0

_PART = re.compile(r"^(?P<base>.+?)(?:_part(?P<k>\d+))?$")


def state_path(out: str | Path, name: str) -> Path:
    """The state file of recorder service ``name`` writing trials into ``out``."""
    return Path(out) / f".{name}.trial.json"


def write_state(path: Path, doc: dict) -> None:
    """Write the state atomically (``updated_ns`` refreshed)."""
    doc = {**doc, "updated_ns": time.time_ns()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)


def read_state(path: Path, now_ns: int | None = None) -> dict | None:
    """The state of a trial to resume, or None (no file, unreadable, or older than RESUME_WITHIN_S)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    now_ns = time.time_ns() if now_ns is None else now_ns
    if not isinstance(doc, dict) or now_ns - int(doc.get("updated_ns", 0)) > RESUME_WITHIN_S * 1e9:
        return None
    return doc


def file_request(path: str | None, out: str, participant: str, condition: str, trial: str) -> dict:
    """What a one-file recorder (no ``--trials``) was asked to record: its ``--path`` (absolute),
    or its ``--out`` and trial identifiers. A restart resumes only the same request."""
    return {"path": str(Path(path).resolve()) if path else None, "out": str(Path(out).resolve()),
            "ids": [str(participant), str(condition), str(trial)]}


def same_run(doc: dict, request: dict | None, ppid: int) -> bool:
    """Whether the state ``doc`` is the one this recorder continues.

    A trial recorder (``request`` None) continues a trial recorder's state. A one-file recorder
    continues only a one-file state of the same ``request`` written by a process of the same parent
    (``ppid``: the launcher that restarted it), so a new run of the same command starts a new file.
    """
    if request is None:
        return doc.get("mode", "trials") == "trials"
    return doc.get("mode") == "file" and doc.get("request") == request and doc.get("ppid") == ppid


def part_number(path: str | Path) -> int:
    """The part number of a file by its name (``..._part<K>.mcap``: K; otherwise 1)."""
    m = _PART.match(Path(path).stem)
    return int(m.group("k") or 1) if m else 1


def part_path(first: str | Path, k: int) -> Path:
    """The file of part ``k`` (>= 2) of the trial whose part 1 is ``first``: ``<first stem>_part<K>.mcap``
    beside it, the first K >= k that does not exist (never overwrites; :func:`trial_parts` finds it)."""
    p = Path(first)
    m = _PART.match(p.stem)
    base = m.group("base") if m else p.stem
    k = max(2, int(k))
    while (q := p.with_name(f"{base}_part{k}.mcap")).exists():
        k += 1
    return q


def clear_state(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def is_finished(path: Path) -> bool:
    """The file ends with an MCAP footer and magic (finished, not torn)."""
    try:
        with open(path, "rb") as f:
            f.seek(-8, os.SEEK_END)
            return f.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


def recover_in_place(path: Path) -> dict:
    """Recover a torn part under its own name (the torn bytes kept as ``<file>.torn``).

    Returns the :class:`services.recorder.recover.RecoverReport` as a dict (``complete`` True and
    nothing done if the file was finished).
    """
    from .recover import recover

    if is_finished(path):
        return {"complete": True, "recovered": False}
    tmp = path.with_name(path.stem + ".recovering.mcap")
    if tmp.exists():
        tmp.unlink()
    rep = recover(path, tmp).as_dict()
    os.replace(path, path.with_name(path.name + ".torn"))
    os.replace(tmp, path)
    return {**rep, "recovered": True}


def last_messages(path: Path) -> tuple[dict[tuple[str, str], tuple[int, int, int]], int]:
    """Per (topic, sender) the (seq, stamp_ns, log_ns) of the last typed message of a finished
    file, and the file's last receive time [ns]."""
    from mcap.reader import make_reader

    from .reader import message_classes

    classes = message_classes()
    last: dict[tuple[str, str], tuple[int, int, int]] = {}
    end = 0
    with open(path, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages(log_time_order=False):
            end = max(end, m.log_time)
            cls = classes.get(schema.name) if schema is not None and schema.encoding == "protobuf" else None
            if cls is None:
                continue
            try:
                h = cls.FromString(m.data).header
            except Exception:
                continue
            if h.seq:
                prev = last.get((ch.topic, h.sender))
                if prev is None or m.log_time >= prev[2]:
                    last[(ch.topic, h.sender)] = (int(h.seq), int(h.stamp_ns), int(m.log_time))
    return last, end


def trial_parts(path: str | Path) -> list[tuple[int, Path]]:
    """``(part number, file)`` of every part of the trial ``path`` belongs to, in order: the files
    of the same folder named ``<base>.mcap`` (part 1) and ``<base>_part<K>.mcap``."""
    p = Path(path)
    m = _PART.match(p.stem)
    if m is None:
        return [(1, p)]
    base = m.group("base")
    out = []
    for q in p.parent.glob(f"{base}*.mcap"):
        mq = _PART.match(q.stem)
        if mq is None or mq.group("base") != base or q.stem.endswith(".recovering"):
            continue
        out.append((int(mq.group("k") or 1), q))
    out.sort()
    return out or [(1, p)]


def check_same_trial(paths, field: str = "INPUT", doing: str = "fitted jointly") -> None:
    """Several recordings taken together must be the parts of one trial: the same participant,
    condition and trial in their ``session`` metadata (a CSV has none and is not checked).

    The one rule of ``ecopilot identify A.mcap B.mcap`` and ``ecopilot metrics A.mcap B.mcap``.

    Raises
    ------
    InputError
        Naming ``field``, each file and what differs (or why a file cannot be read).
    """
    from ..errors import InputError
    from .reader import RecordingError, metadata

    seen = {}
    for i in paths:
        if not str(i).lower().endswith(".mcap"):
            continue
        try:
            sess = metadata(i).get("session", {})
        except (RecordingError, OSError) as exc:
            raise InputError(f"{field} {i}: {exc}") from None
        seen[str(i)] = tuple(str(sess.get(k, "")) for k in ("participant", "condition", "trial"))
    if len(set(seen.values())) > 1:
        raise InputError(f"{field}: several files are {doing} only as the parts of one trial; these differ in "
                         "participant/condition/trial: " + ", ".join(f"{Path(k).name} {'/'.join(v)}"
                                                                     for k, v in seen.items()))


def trial_files(paths, field: str = "FILE", doing: str = "joined") -> list[Path]:
    """The files of one trial, in part order.

    One file: every part of its trial found beside it (:func:`trial_parts`, as ``ecopilot rec
    info`` finds them; the file alone when it has none). Several: they must be the parts of one
    trial (:func:`check_same_trial`), ordered by part number (:func:`part_number`).
    """
    ps = [Path(p) for p in paths]
    if len(ps) == 1:
        return [q for _k, q in trial_parts(ps[0])] if ps[0].is_file() else ps
    check_same_trial(ps, field, doing)
    return sorted(ps, key=part_number)


def lost_between_parts(files: list[Path]) -> list[dict]:
    """The time without recorder between consecutive parts, from the gap markers of each later part.

    A restarted recorder states, in its part, a gap marker per stream whose last message before
    the restart was in the previous part (``last_log_ns_before`` at or before the metadata
    record ``part``'s ``previous_last_log_ns``). The time lost is the loop stream's marker
    (``vehicle/state``) ``silent_s`` [s]: receive time from its last message in the previous part
    to its first in this one; without such a marker (a part not written by a restart, or no
    loop) the receive time between the two files' messages, said so in ``from``.

    Returns
    -------
    list of dict, one per later part: ``part``, ``path``, ``lost_s`` [s], ``from`` (``"gap marker
    <topic>"`` or ``"file times"``), ``markers`` (the restart's gap markers: topic, missing,
    silent_s).
    """
    from mcap.reader import make_reader

    from .reader import metadata

    out = []
    for a, b in zip(files, files[1:]):
        meta = metadata(b)
        prev_end = int(meta.get("part", {}).get("previous_last_log_ns") or 0)
        markers = [v for k, v in meta.items() if k.startswith("gap_") and prev_end
                   and int(v.get("last_log_ns_before", 0)) <= prev_end]
        loop = [v for v in markers if v.get("topic", "").endswith("/vehicle/state")]
        doc = {"part": part_number(b), "path": str(b),
               "markers": [{"topic": v["topic"], "missing": int(v["missing"]), "silent_s": float(v["silent_s"])}
                           for v in markers]}
        if loop:
            doc.update(lost_s=float(loop[0]["silent_s"]), **{"from": f"gap marker {loop[0]['topic']}"})
        else:
            ends = []
            for p in (a, b):
                with open(p, "rb") as f:
                    st = make_reader(f).get_summary().statistics
                ends.append((st.message_start_time, st.message_end_time))
            doc.update(lost_s=max(0, ends[1][0] - ends[0][1]) / 1e9, **{"from": "file times"})
        out.append(doc)
    return out
