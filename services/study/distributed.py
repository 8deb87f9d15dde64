"""Virtual study, distributed path: each virtual participant driven through the real processes.

``ecopilot study simulate --plan PLAN --participants N --out DIR --distributed [--rate HZ]``

For every participant ``P01..PNN`` (the same draw as the in-process path,
:func:`services.study.virtual.draw_participant`, same seed -> same parameters):

1. its drawn parameters are written as the participant TOML labsim reads
   (``DIR/distributed/<P>/<P>.toml``, format ``deploy/participants/README.md``: ``[driver]`` K_a,
   K_c, tau_p, the other driver fields nominal; ``[remnant]`` rms, cut-off 1 Hz as in process,
   seed ``seed * 100000 + number * 100``: one remnant stream over the participant's trials, where
   the in-process path seeds each trial ``... + trial``);
2. the lab profile is started (``ecopilot up`` on a copy of ``deploy/lab.toml``,
   ``DIR/distributed/<P>/lab.toml``: free router/UDP/websocket ports, the rig recorder and the logs
   under ``DIR/distributed/<P>/``, ``[session] out = DIR`` and the plan, ``dt`` and ``[adapter]
   rate`` at ``--rate``, ``assist_timeout`` 4 command periods (the profile's own advice), and a
   ``[virtual_participant]`` table: the participant file, its SHA-256 and the drawn parameters;
   the session attaches the profile to every recording, so each recording says who drove it),
   then ``ecopilot labsim`` with that participant on the built-in circuit at 18 m/s (what the
   in-process path drives), ready when the adapter's torque datagrams reach labsim;
3. ``ecopilot session --participant P --next --duration S`` runs every remaining trial of the
   participant's counterbalanced order, non-interactively (stdin closed); a trial the session
   marks invalid (exit 3) is run once more, then the study stops with the reason;
4. everything started is stopped (labsim, then the launcher, which stops its services), also on
   Ctrl-C / SIGTERM (the running session gets SIGINT first: STOP_TRIAL recorded, file finished)
   and on any failure: nothing is left running.

The recordings land where the in-process path puts them (``DIR/<P>/<date>_<P>_<condition>_tNN.mcap``,
:func:`services.recorder.writer.recording_path`, written by the session's recorder), with the
session's ``<stem>.trial.json`` and the participant's progress file next to them. The session
runner's progress makes the run resumable: a participant's done trials are not run again.
``DIR/virtual_study.json`` is the manifest as in process (``mode = "distributed"``, the rate, the
participant files). Progress per trial with an ETA goes to ``echo``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from ..errors import EcopilotError, InputError
from .virtual import DISTRIBUTION, SPEED, draw_participant, participant_ids

REPO = Path(__file__).resolve().parents[2]
TRACK = "circuit"
RATE_MIN, RATE_MAX = 100.0, 1000.0
MIN_DURATION_S = 1.0
#: extra seconds a session may take beyond its duration (start, handshake, summary, stop)
SESSION_SLACK_S = 180.0
READY_TIMEOUT_S = 180.0
STOP_TIMEOUT_S = 30.0
#: times a trial is run when the session marks it invalid (exit 3)
ATTEMPTS = 2
EXIT_INVALID = 3


class StudyRunError(EcopilotError):
    """A process of the distributed study failed (the message names it and the last lines of its log)."""


def remnant_seed(number: int, seed: int = 0) -> int:
    """labsim's remnant seed of participant ``number`` (the in-process trial seeds minus the trial)."""
    return int(seed) * 100000 + int(number) * 100


def participant_toml(pid: str, driver: dict[str, float], seed: int = 0) -> str:
    """The participant file labsim reads (``services.labsim.core.Participant.from_toml``) of a draw.

    Parameters
    ----------
    pid : participant code, e.g. ``"P03"``.
    driver : the draw of :func:`services.study.virtual.draw_participant`: ``K_a`` [-], ``K_c``
        [m/s], ``tau_p`` [s], ``remnant_rms`` [N m].
    seed : the study seed (the remnant seed is :func:`remnant_seed`).

    Floats are written with ``repr`` (shortest round-trip form): the file reads back bit for bit.
    """
    num = int(pid[1:])
    for k in ("K_a", "K_c", "tau_p", "remnant_rms"):
        v = driver[k]
        if not (isinstance(v, float) and math.isfinite(v)):
            raise InputError(f"participant {pid}: {k} = {v!r} is not a finite number")
    return (f"# Virtual participant {pid} of a virtual study (ecopilot study simulate --distributed, seed {seed}):\n"
            f"# parameters drawn by services.study.virtual.draw_participant; other driver fields nominal.\n"
            f'participant = "{pid}"\n'
            f'description = "virtual study draw, seed {seed}"\n\n'
            f"[driver]\nK_a = {driver['K_a']!r}\nK_c = {driver['K_c']!r}\ntau_p = {driver['tau_p']!r}\n\n"
            f"[remnant]\nrms = {driver['remnant_rms']!r}\ncutoff_hz = 1.0\nseed = {remnant_seed(num, seed)}\n")


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as so:
        so.bind(("127.0.0.1", 0))
        return so.getsockname()[1]


def lab_profile_text(template: str, *, work: Path, out: Path, plan: Path, rate: float, router_port: int,
                     udp_port: int, ws_port: int, participant_file: Path, pid: str, driver: dict) -> str:
    """``deploy/lab.toml`` with this run's ports, folders, plan and rate; everything else as shipped.

    Raises
    ------
    StudyRunError
        The template no longer has a line this substitutes (names it).
    """
    subs = [
        ('log_dir = "out/logs"', f'log_dir = "{work / "logs"}"'),
        ('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{router_port}"]'),
        ('"--out", "recordings/lab"', f'"--out", "{work / "rig"}"'),
        ('"--port", "8765"', f'"--port", "{ws_port}"'),
        ("dt = 0.001", f"dt = {1.0 / rate!r}"),
        ("rate = 1000.0 ", f"rate = {rate!r} "),
        # the profile's advice: at least 3 periods of the assistance's commands (4 here)
        ("assist_timeout = 0.020 ", f"assist_timeout = {max(0.020, round(4.0 / rate, 3))!r} "),
        ('udp_listen = "127.0.0.1:8192"', f'udp_listen = "127.0.0.1:{udp_port}"'),
        ('channel_map = "deploy/udp_channels.toml"', f'channel_map = "{REPO / "deploy" / "udp_channels.toml"}"'),
        ('plan = "deploy/plans/example.toml"', f'plan = "{plan}"'),
        ('out = "recordings"', f'out = "{out}"'),
    ]
    text = template
    for a, b in subs:
        if a not in text:
            raise StudyRunError(f"deploy/lab.toml no longer has {a!r}: the distributed study cannot adapt it")
        text = text.replace(a, b, 1)
    sha = hashlib.sha256(participant_file.read_bytes()).hexdigest()
    vp = (f"\n# Who drives (ecopilot study simulate --distributed): labsim reads the participant file;\n"
          f"# this profile is attached to every recording of the participant.\n"
          f'[virtual_participant]\nparticipant = "{pid}"\nfile = "{participant_file}"\nsha256 = "{sha}"\n'
          + "".join(f"{k} = {driver[k]!r}\n" for k in ("K_a", "K_c", "tau_p", "remnant_rms"))
          + f'track = "{TRACK}"\nspeed = {SPEED!r}\nrate = {rate!r}\n')
    return f"# Generated by ecopilot study simulate --distributed from {REPO / 'deploy' / 'lab.toml'}\n" + text + vp


def _env() -> dict[str, str]:
    pp = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": str(REPO) + (os.pathsep + pp if pp else "")}


def _tail(path: Path, n: int = 8) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return " | ".join(x.strip() for x in lines[-n:] if x.strip())


def _fmt_s(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class _Proc:
    """A child in its own process session with its output in a log file."""

    def __init__(self, name: str, args: list[str], log: Path) -> None:
        self.name, self.log = name, log
        self._f = open(log, "w", encoding="utf-8")
        try:
            self.p = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=self._f, stderr=subprocess.STDOUT,
                                      cwd=REPO, env=_env(), start_new_session=True)
        except BaseException:
            self._f.close()
            raise

    def alive(self) -> bool:
        return self.p.poll() is None

    def wait_line(self, needle: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if needle in self.log.read_text(errors="replace"):
                return
            if not self.alive():
                raise StudyRunError(f"{self.name} exited with {self.p.returncode} before {needle!r}: {_tail(self.log)}")
            time.sleep(0.05)
        raise StudyRunError(f"{self.name}: no {needle!r} within {timeout:g} s: {_tail(self.log)}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = STOP_TIMEOUT_S) -> int | None:
        """Signal the process, wait for it; its group gets SIGKILL after ``timeout`` s or on a second
        interruption while waiting."""
        try:
            if self.alive():
                try:
                    self.p.send_signal(sig)
                    self.p.wait(timeout)
                except (subprocess.TimeoutExpired, KeyboardInterrupt, _Interrupted):   # late, or a 2nd Ctrl-C
                    try:
                        os.killpg(self.p.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    self.p.wait()
            return self.p.returncode
        finally:
            self._f.close()


class _Interrupted(BaseException):
    """SIGTERM / SIGHUP during the run (SIGINT arrives as KeyboardInterrupt)."""


class LabRig:
    """``ecopilot up`` on the participant's lab profile plus labsim; a context manager that
    leaves nothing running (see the module doc)."""

    def __init__(self, work: Path, profile: Path, udp_port: int, participant_file: Path, rate: float) -> None:
        self.work, self.profile, self.udp, self.participant_file, self.rate = work, profile, udp_port, \
            participant_file, rate
        self.labsim_log = work / "labsim.csv"
        self.up: _Proc | None = None
        self.sim: _Proc | None = None

    def __enter__(self) -> "LabRig":
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def _start(self) -> None:
        py = sys.executable
        self.up = _Proc("ecopilot up", [py, "-m", "services.cli", "up", "--profile", str(self.profile)],
                        self.work / "up.log")
        self.up.wait_line("services up", READY_TIMEOUT_S)
        self.sim = _Proc("labsim", [py, "-m", "services.cli", "labsim", "--adapter", f"127.0.0.1:{self.udp}",
                                    "--map", str(REPO / "deploy" / "udp_channels.toml"), "--track", TRACK,
                                    "--speed", repr(SPEED), "--rate", repr(self.rate),
                                    "--participant", str(self.participant_file), "--log", str(self.labsim_log),
                                    "--summary", str(self.work / "labsim.json")], self.work / "labsim.out")
        self.sim.wait_line("labsim ready", 60.0)
        deadline = time.monotonic() + 60.0
        while not self._answered():      # the adapter answers the simulator (assistance at rest: zero)
            self.check()
            if time.monotonic() > deadline:
                raise StudyRunError(f"no torque datagram from the adapter reached labsim within 60 s: "
                                    f"{_tail(self.work / 'logs' / 'udp-adapter.log')}")
            time.sleep(0.1)

    def _answered(self) -> bool:
        try:
            with open(self.labsim_log, "rb") as f:
                f.seek(0, os.SEEK_END)
                f.seek(max(0, f.tell() - 4000))
                lines = f.read().decode(errors="replace").splitlines()[1:-1]
        except OSError:
            return False
        for ln in lines[-50:]:
            parts = ln.split(",")
            try:
                if len(parts) > 5 and 0.0 <= float(parts[5]) < 0.05:
                    return True
            except ValueError:
                continue
        return False

    def check(self) -> None:
        """Raise when the launcher or labsim has exited."""
        for p in (self.up, self.sim):
            if p is not None and not p.alive():
                raise StudyRunError(f"{p.name} exited with {p.p.returncode}: {_tail(p.log)}")

    def close(self) -> None:
        for p in (self.sim, self.up):
            if p is not None:
                p.stop()


def _session(pid: str, profile: Path, plan: Path, out: Path, duration: float, note: str, log: Path,
             stop_on: Callable[[], None]) -> int:
    """One ``ecopilot session --next``; SIGINT forwarded on interruption (the trial stops in order)."""
    args = [sys.executable, "-m", "services.cli", "session", "--participant", pid, "--next", "--profile",
            str(profile), "--plan", str(plan), "--out", str(out), "--duration", repr(duration), "--note", note]
    proc = _Proc(f"session {pid}", args, log)
    try:
        deadline = time.monotonic() + duration + SESSION_SLACK_S
        while True:
            try:
                return proc.p.wait(0.2)
            except subprocess.TimeoutExpired:
                pass
            stop_on()
            if time.monotonic() > deadline:
                raise StudyRunError(f"session {pid} did not end within {duration + SESSION_SLACK_S:g} s: {_tail(log)}")
    except BaseException:
        proc.stop(signal.SIGINT)
        raise
    finally:
        proc.stop()


def check_options(participants: int, rate: float, trial_duration: float | None,
                  practice_duration: float | None) -> list[str]:
    """Validate the distributed options; returns the participant ids (one-line InputError otherwise)."""
    ids = participant_ids(participants)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not RATE_MIN <= rate <= RATE_MAX:
        raise InputError(f"--rate {rate!r} must be in [{RATE_MIN:g}, {RATE_MAX:g}] Hz")
    for name, v in (("--trial-duration", trial_duration), ("--practice-duration", practice_duration)):
        if v is not None and not (math.isfinite(v) and v >= MIN_DURATION_S):
            raise InputError(f"{name} {v!r} must be >= {MIN_DURATION_S:g} s")
    return ids


def simulate_distributed(plan_path: str | Path, participants: int, out: str | Path, *, seed: int = 0,
                         rate: float = 100.0, trial_duration: float | None = None,
                         practice_duration: float | None = None, only: list[str] | None = None,
                         echo: Callable[[str], None] | None = None) -> dict:
    """Run the virtual participants through the real processes (see the module doc).

    Parameters
    ----------
    plan_path : the experiment plan (TOML).
    participants : N, participants ``P01..PNN`` (1..99).
    out : the study folder (recordings ``out/<P>/...``, manifest ``out/virtual_study.json``).
    seed : the draw's seed (as in process).
    rate : simulator steps per second [Hz], 100..1000 (labsim's range); 100 Hz is the in-process
        sample time.
    trial_duration, practice_duration : override the plan's durations [s] (>= 1 s).
    only : only these participants.
    echo : progress lines (one per trial, with the ETA).

    Returns
    -------
    dict
        The manifest (also ``out/virtual_study.json``).
    """
    from ..session.plan import load_plan
    from ..session.progress import Progress

    pp = Path(plan_path)
    if not pp.is_file():
        raise InputError(f"--plan {str(plan_path)!r}: no such file")
    ids = check_options(participants, rate, trial_duration, practice_duration)
    if only:
        bad = [p for p in only if p not in ids]
        if bad:
            raise InputError(f"--only: {', '.join(bad)} not among {ids[0]}..{ids[-1]}")
    plan = load_plan(pp)
    pp = pp.resolve()
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rate = float(rate)
    template = (REPO / "deploy" / "lab.toml").read_text()
    say = echo or (lambda _m: None)

    def dur_of(tr) -> float:
        if tr.practice and practice_duration is not None:
            return float(practice_duration)
        if not tr.practice and trial_duration is not None:
            return float(trial_duration)
        return float(tr.duration)

    run_ids = [p for p in ids if not only or p in only]
    todo = {pid: [t for t in Progress(out, pid, plan).order if not Progress(out, pid, plan).done(t.index)]
            for pid in run_ids}
    n_total = sum(len(v) for v in todo.values())
    drive_left = sum(dur_of(t) for v in todo.values() for t in v)
    overheads: list[float] = []
    startups: list[float] = []
    manifest_path = out / "virtual_study.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest.update({"kind": "ecopilot.study.virtual", "version": 1, "plan": str(plan_path), "seed": seed,
                     "distribution": DISTRIBUTION, "varied_parameter": "K_a", "speed": SPEED, "dt": 1.0 / rate,
                     "track": TRACK, "mode": "distributed", "rate": rate})
    parts = manifest.setdefault("participants", {})
    files = manifest.setdefault("participant_files", {})
    recs = manifest.setdefault("recordings", [])
    trials_s = manifest.setdefault("trial_wall_s", {})

    def on_term(signum, _frame):
        raise _Interrupted(signal.Signals(signum).name)

    prev = {s: signal.signal(s, on_term) for s in (signal.SIGTERM, signal.SIGHUP)}
    t0 = time.perf_counter()
    done_n = 0
    try:
        for pid in run_ids:
            num = int(pid[1:])
            drv = draw_participant(num, seed)
            parts[pid] = drv
            work = out / "distributed" / pid
            work.mkdir(parents=True, exist_ok=True)
            pfile = work / f"{pid}.toml"
            pfile.write_text(participant_toml(pid, drv, seed))
            files[pid] = str(pfile.relative_to(out))
            if not todo[pid]:
                say(f"{pid}: all {len(plan.order(pid))} trials done already ({Progress(out, pid, plan).path.name})")
                continue
            udp = _free_port(socket.SOCK_DGRAM)
            profile = work / "lab.toml"
            profile.write_text(lab_profile_text(template, work=work, out=out, plan=pp, rate=rate,
                                                router_port=_free_port(), udp_port=udp, ws_port=_free_port(),
                                                participant_file=pfile, pid=pid, driver=drv))
            ts = time.perf_counter()
            say(f"{pid}: starting the lab rig (ecopilot up {profile}, labsim {pfile.name} at {rate:g} Hz)")
            with LabRig(work, profile, udp, pfile, rate) as rig:
                startups.append(time.perf_counter() - ts)
                for tr in list(todo[pid]):
                    dur = dur_of(tr)
                    kind = "practice" if tr.practice else "trial"
                    for attempt in range(1, ATTEMPTS + 1):
                        ta = time.perf_counter()
                        log = work / f"session_t{tr.index:02d}_{attempt}.log"
                        rc = _session(pid, profile, pp, out, dur, "virtual study (distributed)", log, rig.check)
                        wall = time.perf_counter() - ta
                        if rc == 0:
                            break
                        if rc == EXIT_INVALID and attempt < ATTEMPTS:
                            say(f"{pid} trial {tr.index} ({tr.condition.name}) INVALID, running it again: {_tail(log, 3)}")
                            continue
                        raise StudyRunError(f"session {pid} trial {tr.index} ({tr.condition.name}) exited with {rc}: "
                                            f"{_tail(log, 4)}")
                    done_n += 1
                    overheads.append(wall - dur)
                    drive_left -= dur
                    trials_s[f"{pid}/t{tr.index:02d}"] = round(wall, 3)
                    left_p = [p for p in run_ids[run_ids.index(pid) + 1:] if todo[p]]
                    eta = drive_left + (n_total - done_n) * (sum(overheads) / len(overheads)) \
                        + len(left_p) * (sum(startups) / len(startups))
                    say(f"[{done_n}/{n_total}] {pid} {kind} {tr.index} {tr.condition.name}: {dur:g} s driven, "
                        f"{wall:.1f} s wall; elapsed {_fmt_s(time.perf_counter() - t0)}, ETA {_fmt_s(eta)}")
            recs[:] = [r for r in recs if r.get("participant") != pid] + _recordings_of(out, pid, plan)
            manifest["wall_s"] = time.perf_counter() - t0
            manifest_path.write_text(json.dumps(manifest, indent=1) + "\n")
    except KeyboardInterrupt:
        say("interrupted: the running trial was stopped (STOP_TRIAL recorded), the rig stopped")
        raise
    except _Interrupted as exc:
        say(f"{exc}: the running trial was stopped (STOP_TRIAL recorded), the rig stopped")
        raise KeyboardInterrupt from None
    finally:
        for s, h in prev.items():
            signal.signal(s, h)
    manifest["wall_s"] = time.perf_counter() - t0
    manifest["rig_startup_s"] = [round(x, 3) for x in startups]
    manifest_path.write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _recordings_of(out: Path, pid: str, plan) -> list[dict]:
    """The manifest's recordings of one participant, from the session runner's progress file."""
    from ..session.progress import Progress

    prog = Progress(out, pid, plan)
    rows = []
    for e in prog.data.get("trials", []):
        if e.get("status") != "done" or not e.get("path"):
            continue
        p = Path(e["path"])
        settings = None
        tj = p.with_name(p.stem + ".trial.json")
        if tj.is_file():
            settings = json.loads(tj.read_text()).get("settings")
        rows.append({"path": str(p.relative_to(out)) if p.is_relative_to(out) else str(p), "participant": pid,
                     "condition": e.get("condition"), "trial": e.get("trial"), "practice": e.get("practice"),
                     "settings": settings})
    return rows
