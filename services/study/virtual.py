"""Virtual study: virtual participants driven through a counterbalanced plan, written as recordings.

Every participant ``P01..PNN`` gets driver parameters drawn from :data:`DISTRIBUTION` with a
seeded generator (``numpy.random.default_rng([seed, number])``, so a participant's parameters do
not depend on how many others are drawn):

* ``K_a`` (anticipatory gain, the parameter the study is meant to tell apart):
  ``3.4 * exp(N(0, 0.15))`` clipped to [2.4, 4.6];
* ``K_c`` (compensatory gain): ``15 * exp(N(0, 0.08))``;
* ``tau_p`` (visual delay): uniform in [0.03, 0.07] s;
* remnant (driver noise, N m rms through a 1 Hz low-pass): uniform in [0.15, 0.3] N m.

Each trial of ``plan.order(participant)`` is one in-process closed-loop run
(:mod:`services.simulation.core`, exact delay, cosim scheme: what the distributed services do) on
the built-in circuit, and is written with :class:`services.recorder.writer.RecordingWriter` in
the format a session writes: the ``session`` metadata record of the recorder node (participant,
condition, trial, operator note, rig, software version, configuration and its SHA-256, host,
python, started_ns), the plan attached, ``session/control`` START_TRIAL (with the condition's
resolved settings, as a session sends them) and STOP_TRIAL (also as
``session_control_<seq>`` metadata records, as the recorder node does), then ``road/preview``,
``vehicle/state``, ``driver/input``, ``assist/command``, ``assist/applied`` per step, the file name
from :func:`services.recorder.writer.recording_path`. The effective condition settings go in a
``condition`` metadata record. Assistance: the ``shared_tuned`` law designed for the nominal
driver (one size for all) at ``alpha_ant = alpha_comp = sharing``, or the participant's personal
gains file when the condition says ``gains = "personal"``
(:func:`services.study.personal.resolve_condition`).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import platform
import socket
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import InputError

DISTRIBUTION = {
    "K_a": {"law": "lognormal", "median": 3.4, "sigma": 0.15, "clip": [2.4, 4.6]},
    "K_c": {"law": "lognormal", "median": 15.0, "sigma": 0.08},
    "tau_p": {"law": "uniform", "low": 0.03, "high": 0.07, "unit": "s"},
    "remnant_rms": {"law": "uniform", "low": 0.15, "high": 0.3, "unit": "N m"},
}
RIG = "sim"
SPEED = 18.0
DT = 0.01


def participant_ids(n: int) -> list[str]:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 99:
        raise InputError(f"--participants {n!r} must be an integer in 1..99")
    return [f"P{k:02d}" for k in range(1, n + 1)]


def draw_participant(number: int, seed: int = 0) -> dict[str, float]:
    """Driver parameters of participant ``number`` (1-based) from :data:`DISTRIBUTION`."""
    rng = np.random.default_rng([int(seed), int(number)])
    ka = float(np.clip(3.4 * math.exp(rng.normal(0.0, 0.15)), 2.4, 4.6))
    kc = float(15.0 * math.exp(rng.normal(0.0, 0.08)))
    tau = float(rng.uniform(0.03, 0.07))
    rem = float(rng.uniform(0.15, 0.3))
    return {"K_a": ka, "K_c": kc, "tau_p": tau, "remnant_rms": rem}


def _law(cond, driver_truth, participant: str, study_dir: Path):
    """The assistance law object of a condition for this participant (None: assistance off)."""
    from ..driver.params import NOMINAL
    from ..assistance.laws import make_law
    from .personal import resolve_condition

    import services.assistance.laws  # noqa: F401  (registers the laws)

    settings = resolve_condition(cond, participant, study_dir)
    if not settings["assistance"]:
        return None, settings
    alpha = settings["alpha"]
    if settings.get("gains_file"):
        law = make_law("shared", gains=settings["gains_file"], alpha_ant=alpha, driver=NOMINAL, speed=SPEED,
                       torque_cap=settings["torque_cap"])
    else:
        law = make_law(settings["law"], alpha_ant=alpha, alpha_comp=alpha, driver=NOMINAL, speed=SPEED,
                       torque_cap=settings["torque_cap"])
    return law, settings


def run_trial(driver: dict, cond, participant: str, trial_seed: int, duration: float, study_dir: Path):
    """One closed-loop run; returns ``(SimResult, settings)``."""
    from ..driver.params import DriverParams
    from ..road.tracks import builtin_track
    from ..simulation.core import Scenario, simulate

    dp = DriverParams(K_a=driver["K_a"], K_c=driver["K_c"], tau_p=driver["tau_p"])
    law, settings = _law(cond, driver, participant, study_dir)
    kw: dict[str, Any] = {} if law is None else {"assist": law}
    sc = Scenario(track=builtin_track("circuit"), speed=SPEED, dt=DT, duration=duration, driver=dp,
                  delay="exact", scheme="cosim", remnant_rms=driver["remnant_rms"], seed=trial_seed,
                  torque_cap=settings["torque_cap"], **kw)
    return simulate(sc), settings


def write_recording(res, path_dir: Path, participant: str, cond_name: str, trial: int, settings: dict,
                    plan_path: Path, day: _dt.date, start_ns: int, start_settings=None) -> Path:
    """Write one run as a recording in the session format (see the module doc).

    ``start_settings``: the condition's resolved :class:`services.session.conditions.ConditionSettings`,
    carried by START_TRIAL's ``settings`` as a session sends them (None: left empty).
    """
    from schemas import assist_pb2, driver_pb2, session_pb2, vehicle_pb2
    from services import __version__
    from services.bus import keys
    from services.recorder.writer import RecordingWriter, recording_path

    import hashlib

    path = recording_path(path_dir, participant, cond_name, trial, day)
    cfg = plan_path.read_bytes()
    meta = {"participant": participant, "condition": cond_name, "trial": trial, "operator_note": "virtual study",
            "rig": RIG, "software_version": __version__, "configuration": str(plan_path),
            "configuration_sha256": hashlib.sha256(cfg).hexdigest(), "host": socket.gethostname(),
            "python": platform.python_version(), "started_ns": start_ns}
    w = RecordingWriter(path, metadata=meta)
    try:
        w.attach_file(plan_path)
        w.add_metadata("condition", {k: json.dumps(v) if not isinstance(v, str) else v for k, v in settings.items()})
        s = res.signals
        n = res.steps
        dtns = int(round(DT * 1e9))
        k_pv, k_st, k_dr = keys.road_preview(RIG), keys.vehicle_state(RIG), keys.driver_input(RIG)
        k_cmd, k_ap, k_ctl = keys.assist_command(RIG), keys.assist_applied(RIG), keys.session_control(RIG)
        ctl = session_pb2.SessionControl(participant=participant, condition=cond_name, trial=trial,
                                         operator_note="virtual study")
        ctl.command = session_pb2.SessionControl.START_TRIAL
        if start_settings is not None:
            start_settings.to_message(ctl.settings)
        from services.provenance import software

        sw = software()
        ctl.software_version, ctl.git_commit = sw["software_version"], sw["git_commit"]
        ctl.header.seq, ctl.header.stamp_ns, ctl.header.sender = 1, start_ns, "session"
        w.write(k_ctl, ctl.SerializeToString(), start_ns)
        w.add_metadata("session_control_1", {"command": "START_TRIAL", "participant": participant,
                                             "condition": cond_name, "trial": trial, "operator_note": "virtual study",
                                             "stamp_ns": start_ns, "recv_ns": start_ns})
        pv, st, dr = vehicle_pb2.RoadPreview(), vehicle_pb2.VehicleState(speed=SPEED), driver_pb2.DriverInput()
        cmd, ap = assist_pb2.AssistCommand(), assist_pb2.AssistApplied()
        for m, sender in ((pv, "vehicle"), (st, "vehicle"), (dr, "driver"), (cmd, "assistance"), (ap, "vehicle")):
            m.header.sender = sender
        cols = {k: np.asarray(s[k], float).tolist() for k in (
            "curvature", "s", "slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle",
            "steering_rate", "lateral_offset_cg", "lateral_acceleration", "aligning_torque", "driver_torque",
            "assist_torque", "assist_command", "feedforward_torque", "feedback_torque")}
        t = np.asarray(s["t"], float).tolist()
        batch = []
        for k in range(n):
            ns = start_ns + (k + 1) * dtns
            seq = k + 1
            for m in (pv, st, dr, cmd, ap):
                m.header.seq, m.header.stamp_ns, m.header.sim_time = seq, ns, t[k]
            pv.curvature, pv.s = cols["curvature"][k], cols["s"][k]
            (st.slip_angle, st.yaw_rate, st.heading_error, st.lateral_offset, st.steering_angle,
             st.steering_rate) = (cols["slip_angle"][k], cols["yaw_rate"][k], cols["heading_error"][k],
                                  cols["lateral_offset"][k], cols["steering_angle"][k], cols["steering_rate"][k])
            st.lateral_offset_cg, st.lateral_acceleration = cols["lateral_offset_cg"][k], cols["lateral_acceleration"][k]
            st.aligning_torque, st.s, st.step = cols["aligning_torque"][k], cols["s"][k], k
            dr.torque, dr.angle, dr.rate = cols["driver_torque"][k], cols["steering_angle"][k], cols["steering_rate"][k]
            cmd.torque, cmd.feedforward_torque, cmd.feedback_torque = (cols["assist_command"][k],
                                                                       cols["feedforward_torque"][k],
                                                                       cols["feedback_torque"][k])
            cmd.step = k
            ap.torque, ap.requested_torque, ap.step = cols["assist_torque"][k], cols["assist_command"][k], k
            batch += [(k_pv, pv.SerializeToString(), ns), (k_st, st.SerializeToString(), ns),
                      (k_dr, dr.SerializeToString(), ns + 1000), (k_cmd, cmd.SerializeToString(), ns + 2000),
                      (k_ap, ap.SerializeToString(), ns + 3000)]
            if len(batch) >= 5000:
                w.write_batch(batch)
                batch = []
        w.write_batch(batch)
        end_ns = start_ns + (n + 1) * dtns + 5000
        ctl.command, ctl.operator_note = session_pb2.SessionControl.STOP_TRIAL, "ended by duration"
        ctl.ClearField("settings")
        ctl.header.seq, ctl.header.stamp_ns = 2, end_ns
        w.write(k_ctl, ctl.SerializeToString(), end_ns)
        w.add_metadata("session_control_2", {"command": "STOP_TRIAL", "participant": participant,
                                             "condition": cond_name, "trial": trial,
                                             "operator_note": "ended by duration", "stamp_ns": end_ns,
                                             "recv_ns": end_ns})
        w.close({"stopped_by": "virtual study"})
    except BaseException:
        if not w.closed:
            w.close({"stopped_by": "error"})
        path.unlink(missing_ok=True)
        raise
    return path


def simulate_study(plan_path: str | Path, participants: int, out: str | Path, *, seed: int = 0,
                   trial_duration: float | None = None, practice_duration: float | None = None,
                   only: list[str] | None = None, echo: Callable[[str], None] | None = None) -> dict:
    """Run ``participants`` virtual participants through the plan; write recordings under ``out``.

    Returns the manifest (also ``out/virtual_study.json``): the distribution, every participant's
    true parameters, every recording path and its condition settings, wall time.
    """
    from ..session.plan import load_plan

    plan = load_plan(plan_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ids = participant_ids(participants)
    if only:
        bad = [p for p in only if p not in ids]
        if bad:
            raise InputError(f"--only: {', '.join(bad)} not among {ids[0]}..{ids[-1]}")
    for name, v in (("--trial-duration", trial_duration), ("--practice-duration", practice_duration)):
        if v is not None and not (math.isfinite(v) and v >= 10.0):
            raise InputError(f"{name} {v!r} must be >= 10 s")
    t0 = time.perf_counter()
    manifest_path = out / "virtual_study.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest.update({"kind": "ecopilot.study.virtual", "version": 1, "plan": str(plan_path), "seed": seed,
                     "distribution": DISTRIBUTION, "varied_parameter": "K_a", "speed": SPEED, "dt": DT,
                     "track": "circuit"})
    parts = manifest.setdefault("participants", {})
    recs = manifest.setdefault("recordings", [])
    day = _dt.date(2026, 12, 15)
    base_ns = int(_dt.datetime(2026, 12, 15, 9, 0, tzinfo=_dt.timezone.utc).timestamp() * 1e9)
    for pid in ids:
        if only and pid not in only:
            continue
        num = int(pid[1:])
        drv = draw_participant(num, seed)
        parts[pid] = drv
        for tr in plan.order(pid):
            dur = tr.duration
            if tr.practice and practice_duration is not None:
                dur = practice_duration
            elif not tr.practice and trial_duration is not None:
                dur = trial_duration
            res, settings = run_trial(drv, tr.condition, pid, seed * 100000 + num * 100 + tr.index, dur, out)
            start = base_ns + num * 3_600_000_000_000 + tr.index * 600_000_000_000
            start_settings = tr.condition.settings.resolved(Path(plan.source).resolve().parent, participant=pid,
                                                            study_dir=out, where=f"condition {tr.condition.name}")
            p = write_recording(res, out, pid, tr.condition.name, tr.index, settings, Path(plan_path), day, start,
                                start_settings)
            recs.append({"path": str(p.relative_to(out)), "participant": pid, "condition": tr.condition.name,
                         "trial": tr.index, "practice": tr.practice, "settings": settings})
            if echo:
                echo(f"{p}  ({res.steps} steps)")
    manifest["wall_s"] = time.perf_counter() - t0
    manifest_path.write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def compare_designs(driver: dict, gains_file: str, alpha: float = 0.5, duration: float = 120.0,
                    seed: int = 7) -> dict:
    """Simulate a (virtual) participant's true driver with the one-size and the personal design.

    Returns ``{"one_size": indicators, "personal": indicators}`` (T_cont, P_m, P_c, max and mean
    |y_CG|), same track, remnant and seed for both.
    """
    from ..driver.params import NOMINAL, DriverParams
    from ..road.tracks import builtin_track
    from ..simulation.core import Scenario, simulate
    from ..assistance.laws import make_law

    import services.assistance.laws  # noqa: F401

    dp = DriverParams(K_a=driver["K_a"], K_c=driver["K_c"], tau_p=driver["tau_p"])
    laws = {"one_size": make_law("shared_tuned", alpha_ant=alpha, alpha_comp=alpha, driver=NOMINAL, speed=SPEED),
            "personal": make_law("shared", gains=gains_file, alpha_ant=alpha, driver=NOMINAL, speed=SPEED)}
    out = {}
    for name, law in laws.items():
        r = simulate(Scenario(track=builtin_track("circuit"), speed=SPEED, dt=DT, duration=duration, driver=dp,
                              assist=law, delay="exact", scheme="cosim", remnant_rms=driver["remnant_rms"],
                              seed=seed))
        ind = r.indicators()
        out[name] = {k: float(ind[k]) for k in ("T_cont", "T_cont_deadband", "P_m", "P_c", "lateral_error_max_m",
                                                "lateral_error_mean_m")}
    a, b = out["one_size"], out["personal"]
    better = (b["T_cont"] < a["T_cont"] or b["P_m"] > a["P_m"])
    no_worse = b["lateral_error_max_m"] <= a["lateral_error_max_m"] * 1.0 + 1e-9
    out["personal_better"] = bool(better and no_worse)
    return out
