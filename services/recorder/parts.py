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
* the new part is ``recording_path(out, participant, condition, trial, part=K+1)``
  (``..._t01_part2.mcap``), with the metadata record ``part`` (number, previous part, its last
  receive time, whether it was recovered).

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
