"""Identification of real-time recordings (issue 11, item 7) and the quality gates.

Recordings are real MCAP files written with the project's recorder writer
(services/recorder/writer.py) from in-process simulations of the virtual driver, with what a
real-time session adds: 1 kHz, receive jitter, short and long gaps, a sim-time restart, samples
after STOP_TRIAL, an e-stop interval. They are read back by mcap's own reader.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from services.cli import main as cli_main
from services.identification.dataset import OUTPUT_NAMES as OUTS, DatasetError, from_arrays, write_csv
from services.identification.recording import read_dataset
from services.identification.oe import identify


# ---------------------------------------------------------------------------------------------
# recordings
# ---------------------------------------------------------------------------------------------
T0_NS = 1_800_000_000_000_000_000
STATE_FIELDS = OUTS[1:]


@dataclass
class Artefacts:
    """What goes wrong in a real-time session (times in seconds of the simulation)."""

    start_trial: float | None = 5.0
    stop_trial: float | None = 100.0
    dropped: list[tuple[float, float]] = field(default_factory=list)   # (from, to): no message
    restart_at: float | None = None       # the publisher's sim_time restarts at 0 here
    restart_outage: float = 0.3           # nothing is received for this long at the restart
    estop: tuple[float, float] | None = None   # EMERGENCY_STOP .. RESUMED; driver torque garbage inside
    after_stop_garbage: bool = True       # after STOP_TRIAL the curvature reads 0 (track reset)
    jitter_s: float = 0.002               # receive latency, uniform in [0, jitter]
    seed: int = 0
    stale: tuple[float, float] | None = None   # STALE_INPUT .. RESUMED of the assistance (supervisor)
    applied: Any = None                   # assist/applied torque per sample [N m] (None: no channel)
    requested: Any = None                 # assist/applied requested torque per sample [N m] (None: = applied)
    instants: list[tuple[float, str]] = field(default_factory=list)   # (t, kind): TORQUE_LIMIT, RATE_LIMIT
    condition: str = "manual"             # the session/control messages' condition


def simulate_driver(track, dt: float, duration: float, remnant: float = 0.2, seed: int = 1):
    """The virtual driver alone (exact delay, co-simulation as the services run it)."""
    from services.simulation import Scenario, simulate

    sc = Scenario(track=track, speed=18.0, dt=dt, duration=duration, delay="exact", scheme="cosim",
                  remnant_rms=remnant, seed=seed)
    return simulate(sc).signals


def write_recording(path, sig: dict, art: Artefacts, rig: str = "rt", metadata: dict | None = None):
    """Write ``sig`` (simulation signals) as the recorder would receive them in real time;
    ``metadata``: the ``session`` record a session's recorder writes (participant, condition, trial)."""
    from schemas import assist_pb2, driver_pb2, safety_pb2, session_pb2, vehicle_pb2
    from services.bus import keys
    from services.recorder.writer import RecordingWriter

    rng = np.random.default_rng(art.seed)
    t = sig["t"]
    n = t.size
    keep = np.ones(n, bool)
    for a, b in art.dropped:
        keep &= ~((t >= a) & (t < b))
    sim = t.copy()
    if art.restart_at is not None:
        keep &= ~((t >= art.restart_at) & (t < art.restart_at + art.restart_outage))
        after = t >= art.restart_at + art.restart_outage
        sim[after] = t[after] - (art.restart_at + art.restart_outage)
    torque = sig["driver_torque"].copy()
    curv = sig["curvature"].copy()
    if art.estop is not None:
        inside = (t >= art.estop[0]) & (t < art.estop[1])
        torque[inside] = 0.0          # the wheel is held: not the driver's response to the road
    if art.after_stop_garbage and art.stop_trial is not None:
        curv[t > art.stop_trial] = 0.0
    kv, kr, kd = keys.vehicle_state(rig), keys.road_preview(rig), keys.driver_input(rig)
    w = RecordingWriter(path, compression="lz4", metadata=metadata)
    lat = rng.uniform(0.0, art.jitter_s, (n, 3))
    events = []
    if art.start_trial is not None:
        events.append((art.start_trial, "start"))
    if art.stop_trial is not None:
        events.append((art.stop_trial, "stop"))
    if art.estop is not None:
        events += [(art.estop[0], "estop"), (art.estop[1], "resume")]
    if art.stale is not None:
        events += [(art.stale[0], "stale"), (art.stale[1], "resume_stale")]
    events += list(art.instants)
    events.sort()
    ev = 0
    seq = 0
    vs, rp, di = vehicle_pb2.VehicleState(), vehicle_pb2.RoadPreview(), driver_pb2.DriverInput()
    ap, ka = assist_pb2.AssistApplied(), keys.assist_applied(rig)
    ap.header.sender = "udp-adapter"
    for m, s in ((vs, "vehicle"), (rp, "vehicle"), (di, "driver")):
        m.header.sender = s
    for k in range(n):
        while ev < len(events) and events[ev][0] <= t[k]:
            te, what = events[ev]
            ns = T0_NS + int(te * 1e9)
            if what in ("start", "stop"):
                c = session_pb2.SessionControl(
                    command=session_pb2.SessionControl.START_TRIAL if what == "start"
                    else session_pb2.SessionControl.STOP_TRIAL, participant="P01", condition=art.condition, trial=1)
                c.header.sender = "session"
                w.write(keys.session_control(rig), c.SerializeToString(), ns)
            else:
                kind = {"estop": safety_pb2.SafetyEvent.EMERGENCY_STOP, "stale": safety_pb2.SafetyEvent.STALE_INPUT,
                        "resume": safety_pb2.SafetyEvent.RESUMED, "resume_stale": safety_pb2.SafetyEvent.RESUMED,
                        "TORQUE_LIMIT": safety_pb2.SafetyEvent.TORQUE_LIMIT,
                        "RATE_LIMIT": safety_pb2.SafetyEvent.RATE_LIMIT}[what]
                e = safety_pb2.SafetyEvent(kind=kind, reason=what,
                                           source="command" if what in ("estop", "resume") else "assist")
                e.header.sender = "udp-adapter"
                w.write(keys.safety_event(rig), e.SerializeToString(), ns)
            ev += 1
        if not keep[k]:
            continue
        seq += 1
        base = T0_NS + int(round(t[k] * 1e9))
        for f in STATE_FIELDS:
            setattr(vs, f, float(sig[f][k]))
        vs.header.sim_time = float(sim[k])
        vs.header.seq = seq
        vs.step = k
        w.write(kv, vs.SerializeToString(), base + int(lat[k, 0] * 1e9))
        rp.curvature = float(curv[k])
        rp.header.sim_time = float(sim[k])
        rp.header.seq = seq
        w.write(kr, rp.SerializeToString(), base + int(lat[k, 1] * 1e9))
        di.torque = float(torque[k])
        di.header.sim_time = float(sim[k])
        di.header.seq = seq
        w.write(kd, di.SerializeToString(), base + int(lat[k, 2] * 1e9))
        if art.applied is not None:
            ap.torque = float(art.applied[k])
            ap.requested_torque = float((art.requested if art.requested is not None else art.applied)[k])
            ap.header.sim_time = float(sim[k])
            ap.header.seq = seq
            ap.step = k
            w.write(ka, ap.SerializeToString(), base + int(lat[k, 2] * 1e9))
    w.close()
    return path


# ---------------------------------------------------------------------------------------------
# the real-time-like recording against the clean in-process simulation
# ---------------------------------------------------------------------------------------------

DROPS = [(20.0, 20.011), (33.0, 33.03), (50.0, 50.5)]   # 11 ms and 30 ms (interpolated), 0.5 s (split)
TRIAL = (5.0, 100.0)


@pytest.fixture(scope="module")
def drive_1khz():
    """The virtual driver on the built-in circuit, 115 s at 1 kHz (0.2 N m remnant)."""
    from services.road.tracks import get_track

    return simulate_driver(get_track("circuit"), 0.001, 115.0)


@pytest.fixture(scope="module")
def drive_200hz():
    """The same drive at 200 Hz: the tests of intervals and segments (what is kept, excluded or
    split, to a sample) need no 1 kHz, and write 5x fewer messages (the 1 kHz path and its FIR
    decimation are :func:`rt_file`'s)."""
    from services.road.tracks import get_track

    return simulate_driver(get_track("circuit"), 0.005, 115.0)


@pytest.fixture(scope="module")
def rt_file(tmp_path_factory, drive_1khz):
    """1 kHz, receive jitter, gaps of 11 ms / 30 ms / 0.5 s, a sim-time restart at 70 s, an e-stop
    40..44 s (torque garbage inside), START_TRIAL 5 s, STOP_TRIAL 100 s, curvature garbage after."""
    p = tmp_path_factory.mktemp("rt") / "session.mcap"
    art = Artefacts(start_trial=TRIAL[0], stop_trial=TRIAL[1], dropped=DROPS, restart_at=70.0, estop=(40.0, 44.0))
    return write_recording(p, drive_1khz, art)


@pytest.fixture(scope="module")
def clean_model(drive_1khz):
    """The same drive identified in process: the trial's samples, decimated by the same FIR."""
    from services.identification.recording import fir_decimate

    sig = drive_1khz
    sel = (sig["t"] >= TRIAL[0]) & (sig["t"] <= TRIAL[1])
    u = fir_decimate(sig["curvature"][sel], 10)
    return identify(u, {o: fir_decimate(sig[o][sel], 10) for o in OUTS}, 0.01, order=4)


def _pole_errors(poles, ref):
    """Relative error of each reference pole to the nearest identified one."""
    poles = np.asarray(poles, complex)
    return np.array([np.min(np.abs(poles - r)) / abs(r) for r in ref])


def test_session_file_identifies_with_trial_like_the_clean_simulation(tmp_path, rt_file, clean_model):
    out = tmp_path / "ident.json"
    rc = cli_main(["identify", str(rt_file), "--trial", "--order", "4", "--json", str(out), "--quiet"])
    assert rc == 0
    doc = json.loads(out.read_text())
    prov = doc["provenance"]
    win = prov["window"]
    # the trial window, the e-stop excluded with its margin, the restart and the long gap split
    assert abs(win["window_s"][0] - TRIAL[0]) < 0.01 and abs(win["window_s"][1] - TRIAL[1]) < 0.01
    assert [e["kind"] for e in win["excluded"]] == ["EMERGENCY_STOP"]
    assert abs(win["excluded"][0]["start"] - 39.0) < 0.01 and abs(win["excluded"][0]["stop"] - 45.0) < 0.01
    segs = prov["segments"]
    assert len(segs) == 4, segs
    assert segs[0][1] <= 39.0 + 0.01 and segs[1][0] >= 45.0 - 0.01       # e-stop + margin
    assert segs[1][1] <= 50.0 + 1e-6 and segs[2][0] >= 50.5 - 1e-3      # 0.5 s gap
    notes = " | ".join(prov["notes"])
    assert "sim-time restart" in notes and "interpolated 2 short gap(s)" in notes
    assert "decimated 1000 Hz -> 100 Hz" in notes and doc["sample_time"] == pytest.approx(0.01)
    # the same model as in process (the lab's re-identification: FIT >= 85 %, poles within 10 %)
    poles = np.array([complex(*p) if isinstance(p, list) else complex(p) for p in doc["poles"]])
    err = _pole_errors(poles, clean_model.poles)
    sd = clean_model.pole_sd()
    rel_sd = np.hypot(sd[:, 0], sd[:, 1]) / np.abs(clean_model.poles)
    assert np.all(err < np.maximum(0.05, 3 * rel_sd)), (poles, clean_model.poles, err, rel_sd)
    assert np.max(err) < 0.10
    assert doc["outputs"]["driver_torque"]["fit_percent"] >= 85.0
    assert not doc["refused"] and not [w for w in doc["warnings"] if "coherence" in w or "beyond" in w]


def test_without_the_trial_and_exclusions_the_fit_breaks(tmp_path, rt_file):
    """The exclusions matter: the whole file with the e-stop kept fits the held wheel and the
    post-trial samples too, and the torque FIT collapses."""
    out = tmp_path / "all.json"
    rc = cli_main(["identify", str(rt_file), "--whole", "--keep-events", "EMERGENCY_STOP", "--order", "4",
                   "--json", str(out), "--quiet", "--force"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["provenance"]["window"]["excluded"] == []
    assert doc["outputs"]["driver_torque"]["fit_percent"] < 70.0


def test_receive_jitter_does_not_enter_the_sample_times(rt_file, drive_1khz):
    """Samples keep their sim_time spacing (exact), not the receive time's 2 ms jitter: the
    first segment's driver torque equals the simulation's, decimated, on the same instants."""
    from services.identification.recording import fir_decimate, read_recording

    ds = read_recording(rt_file, window="trial", rate=None)
    assert ds.dt == 0.001
    b = ds.segment_bounds
    t = ds.t[b[0]:b[1]]
    assert np.allclose(np.diff(t), 0.001, atol=1e-9)
    k0 = int(round(t[0] / 0.001))
    sig = drive_1khz["driver_torque"][k0:k0 + t.size]
    # up to the interpolated 11 ms gap at 20 s the values are the samples themselves
    n = int(round((20.0 - t[0]) / 0.001))
    assert np.max(np.abs(ds.outputs["driver_torque"][:n] - sig[:n])) < 1e-12
    assert fir_decimate(sig, 10).size == (t.size + 9) // 10


def test_restart_alone_splits_without_a_gap(tmp_path, drive_200hz):
    """A restart with no outage still ends the segment (the states may jump); sim_time alone
    would say 't is not after the previous sample'."""
    from services.identification.recording import read_recording

    p = write_recording(tmp_path / "restart.mcap", drive_200hz,
                        Artefacts(start_trial=None, stop_trial=None, restart_at=60.0, restart_outage=0.0))
    ds = read_recording(p)
    assert len(ds.segments) == 2
    assert abs(ds.segments[0][1] - 60.0) < 0.011 and abs(ds.segments[1][0] - 60.0) < 0.011
    assert any("sim-time restart" in n for n in ds.notes)
    assert ds.samples == pytest.approx(11500, abs=3)


@pytest.mark.parametrize("applied", ["zero", "active"])
def test_intervention_is_excluded_only_when_the_applied_torque_moved(tmp_path, drive_200hz, applied):
    """A manual trial's assistance at rest is reported STALE_INPUT by the supervisor while the
    torque it applies stays exactly 0: the loop is the driver's alone, so the interval is kept
    (the newcomer trial lost most of a manual trial to it). With a torque applied inside the
    same interval the loop changed, and the interval is excluded with its margin."""
    from services.identification.recording import read_recording

    t = drive_200hz["t"]
    torque = np.zeros(t.size)
    if applied == "active":
        torque[(t >= 30.0) & (t < 32.0)] = 0.8
    p = write_recording(tmp_path / f"{applied}.mcap", drive_200hz,
                        Artefacts(stale=(30.0, 36.0), applied=torque))
    # the curvature alone (with the applied torque an input, such an interval is always kept:
    # test_assistance_side_interventions_kept_when_the_applied_torque_is_an_input)
    ds = read_recording(p, window="trial", assist="ignore")
    notes = " | ".join(ds.notes)
    if applied == "zero":
        assert "kept 1 safety intervention" in notes and "excluded" not in notes, notes
        assert len(ds.segments) == 1
    else:
        assert "excluded 1 safety intervention interval(s) (STALE_INPUT)" in notes, notes
        assert len(ds.segments) == 2 and ds.segments[0][1] <= 29.0 + 0.011, ds.segments


def test_assistance_side_interventions_kept_when_the_applied_torque_is_an_input(tmp_path, drive_200hz):
    """A newcomer's 90 s shared50 trial on a loaded machine had 97 STALE_INPUT events of the
    assistance: each took 2 s with it and identify refused the trial. With the applied torque an
    input of the model, what the supervisor did to it (a fade for a stale assistance, a limit) is
    in the input: kept. Without the torque as an input, or for an emergency stop, excluded."""
    from services.identification.recording import read_recording

    t = drive_200hz["t"]
    applied = 0.3 * np.sin(2 * np.pi * 0.1 * t)
    applied[(t >= 30.0) & (t < 31.0)] = 0.0                  # faded while the assistance was stale
    art = Artefacts(stale=(30.0, 31.0), applied=applied, estop=(60.0, 62.0))
    p = write_recording(tmp_path / "a.mcap", drive_200hz, art)
    ds = read_recording(p, window="trial")
    notes = " | ".join(ds.notes)
    assert "assist_torque" in ds.inputs, notes
    assert "kept 1 intervention interval(s) on the assistance torque alone (STALE_INPUT)" in notes, notes
    assert "excluded 1 safety intervention interval(s) (EMERGENCY_STOP)" in notes, notes
    assert len(ds.segments) == 2 and ds.segments[0][1] <= 59.0 + 0.011, ds.segments
    ds = read_recording(p, window="trial", assist="ignore")
    assert ds.inputs == {} and len(ds.segments) == 3, (ds.segments, ds.notes)


def test_limit_events_exclude_only_where_the_applied_torque_departed(tmp_path, drive_200hz):
    """The lab e2e's assisted trials lost nearly all their data: the ISO rise rate (6.3 N m/s)
    clips a law's bend entries for tens of ms by hundredths of a N m, and every RATE_LIMIT
    instant took 2 s with it. A clip that leaves the applied torque within 0.1 N m of the
    request is kept; one held at the cap 0.5 N m below the request is excluded."""
    from services.identification.recording import read_recording

    t = drive_200hz["t"]
    req = 0.5 * np.sin(2 * np.pi * 0.2 * t)
    applied = req.copy()
    brief = [20.0 + 7.0 * i for i in range(6)]          # 6 brief rate clips, 0.02 N m, 50 ms each
    for tb in brief:
        applied[(t >= tb) & (t < tb + 0.05)] -= 0.02
    held = (t >= 70.0) & (t < 72.0)                      # the cap: 0.5 N m below the request for 2 s
    applied[held] = req[held] - 0.5
    art = Artefacts(applied=applied, requested=req,
                    instants=[(tb, "RATE_LIMIT") for tb in brief] + [(70.0, "TORQUE_LIMIT")])
    lim = write_recording(tmp_path / "limits.mcap", drive_200hz, art)
    ds = read_recording(lim, window="trial", assist="ignore")     # the curvature alone
    notes = " | ".join(ds.notes)
    assert "7 torque/rate limit event(s): excluded only where the applied torque departed" in notes, notes
    # one hole, at the held clip (with its 1 s margin): two segments, split around 69..73 s
    assert len(ds.segments) == 2, ds.segments
    assert abs(ds.segments[0][1] - 69.0) < 0.02 and abs(ds.segments[1][0] - 73.0) < 0.02, ds.segments
    # with the applied torque an input (the default) even the held clip is in the input: kept
    ds = read_recording(lim, window="trial")
    assert "assist_torque" in ds.inputs and len(ds.segments) == 1, ds.notes
    # without the assist/applied channel the instants are all the file says: 7 holes of 2 s
    ds = read_recording(write_recording(tmp_path / "bare.mcap", drive_200hz,
                                        Artefacts(instants=art.instants)), window="trial")
    assert len(ds.segments) == 8, ds.segments


def test_lockstep_recording_uses_sim_time(tmp_path):
    """The sample recording is lockstep (10 s of sim_time in ~1 s of receive time): its time base
    is sim_time, and STOP_TRIAL without START_TRIAL leaves the whole file."""
    from services.identification.recording import read_recording

    ds = read_recording("recordings/sample/demo_shared_tuned_10s.mcap", min_segment=1.0)
    assert ds.samples == 1000 and ds.dt == pytest.approx(0.01)
    assert ds.time_range == pytest.approx((0.0, 9.99))


def test_segments_fitted_jointly_recover_the_system():
    """Three segments, each started from a different state: the joint fit (one model, initial
    conditions per segment) finds the true poles; fitted as one record it does not."""
    from services.identification import bench

    t, u, noisy, clean = bench.synthetic_case(6.0, seed=5, snr_db=30.0)
    n = u.size
    cut = [0, n // 3, 2 * n // 3, n]
    # restart each segment: the truth from rest on the segment, plus a different offset state
    from services.identification.oe import OEModel, coeffs_from_numerators, sections_from_denominator

    secs = sections_from_denominator(bench.TRUE_DEN)
    nums = np.array([list(bench.TRUE_NUM["driver_torque"])])
    nums = np.array([[k, -k * z] for k, z in [bench.TRUE_NUM["driver_torque"]]])
    truth = OEModel(outputs=("driver_torque",), sections=secs, coeffs=coeffs_from_numerators(secs, nums), dt=0.01)
    rng = np.random.default_rng(1)
    ic = rng.normal(0, 30.0, (1, 2 * 3))
    y = truth.simulate(u, ic, np.array(cut))[:, 0]
    y = y + rng.normal(0, 0.02 * np.std(y), n)
    m = identify(u, {"driver_torque": y}, 0.01, order=2, segments=cut)
    err = _pole_errors(m.poles, np.roots(bench.TRUE_DEN))
    assert np.max(err) < 0.01, m.poles
    one = identify(u, {"driver_torque": y}, 0.01, order=2)
    assert m.fit["driver_torque"] > one.fit["driver_torque"] + 5.0


def test_fir_decimation_is_zero_phase_and_anti_aliased():
    from services.identification.recording import fir_decimate

    t = np.arange(20000) * 0.001
    low = np.sin(2 * np.pi * 1.0 * t) + 0.3 * t           # a level, a slope and 1 Hz: kept, no delay
    x = low + np.sin(2 * np.pi * 120.0 * t)               # 120 Hz would alias to 20 Hz at 100 Hz
    y = fir_decimate(x, 10)
    assert y.size == 2000
    # inside: exact to the filter's ripple; the last/first 10 output samples (the filter's half
    # length) see the odd reflection of the 120 Hz component's end value
    assert np.max(np.abs(y - low[::10])[10:-10]) < 2e-3
    assert np.max(np.abs(y - low[::10])) < 0.2
    naive = x[::10]
    assert np.max(np.abs(naive - low[::10])) > 0.5


# ---------------------------------------------------------------------------------------------
# quality gates on the toy cases of the issue
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def toy_csv(tmp_path_factory):
    """A sine driver torque at 0.2 Hz unrelated to the road curvature, lane offset and heading 0."""
    from services.road.tracks import get_track

    sig = simulate_driver(get_track("circuit"), 0.01, 100.0)
    t = sig["t"]
    ds = from_arrays(t, sig["curvature"], {"driver_torque": np.sin(2 * np.pi * 0.2 * t),
                                            "heading_error": np.zeros(t.size), "lateral_offset": np.zeros(t.size)})
    return write_csv(ds, tmp_path_factory.mktemp("toy") / "toy.csv")


def test_toy_sine_is_refused_with_the_reason(toy_csv, capsys, tmp_path):
    out = tmp_path / "toy.json"
    rc = cli_main(["identify", str(toy_csv), "--orders", "1-6", "--json", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3
    assert "refused (coherence): driver_torque: squared coherence with the curvature 0.1" in err
    assert "refused (constant): output heading_error is constant" in err
    assert "recommended order" not in err and "Traceback" not in err
    doc = json.loads(out.read_text())
    assert doc["refused"] and doc["recommended"] is None


def test_toy_sine_forced_gets_no_recommendation_and_the_free_response_is_named(toy_csv, tmp_path, capsys):
    out = tmp_path / "toy.json"
    rc = cli_main(["identify", str(toy_csv), "--outputs", "driver_torque", "--order", "2", "--orders", "1-2",
                   "--force", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["forced"] and doc["order_report"]["recommended"] is None
    assert "no recommendation: the data were refused" in doc["order_report"]["reason"]
    assert "recommended order" not in text
    # the fit puts an undamped pair on the sine (the order 6 did the same, FIT 86 %): the
    # initial conditions explain it, and the decay gate names it
    assert any("do not decay" in w and "-1.25" in w for w in doc["warnings"]), doc["warnings"]


def test_sample_recording_is_refused_and_has_no_recommendation(tmp_path, capsys):
    rc = cli_main(["identify", "recordings/sample/demo_shared_tuned_10s.mcap", "--orders", "1-6", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3
    assert "refused (duration): identification data last 7.0 s, need >= 30 s" in err
    assert "refused (excitation): too little curvature excitation" in err
    out = tmp_path / "s.json"
    # the case: the curvature alone (a second input, the sample's assistance torque, lets
    # the forced fit explain more of these 10 s; the data are refused all the same)
    rc = cli_main(["identify", "recordings/sample/demo_shared_tuned_10s.mcap", "--orders", "1-4", "--order", "4",
                   "--starts", "3", "--force", "--quiet", "--json", str(out), "--assist-torque", "ignore"])
    doc = json.loads(out.read_text())
    rep = doc["order_report"]
    assert rc == 0 and rep["recommended"] is None
    # the orders' negative FITs and the pole far beyond Nyquist make every order ineligible anyway
    assert all(not r["eligible"] for r in rep["orders"])
    assert any(g["name"] == "nyquist" for r in rep["orders"] for g in r["gates_failed"])
    assert any("beyond 0.5 x Nyquist" in w for w in doc["warnings"])


def test_no_positive_fit_means_no_recommendation():
    from services.identification.order import order_report

    rng = np.random.default_rng(0)
    t = np.arange(6000) * 0.01
    u = np.interp(t, np.arange(0, 61, 3.0), rng.uniform(-0.02, 0.02, 21))
    rep = order_report(u, {"driver_torque": rng.standard_normal(t.size)}, 0.01, orders=[1, 2])
    assert rep["recommended"] is None and "no order passes the model gates" in rep["reason"]
    assert all(any("FIT <= 0" in g["reason"] for g in r["gates_failed"]) for r in rep["orders"])


def test_noise_free_data_get_an_implausibly_small_pole_sd_warning():
    from services.identification import bench
    from services.identification.quality import model_gates

    t, u, noisy, clean = bench.synthetic_case(2.0, seed=2)
    m = identify(u, {"driver_torque": clean["driver_torque"]}, 0.01, order=2)
    g = {x.name: x for x in model_gates(m)}
    assert g["pole_sd"].level == "warn" and "implausibly small" in g["pole_sd"].reason
    m = identify(u, {"driver_torque": noisy["driver_torque"]}, 0.01, order=2)
    assert {x.name: x for x in model_gates(m)}["pole_sd"].level == "ok"


def test_residual_cross_correlation_flags_a_too_low_order():
    from services.identification import bench
    from services.identification.plots import residual_tests

    t, u, noisy, clean = bench.synthetic_case(3.0, seed=3)
    ys = {k: noisy[k] for k in ("driver_torque", "lateral_offset")}
    low = residual_tests(identify(u, ys, 0.01, order=1, covariance=False), u, ys)["outputs"]
    right = residual_tests(identify(u, ys, 0.01, order=2, covariance=False), u, ys)["outputs"]
    assert all(not r["independent"] for r in low.values()), low
    assert all(r["independent"] for r in right.values()), right


# ---------------------------------------------------------------------------------------------
# plots a researcher trusts
# ---------------------------------------------------------------------------------------------

def test_plots_and_etfe_phase_unwrapped(tmp_path, rt_file):
    from services.identification.etfe import etfe

    d = tmp_path / "plots"
    out = tmp_path / "p.json"
    mod = tmp_path / "model.json"
    assert cli_main(["identify", str(rt_file), "--order", "4", "--plots", str(d), "--json", str(out), "--model",
                     str(mod), "--outputs", "driver_torque,lateral_offset", "--quiet"]) == 0
    doc = json.loads(out.read_text())
    names = sorted(p.split("/")[-1] for p in doc["plots"])
    assert names == ["bode.png", "etfe.png", "polezero.png", "residuals.png", "validation.png"]
    assert all((d / n).stat().st_size > 20000 for n in names)
    ds = read_dataset(rt_file)
    n_id = int(round(0.7 * ds.samples))
    b = ds.segment_bounds
    e = etfe(ds.curvature[:n_id], {"driver_torque": ds.outputs["driver_torque"][:n_id]}, ds.dt,
             bounds=np.concatenate([b[b < n_id], [n_id]]))
    ph = e.phase_deg("driver_torque")
    good = e.coherence["driver_torque"] >= 0.3
    assert good.mean() > 0.5
    assert np.max(np.abs(np.diff(ph[good]))) < 90.0       # no 360-degree jumps where it is coherent
    assert ph.min() > -720.0                                # not the -1500 deg of the issue
    # the confidence band exists and is reported (legend), even when thin
    from services.identification.modelfile import load_model

    m = load_model(mod)
    _, _, msd, psd = m.bode(np.geomspace(0.05, 10, 50), "driver_torque")
    assert np.all(msd > 0) and np.all(psd > 0)


# ---------------------------------------------------------------------------------------------
# bad inputs: one line naming the option and value, no traceback
# ---------------------------------------------------------------------------------------------

def _one_line_error(capsys, argv, *needles):
    rc = cli_main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_bad_windows_are_one_line_errors(capsys, tmp_path, drive_1khz, rt_file):
    p = write_recording(tmp_path / "notrial.mcap", {k: v[:20000] for k, v in drive_1khz.items()},
                        Artefacts(start_trial=None, stop_trial=None))
    _one_line_error(capsys, ["identify", str(p), "--trial"], "--trial:", "no session/control START_TRIAL")
    _one_line_error(capsys, ["identify", str(p), "--order", "9"], "--order", "1..6", "9")
    _one_line_error(capsys, ["identify", str(tmp_path)], "is a directory", str(tmp_path))
    _one_line_error(capsys, ["identify", str(rt_file), "--start", "50", "--end", "40"],
                    "--start 50 s is not before --end 40 s")
    _one_line_error(capsys, ["identify", str(p), "--start", "500"],
                    "--start 500 s is after the end of the recording (19.999 s)")
    _one_line_error(capsys, ["identify", str(p), "--end", "-3"], "--end -3 s is before the start")
    _one_line_error(capsys, ["identify", str(rt_file), "--max-gap", "-1"], "--max-gap", "-1")
    _one_line_error(capsys, ["identify", str(rt_file), "--rate", "0"], "--rate", "0")
    _one_line_error(capsys, ["identify", str(rt_file), "--keep-events", "SNOW"], "--keep-events", "SNOW")
    _one_line_error(capsys, ["identify", str(rt_file), "--trial", "--whole"], "--trial and --whole")
    csv = tmp_path / "x.csv"
    write_csv(from_arrays(np.arange(100) * 0.01, np.ones(100), {"driver_torque": np.zeros(100)}), csv)
    _one_line_error(capsys, ["identify", str(csv), "--trial"], "--trial:", "CSV")


def test_torn_recording_names_recover(capsys, tmp_path, rt_file):
    torn = tmp_path / "torn.mcap"
    data = rt_file.read_bytes()
    torn.write_bytes(data[: len(data) // 2])
    _one_line_error(capsys, ["identify", str(torn), "--trial"], "ecopilot recover", str(torn))
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    _one_line_error(capsys, ["identify", str(empty)], "ecopilot recover")


@pytest.mark.shared
def test_livic_session_file_identifies(tmp_path, livic_path):
    """The same on the real LIVIC track (skips without ../shared)."""
    from services.road.tracks import load_track

    sig = simulate_driver(load_track(livic_path), 0.005, 110.0)   # 200 Hz: the 1 kHz path is rt_file's
    p = write_recording(tmp_path / "livic.mcap", sig, Artefacts(start_trial=5.0, stop_trial=100.0, dropped=DROPS,
                                                                restart_at=70.0, estop=(40.0, 44.0)))
    out = tmp_path / "l.json"
    assert cli_main(["identify", str(p), "--trial", "--order", "4", "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert len(doc["provenance"]["segments"]) == 4
    assert doc["outputs"]["driver_torque"]["fit_percent"] >= 85.0
