"""The lab path end to end, in real time, as a lab runs it (issue 11).

``ecopilot up --profile deploy/lab.toml`` (router, rig recorder, metrics, live view, assistance live,
UDP adapter: the shipped profile, only ports, folders and rate changed), the simulator stand-in
``ecopilot labsim`` driving the built-in circuit (curving nearly everywhere, so every trial
excites the driver; LIVIC's long straights leave a short trial's validation part unexcited) with
virtual participant P01, and ``ecopilot session
--next`` for the example plan, non-interactively. What a study needs from it:

* the manual trial's torque at the simulator (labsim's own log) is exactly 0.000 N m for every sample;
* P_m (from the recordings, ``ecopilot metrics``) rises with the sharing level 25 < 50 < 75;
* every recording re-identifies with ``ecopilot identify FILE --trial --order 4``: FIT >= 85 % on the
  driver torque (an assisted trial's with the applied assistance torque as a second input, the
  default ``--assist-torque auto``), and the poles its data determine within 10 % of the same
  participant identified in process: the manual trial against labsim's core driving alone in
  lockstep, an assisted one against the lockstep twin of this loop under the same condition
  (:mod:`services.labsim.twin`); the driver loop's complex pair within 10 % in every trial, the
  undetermined poles within 10 % or their own 3 sd. Every trial starts from the scenario's start
  (the operator's reset, SIGUSR1), as a lab runs trials on the same road;
* at 1 kHz: zero uncounted drops (published + counted dropped == sent by the simulator), identify
  succeeds, and Ctrl-C to the session's process group leaves STOP_TRIAL in the file.

Readiness comes from the other processes (launcher's "services up", the simulator's datagrams
answered, files written), never from fixed sleeps.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _proc import Lines, env, free_port, free_udp_port, wait_for

REPO = Path(__file__).resolve().parents[1]
TRACK = "circuit"
PARTICIPANT = REPO / "deploy" / "participants" / "P01.toml"
SPEED = 18.0
#: The manual trial's length [s]: 45 s leave the driver loop's slow real pole 4-39 % off even in
#: process (lockstep, 45 s windows); 90 s bring it and the complex pair within 10 %.
MANUAL_TRIAL_S = 90.0
#: The assisted trials' length [s], the manual one's: a FIT on the validation part (the last 30 %)
#: of a 60 s trial depends on which bends fall in its 18 s (the manual trial's 60 s windows gave
#: 80.8-96.2 % on the same recording), and the exclusions (driver overrides, limits) shorten it.
ASSISTED_TRIAL_S = 90.0
#: The example plan's sharing levels (deploy/plans/example.toml).
SHARING = {"shared25": 0.25, "shared50": 0.5, "shared75": 0.75}

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def lab_profile(tmp: Path, rate: float) -> tuple[Path, int]:
    """deploy/lab.toml with this run's ports, folders and rate; everything else as shipped."""
    text = (REPO / "deploy" / "lab.toml").read_text()
    port, udp, ws = free_port(), free_udp_port(), free_port()
    subs = [
        ('rig = "lab"', 'rig = "e2e"'),
        ('log_dir = "out/logs"', f'log_dir = "{tmp / "logs"}"'),
        ('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]'),
        ('"--out", "recordings/lab"', f'"--out", "{tmp / "rig"}"'),
        ('"--port", "8765"', f'"--port", "{ws}"'),
        ("dt = 0.001", f"dt = {1.0 / rate!r}"),
        ("rate = 1000.0 ", f"rate = {rate!r} "),
        # the profile's own advice for the rate: 3 command periods at least (40 ms at 100 Hz)
        ("assist_timeout = 0.020 ", f"assist_timeout = {max(0.020, round(4.0 / rate, 3))!r} "),
        ('udp_listen = "127.0.0.1:8192"', f'udp_listen = "127.0.0.1:{udp}"'),
        ('channel_map = "deploy/udp_channels.toml"', f'channel_map = "{REPO / "deploy" / "udp_channels.toml"}"'),
        ('plan = "deploy/plans/example.toml"', f'plan = "{REPO / "deploy" / "plans" / "example.toml"}"'),
        ('out = "recordings"', f'out = "{tmp / "rec"}"'),
    ]
    for a, b in subs:
        assert a in text, f"deploy/lab.toml no longer has {a!r}: update this test's substitutions"
        text = text.replace(a, b, 1)
    p = tmp / "lab.toml"
    p.write_text(text)
    return p, udp


class Rig:
    """``ecopilot up`` on the lab profile plus labsim, started and stopped by the test."""

    def __init__(self, tmp: Path, rate: float):
        self.tmp, self.rate = tmp, rate
        self.profile, self.udp = lab_profile(tmp, rate)
        self.log = tmp / "labsim.csv"
        self.summary = tmp / "labsim.json"
        self.up = self.sim = None
        self.resets = 0

    def __enter__(self):
        try:
            return self._start()
        except BaseException:
            self.__exit__(None, None, None)   # a failed start leaves no process behind
            raise

    def _start(self):
        self.up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--profile", str(self.profile)],
                                   stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=REPO,
                                   env=env(), start_new_session=True)
        self.up_lines = Lines(self.up.stderr)
        self.up_lines.wait(r"services up", 180, self.up)
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "labsim", "--adapter", f"127.0.0.1:{self.udp}",
             "--track", TRACK, "--speed", str(SPEED), "--rate", str(self.rate), "--participant",
             str(PARTICIPANT), "--log", str(self.log), "--summary", str(self.summary)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env(),
            start_new_session=True)
        self.sim_lines = Lines(self.sim.stdout)
        self.sim_lines.wait(r"labsim ready", 60, self.sim)
        # the adapter answers the simulator (the assistance at rest commands exactly zero)
        wait_for(lambda: any(0.0 <= float(r["rx_age"]) < 0.05 for r in self.rows()[-50:]),
              60, "torque datagrams from the adapter at the simulator")
        return self

    def reset_scenario(self) -> None:
        """The operator restarts the scenario (SIGUSR1: the lap restarts at s = 0, the datagram
        sequence goes on); the simulator says it took effect, and its log shows the new lap."""
        self.resets += 1
        seq = int(self.rows()[-1]["seq"])
        self.sim.send_signal(signal.SIGUSR1)
        self.sim_lines.wait(rf"labsim scenario reset {self.resets} at t_sim", 30, self.sim)
        wait_for(lambda: any(int(r["seq"]) > seq and float(r["s"]) < 5.0 for r in self.rows()[-200:]),
                 30, "the simulator's lap restarted after SIGUSR1")

    def rows(self) -> list[dict]:
        if not self.log.exists():
            return []
        with open(self.log, newline="") as f:
            rows = list(csv.DictReader(f))
        return rows[:-1]  # the last line may be half written

    def session(self, participant: str, duration: float, **kw) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "services.cli", "session", "--participant", participant,
                               "--next", "--profile", str(self.profile), "--duration", str(duration)],
                              capture_output=True, text=True, timeout=duration + 180, cwd=REPO, env=env(),
                              stdin=subprocess.DEVNULL, **kw)

    def __exit__(self, *exc):
        for p in (self.sim, self.up):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        return False


def _progress(tmp: Path, participant: str) -> dict:
    (p,) = (tmp / "rec").glob(f"{participant}_*progress.json")
    return json.loads(p.read_text())


def _cli_json(args: list[str], out: Path, ok=(0,)) -> dict:
    r = subprocess.run([sys.executable, "-m", "services.cli", *args, "--json", str(out)], capture_output=True,
                       text=True, timeout=600, cwd=REPO, env=env())
    assert r.returncode in ok, f"{args}: rc {r.returncode}\n{r.stdout}\n{r.stderr}"
    return json.loads(out.read_text())


def _identify(path: Path, out: Path, ok=(0,)) -> dict:
    return _cli_json(["identify", str(path), "--trial", "--order", "4", "--quiet"], out, ok=ok)


def _reference_poles(rate: float, duration: float) -> np.ndarray:
    """P01 on the circuit identified from labsim's own core run in lockstep (no clock, no bus)."""
    from services.identification.dataset import from_arrays
    from services.identification.oe import identify_dataset
    from services.labsim.core import LabSimCore, Participant, run_offline
    from services.road.tracks import get_track

    core = LabSimCore(get_track(TRACK), speed=SPEED, dt=1.0 / rate, participant=Participant.from_toml(PARTICIPANT))
    n = int(duration * rate)
    a = run_offline(core, n)
    outs = {k: a[k] for k in ("driver_torque", "slip_angle", "yaw_rate", "heading_error", "lateral_offset",
                              "steering_angle")}
    ds = from_arrays(a["t"], a["curvature"], outs)
    return np.sort_complex(identify_dataset(ds, order=4).poles)


def _reference_poles_assisted(sharing: float, rate: float, duration: float) -> np.ndarray:
    """P01 under the same condition in the lockstep twin of this loop (labsim's core, the
    assistance core, the adapter's supervisor: :func:`services.labsim.twin.lab_twin`), from the
    scenario's start, identified as ``ecopilot identify`` does an assisted trial (the applied
    assistance torque a second input)."""
    from services.identification.dataset import from_arrays
    from services.identification.oe import identify_dataset
    from services.labsim.twin import TWIN_OUTPUTS, lab_twin

    a = lab_twin(sharing, duration=duration, rate=rate)
    ds = from_arrays(a["t"], a["curvature"], {k: a[k] for k in TWIN_OUTPUTS}, inputs={"assist_torque": a["assist_torque"]})
    return np.sort_complex(identify_dataset(ds, order=4).poles)


def _poles(doc: dict) -> np.ndarray:
    return np.sort_complex(np.array([complex(*p) if isinstance(p, list) else complex(p) for p in doc["poles"]]))


def _poles_sd(doc: dict) -> tuple[np.ndarray, np.ndarray]:
    """The identified poles in :func:`_poles`'s order and 3 of their standard deviations, relative."""
    p = np.array([complex(*x) if isinstance(x, list) else complex(x) for x in doc["poles"]])
    sd = np.asarray(doc["pole_sd"], dtype=float).reshape(-1, 2)
    o = np.lexsort((p.imag, p.real))   # np.sort_complex's order
    p, sd = p[o], sd[o]
    return p, 3.0 * np.hypot(sd[:, 0], sd[:, 1]) / np.abs(p)


def _trial_torques(rows: list[dict], t_a: float, t_b: float) -> list[float]:
    return [float(r["assist_torque"]) for r in rows if t_a <= float(r["t_mono"]) <= t_b]


@pytest.mark.lab
def test_example_plan_in_real_time_conditions_apply_and_every_trial_reidentifies(tmp_path):
    from services.session.plan import load_plan

    trial_s, manual_s = ASSISTED_TRIAL_S, MANUAL_TRIAL_S
    order = load_plan(REPO / "deploy" / "plans" / "example.toml").order("P01")
    with Rig(tmp_path, rate=100.0) as rig:
        # practice trials first (the plan's), then the four conditions in P01's counterbalanced order
        windows = {}
        for i, tr in enumerate(order):
            # every trial drives the same road from the scenario's start, as a lab runs trials:
            # a FIT on the last 30 % of a trial depends on the road there (a gentle stretch of
            # the circuit gives 40-65 % in process, lockstep twin of this loop, 90 s windows)
            rig.reset_scenario()
            t_a = time.monotonic()
            dur = 5.0 if tr.practice else (manual_s if tr.condition.name == "manual" else trial_s)
            r = rig.session("P01", duration=dur)   # the two practice trials short
            t_b = time.monotonic()
            assert r.returncode == 0, r.stdout + r.stderr
            trial = _progress(tmp_path, "P01")["trials"][-1]
            windows[trial["trial"]] = (trial, t_a, t_b, r.stdout)
        rows = rig.rows()
    prog = _progress(tmp_path, "P01")
    done = [(e["condition"], e["status"]) for e in prog["trials"]]
    conditions = [c for c, _ in done]
    assert sorted(set(conditions) - {"manual"}) == ["shared25", "shared50", "shared75"], done
    assert all(s == "done" for _, s in done), done

    # the torque at the simulator: exactly zero in every manual trial (practice included), bounded always
    for trial, t_a, t_b, out in windows.values():
        tq = _trial_torques(rows, t_a, t_b)
        dur = 5.0 if trial["practice"] else (manual_s if trial["condition"] == "manual" else trial_s)
        assert len(tq) > 0.8 * 100 * dur, (trial, len(tq))
        if trial["condition"] == "manual":
            assert all(x == 0.0 for x in tq), (trial, max(map(abs, tq)))
        else:
            assert max(map(abs, tq)) > 0.05, trial
    assert all(abs(float(r["assist_torque"])) <= 3.0 for r in rows)
    # the operator sees live indicators in every trial after its first windows (a status line
    # with a window's time span; labsim's step counter runs on across trials)
    for trial, t_a, t_b, out in windows.values():
        if not trial["practice"]:
            assert re.search(r"\] +[\d.]+/\d+ s  T_co .*\[\d+-\d+ s\]", out), (trial, out[-2000:])

    # sharing indicators from the recordings, and re-identification of every recording
    ref = _reference_poles(100.0, 180.0)
    pm, report, fits, pole_err = {}, {}, {}, {}
    for trial, *_ in windows.values():
        if trial["practice"]:
            continue
        path = Path(trial["path"])
        m = _cli_json(["metrics", str(path)], tmp_path / f"m{trial['trial']}.json")
        info = _cli_json(["rec", "info", str(path)], tmp_path / f"info{trial['trial']}.json")
        ident = _identify(path, tmp_path / f"i{trial['trial']}.json", ok=(0, 3))
        fit = ident["outputs"]["driver_torque"]["fit_percent"] if not ident.get("refused") else None
        fits[trial["trial"]] = fit
        report[trial["trial"]] = {"condition": trial["condition"], "fit_driver_torque": fit,
                                  "P_m": m["indicators"].get("P_m"), "refused": ident.get("reasons"),
                                  "safety": info["safety_events"]["by_kind"],
                                  "excluded_s": (ident.get("provenance") or {}).get("window", {}).get("excluded")}
        if trial["condition"].startswith("shared"):
            pm[trial["condition"]] = m["indicators"]["P_m"]
        report[trial["trial"]]["inputs"] = ident.get("inputs")
        if fit is not None:
            poles, rel3sd = _poles_sd(ident)
            # the in-process reference of the same condition: the driver alone for the manual
            # trial, the twin of the loop under the trial's sharing level for an assisted one
            r = ref if trial["condition"] == "manual" else _reference_poles_assisted(
                SHARING[trial["condition"]], 100.0, ASSISTED_TRIAL_S)
            pole_err[trial["trial"]] = (np.abs(poles - r) / np.abs(r), rel3sd, np.abs(poles.imag) > 1e-9)
            report[trial["trial"]]["pole_errors_vs_driver_alone_pct"] = [
                round(100 * e, 1) for e in np.abs(poles - ref) / np.abs(ref)]
            report[trial["trial"]]["pole_errors_pct"] = [round(100 * e, 1) for e in pole_err[trial["trial"]][0]]
            report[trial["trial"]]["pole_3sd_pct"] = [round(100 * e, 1) for e in rel3sd]
    print("\n", json.dumps(report, indent=1, default=str))
    # every recording re-identifies (order 4, not refused) with FIT >= 85 % on the driver torque;
    # an assisted trial's with the assistance torque as a second input (from the curvature alone
    # an order-4 model explains 77-80 % at 75 %: the driver answers the assistance too)
    assert all(f is not None for f in fits.values()), report
    assert all(f >= 85.0 for f in fits.values()), report
    assert all(report[t]["inputs"] == (["curvature"] if report[t]["condition"] == "manual"
                                       else ["curvature", "assist_torque"]) for t in fits), report
    # the poles the trial's data determine (3 sd below 10 %: the driver loop's complex pair and
    # its slow real pole from 90 s) within 10 % of the in-process reference of the same
    # condition (an assisted trial's curvature channel estimates the driver alone's loop, with
    # the closed-loop bias the twin shows: the slow pole up to ~10 % at 75 %, reported as
    # pole_errors_vs_driver_alone_pct); the fast real pole (-7.4 rad/s) is not determined by
    # curvature excitation even in process (3 sd 45-100 % over 90 s windows of the lockstep run,
    # errors up to 23 %): within 10 % or its own 3 sd
    assert len(pole_err) == len(fits), report
    for err, rel3sd, pair in pole_err.values():
        determined = rel3sd < 0.10
        assert np.all(err[determined] <= 0.10), report
        assert np.all(err <= np.maximum(0.10, rel3sd)), report
        # never vacuous: the driver loop's complex pair within 10 % in every trial, whatever its sd
        assert pair.sum() == 2 and np.all(err[pair] <= 0.10), report
    assert pm["shared25"] < pm["shared50"] < pm["shared75"], pm


@pytest.mark.lab   # 2.5 minutes in this session's clean-clone rehearsal: out of the 15-minute CI gate, in make test-lab
def test_one_khz_trial_no_uncounted_drop_identifies_and_ctrl_c_keeps_stop_trial(tmp_path):
    from services.recorder.reader import iter_messages

    with Rig(tmp_path, rate=1000.0) as rig:
        # the plan's first practice trial (manual), from the scenario's start (where a trial ends
        # on the circuit decides its validation FIT), stopped by Ctrl-C after 55 s of driving
        rig.reset_scenario()
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "session", "--participant", "P02", "--next",
                                 "--profile", str(rig.profile), "--duration", "120"], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env(),
                                stdin=subprocess.DEVNULL, start_new_session=True)
        lines = Lines(proc.stdout)
        lines.wait(r"condition \S+, assistance", 120, proc)
        n0 = len(rig.rows())
        wait_for(lambda: len(rig.rows()) > n0 + 55_000, 240, "55 s of driving at the simulator")
        os.killpg(proc.pid, signal.SIGINT)          # the terminal's Ctrl-C: every process of the group
        rc = proc.wait(60)
        assert rc == 128 + signal.SIGINT, lines.text()
        assert "STOP_TRIAL recorded" in lines.text(), lines.text()
    summary = json.loads(rig.summary.read_text())
    trial = _progress(tmp_path, "P02")["trials"][-1]
    assert trial["status"] == "interrupted", trial
    path = Path(trial["path"])
    cmds = [r.message.command for r in iter_messages(path) if r.topic.endswith("session/control")]
    from schemas import session_pb2

    assert session_pb2.SessionControl.STOP_TRIAL in cmds, cmds
    # every datagram the simulator sent was published or counted dropped (adapter health, recorded)
    info = _cli_json(["rec", "info", str(path)], tmp_path / "info.json")
    ident = _identify(path, tmp_path / "ident.json")
    fit = ident["outputs"]["driver_torque"]["fit_percent"]
    print(f"\n1 kHz: labsim sent {summary.get('sent')}, late {summary.get('late_steps')}; "
          f"drop counters {info.get('drop_counters')}; FIT driver torque {fit:.1f} %")
    assert fit >= 85.0
    # the rig recorder (started before the simulator, stopped last) holds every published driver
    # input and the adapter's last health, whose ``dropped`` counts what was not published
    (rig_file,) = (tmp_path / "rig").rglob("*.mcap")
    published, dropped = 0, None
    for r in iter_messages(rig_file):
        if r.topic.endswith("driver/input"):
            published += 1
        elif r.topic.endswith("health/udp-adapter"):
            dropped = r.message.dropped
    print(f"1 kHz rig recording: published {published} + dropped {dropped} vs sent {summary['sent']}")
    assert dropped is not None and published + dropped == summary["sent"], (published, dropped, summary)
