"""A participant's progress through a plan (pure core): a small JSON file next to the recordings.

``<out>/<participant>_<plan name>_progress.json``::

    {"kind": "ecopilot.session-progress", "version": 1, "participant": "P07", "plan": "sharing-levels",
     "plan_sha256": "...", "order": ["manual", "manual", "shared50", ...],
     "trials": [{"trial": 1, "condition": "manual", "practice": true, "status": "done", "path": "...",
                 "started_utc": "...", "ended_utc": "...", "ended_by": "duration", "warnings": []}, ...]}

``status`` is ``running`` while a trial runs (written before START_TRIAL, so a session that
crashed leaves ``running`` behind), then ``done``, ``invalid`` (driver input stopped, a restart,
the assistance absent: the trial is run again), or ``interrupted`` (Ctrl-C / SIGTERM before the
end: run again). The next trial is the first of the participant's order without a ``done`` entry.
Writes are atomic (temporary file + rename); a lock file keeps two sessions of one participant apart.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

from ..errors import InputError
from .plan import Plan, Trial

KIND = "ecopilot.session-progress"
VERSION = 1
STATUSES = ("running", "done", "invalid", "interrupted")


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def plan_sha256(plan: Plan) -> str:
    try:
        return hashlib.sha256(Path(plan.source).read_bytes()).hexdigest()
    except OSError:
        return ""


class Progress:
    """Progress of ``participant`` in ``plan``, stored in ``out_dir`` (see module doc)."""

    def __init__(self, out_dir: str | Path, participant: str, plan: Plan) -> None:
        self.plan, self.participant = plan, participant
        safe = re.sub(r"[^A-Za-z0-9_-]+", "-", plan.name).strip("-") or "plan"
        self.path = Path(out_dir) / f"{participant}_{safe}_progress.json"
        self.order = plan.order(participant)
        self.data: dict[str, Any] = {"kind": KIND, "version": VERSION, "participant": participant,
                                     "plan": plan.name, "plan_source": plan.source, "plan_sha256": plan_sha256(plan),
                                     "design_row": plan.row_of(participant) + 1,
                                     "order": [t.condition.name for t in self.order], "trials": []}
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        try:
            d = json.loads(self.path.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"progress file {str(self.path)!r}: unreadable ({exc}); move it away to start over")
        if not isinstance(d, dict) or d.get("kind") != KIND or d.get("version") != VERSION:
            raise InputError(f"progress file {str(self.path)!r}: kind/version must be {KIND!r}/{VERSION}")
        if d.get("participant") != self.participant:
            raise InputError(f"progress file {str(self.path)!r}: participant {d.get('participant')!r}, "
                             f"not {self.participant!r}")
        order = [t.condition.name for t in self.order]
        if d.get("order") != order:
            raise InputError(f"progress file {str(self.path)!r}: recorded order {d.get('order')} differs from the "
                             f"plan's {order} (plan changed?); move the file away or restore the plan")
        if not isinstance(d.get("trials"), list):
            raise InputError(f"progress file {str(self.path)!r}: trials must be a list")
        self.data = d

    # ---- queries ---------------------------------------------------------------------
    def entries(self, index: int) -> list[dict]:
        return [e for e in self.data["trials"] if e.get("trial") == index]

    def done(self, index: int) -> bool:
        return any(e.get("status") == "done" for e in self.entries(index))

    def next_trial(self) -> Trial | None:
        """First trial of the order without a ``done`` entry (None: all done)."""
        return next((t for t in self.order if not self.done(t.index)), None)

    def unfinished(self) -> list[dict]:
        """Entries left ``running`` (a session that crashed or was killed)."""
        return [e for e in self.data["trials"] if e.get("status") == "running"]

    def trial(self, index: int) -> Trial:
        for t in self.order:
            if t.index == index:
                return t
        raise InputError(f"--trial {index}: participant {self.participant} has trials 1..{len(self.order)} "
                         f"in plan {self.plan.name}")

    # ---- updates ---------------------------------------------------------------------
    def begin(self, trial: Trial, path: Path | None, **extra: Any) -> dict:
        for e in self.unfinished():   # left by a crashed session
            e["status"] = "interrupted"
            e.setdefault("warnings", []).append("session ended without finishing this trial (crash or kill)")
        entry = {"trial": trial.index, "condition": trial.condition.name, "practice": trial.practice,
                 "repetition": trial.repetition, "status": "running", "path": str(path) if path else "",
                 "started_utc": utc_now(), "pid": os.getpid(), **extra}
        self.data["trials"].append(entry)
        self.save()
        return entry

    def finish(self, entry: dict, status: str, **extra: Any) -> None:
        if status not in STATUSES:
            raise ValueError(status)
        entry.update(status=status, ended_utc=utc_now(), **extra)
        entry.pop("pid", None)
        self.save()

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(self.data, indent=1) + "\n")
        os.replace(tmp, self.path)

    # ---- one session at a time ----------------------------------------------------------
    def lock(self) -> "ProgressLock":
        return ProgressLock(self.path.with_name(self.path.name + ".lock"))


class ProgressLock:
    """An exclusive lock file holding the pid; a lock of a dead process is taken over."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.held = False

    def __enter__(self) -> "ProgressLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or "0")
                except (OSError, ValueError):
                    pid = 0
                if pid and _alive(pid):
                    raise InputError(f"another session (pid {pid}) runs this participant's trials "
                                     f"(lock {str(self.path)!r})") from None
                self.path.unlink(missing_ok=True)   # stale: its session died
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(str(os.getpid()))
            self.held = True
            return self
        raise InputError(f"cannot take the lock {str(self.path)!r}")

    def __exit__(self, *exc: Any) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


__all__ = ["Progress", "ProgressLock", "KIND", "VERSION"]
