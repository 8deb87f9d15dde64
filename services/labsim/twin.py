"""The lab loop in lockstep, without the bus: a twin of ``deploy/lab.toml`` + ``ecopilot labsim``.

One sample of the lab path, from the cores its processes run:

* labsim's vehicle and virtual participant (:class:`~services.labsim.core.LabSimCore`), sending
  the channel map's curvature preview (10 m and 20 m ahead, ``deploy/udp_channels.toml``);
* the assistance core (:class:`~services.assistance.service_core.AssistCore`) under a plan
  condition (:func:`~services.session.conditions.parse_condition`), generator online on the
  road preview as ``run.assist_source = "live"`` has it;
* the adapter's safety supervisor (:class:`~services.adapters.safety.SafetySupervisor`) with
  the profile's ``[safety]`` table (ISO 11270 limits, overrides, timeouts).

The torque answering the state of sample k is applied over sample k + 1 (the lab path's one sample
of latency at 100 Hz). Used as the in-process reference of the lab e2e and for the assisted
identification figures (:func:`assisted_identification`, ``ecopilot results``).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError

REPO = Path(__file__).resolve().parents[2]
#: The identified outputs the twin records (labsim sends them all).
TWIN_OUTPUTS = ("driver_torque", "slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle")
#: The shipped channel map's preview distances [m].
PREVIEW_DISTANCES = (10.0, 20.0)


def lab_twin(sharing: float, duration: float = 90.0, rate: float = 100.0, track: str = "circuit",
             speed: float = 18.0, participant: str | Path | None = None,
             profile: str | Path | None = None) -> dict[str, np.ndarray]:
    """Run the lab loop in lockstep.

    Parameters
    ----------
    sharing : float
        The plan condition's sharing level in [0, 1]; 0 is a manual condition (assistance off:
        exactly 0 N m).
    duration : float, default 90
        Simulated time [s].
    rate : float, default 100
        Loop rate [Hz] (labsim's step, the profile's ``run.dt``).
    track : str, default "circuit"
        Built-in track name or CSV path.
    speed : float, default 18
        Speed [m/s].
    participant : path, optional
        Participant TOML (default ``deploy/participants/P01.toml``).
    profile : path, optional
        Launch profile (default ``deploy/lab.toml``); its ``run.dt`` is replaced by ``1/rate``.

    Returns
    -------
    dict of str to ndarray, each shape (N,)
        ``t`` [s], ``curvature`` [1/m], ``assist_torque`` (applied at the wheel) [N m] and
        :data:`TWIN_OUTPUTS` (SI units), N = ``duration * rate``.

    Raises
    ------
    InputError
        A sharing level outside [0, 1], a non-positive duration or rate.
    """
    from schemas import vehicle_pb2
    from ..adapters.safety import SafetyConfig, SafetySupervisor
    from ..assistance.service_core import AssistCore
    from ..road.tracks import get_track
    from ..runtime.profile import load_profile
    from ..session.conditions import parse_condition
    from ..tomlio import read_toml
    from .core import LabSimCore, Participant

    if not (0.0 <= sharing <= 1.0):
        raise InputError(f"sharing must be in [0, 1], got {sharing!r}")
    if not (duration > 0 and rate > 0):
        raise InputError(f"duration and rate must be > 0, got {duration!r} s and {rate!r} Hz")
    dt = 1.0 / rate
    src = Path(profile) if profile else REPO / "deploy" / "lab.toml"
    text = src.read_text()
    if "dt = 0.001" not in text:
        raise InputError(f"{src}: no `dt = 0.001` line in [run] for the twin to set the rate")
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "lab.toml"
        p.write_text(text.replace("dt = 0.001", f"dt = {dt!r}", 1))
        prof = load_profile(p)
        # the profile's own advice: assist_timeout >= 3 command periods
        safety = dict(read_toml(p, "profile")["safety"])
        safety["assist_timeout"] = max(float(safety.get("assist_timeout", 0.0)), 4 * dt)
    part = Participant.from_toml(participant or REPO / "deploy" / "participants" / "P01.toml")
    core = LabSimCore(get_track(track), speed=speed, dt=dt, preview_distances=PREVIEW_DISTANCES, participant=part)
    table = {"name": "twin", "assistance": sharing > 0}
    if sharing > 0:
        table["sharing"] = float(sharing)
    ac = AssistCore(prof, cond0=parse_condition(table))
    now = [0.0]
    sup = SafetySupervisor(SafetyConfig.from_mapping(safety), period=dt, clock=lambda: now[0])
    n = int(round(duration * rate))
    out = {k: np.empty(n) for k in ("t", "curvature", "assist_torque") + TWIN_OUTPUTS}
    fields = ("slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle", "steering_rate",
              "lateral_offset_cg", "lateral_acceleration")
    applied = 0.0
    for k in range(n):
        o = core.outputs()
        t = k * dt
        now[0] = t
        pv = vehicle_pb2.RoadPreview(curvature=o["curvature"], preview_distances=list(PREVIEW_DISTANCES),
                                     curvatures_ahead=[o[f"curvature_ahead@{x}"] for x in PREVIEW_DISTANCES],
                                     s=o["s"])
        pv.header.sim_time = t
        ac.on_preview(pv)
        vs = vehicle_pb2.VehicleState(step=k, speed=speed, **{f: o["vehicle." + f] for f in fields})
        vs.header.sim_time = t
        command = ac.step(vs)[0]
        sup.on_driver(o["driver_torque"], t, k)
        sup.on_vehicle(o["vehicle.lateral_acceleration"], t, k)
        out["t"][k], out["curvature"][k], out["assist_torque"][k] = t, o["curvature"], applied
        out["driver_torque"][k], out["steering_angle"][k] = o["driver_torque"], o["angle"]
        for f in TWIN_OUTPUTS[1:5]:
            out[f][k] = o["vehicle." + f]
        core.step(applied)
        sup.on_assist(command, t, k)
        applied = sup.step(t + 0.5 * dt).torque
    return out


def assisted_identification(sharings=(0.25, 0.5, 0.75), duration: float = 90.0, order: int = 4) -> dict:
    """The driver torque of the twin's assisted runs identified from the curvature alone and with
    the applied assistance torque as a second input, against the manual run's poles.

    Parameters
    ----------
    sharings : sequence of float
        Sharing levels of the assisted runs.
    duration : float, default 90
        Each run's length [s] (the lab e2e's trials).
    order : int, default 4
        Model order.

    Returns
    -------
    dict
        ``reference_poles`` (manual run) and per sharing level ``assist_peak_nm``,
        ``fit_curvature_only``, ``fit_with_assist`` (FIT [%] on the driver torque, validation
        part), ``pole_errors_pct`` (curvature channel against the reference, nearest-sorted);
        ``windows_driver_alone``: the driver alone's FIT on windows of ``duration`` starting every
        15 s from the scenario's start (0-180 s) of one run.
    """
    from ..identification.oe import identify

    def fit(run, inputs):
        return identify(run["curvature"], {o: run[o] for o in TWIN_OUTPUTS}, 1.0 / 100.0, order=order,
                        inputs=inputs, covariance=False)

    ref = np.sort_complex(fit(lab_twin(0.0, duration), None).poles)
    rows = []
    for s in sharings:
        run = lab_twin(float(s), duration)
        alone = fit(run, None)
        miso = fit(run, {"assist_torque": run["assist_torque"]})
        p = np.sort_complex(miso.poles)
        rows.append({"sharing": float(s), "assist_peak_nm": float(np.max(np.abs(run["assist_torque"]))),
                     "fit_curvature_only": alone.fit["driver_torque"], "fit_with_assist": miso.fit["driver_torque"],
                     "poles_with_assist": [[z.real, z.imag] for z in p],
                     "pole_errors_pct": [float(100 * abs(a - b) / abs(b)) for a, b in zip(p, ref)]})
    # where a trial of this length starts on the circuit: the driver alone, one long run cut in
    # windows (the FIT is on each window's last 30 %, which falls on a different stretch)
    long = lab_twin(0.0, duration + 180.0)
    windows = []
    for t0 in np.arange(0.0, 180.0 + 1e-9, 15.0):
        sel = (long["t"] >= t0) & (long["t"] < t0 + duration)
        w = identify(long["curvature"][sel], {o: long[o][sel] for o in TWIN_OUTPUTS}, 1.0 / 100.0, order=order,
                     covariance=False)
        windows.append({"start_s": float(t0), "fit_driver_torque": w.fit["driver_torque"]})
    return {"duration_s": duration, "order": order, "participant": "P01", "track": "circuit", "speed": 18.0,
            "reference_poles": [[z.real, z.imag] for z in ref], "runs": rows, "windows_driver_alone": windows}
