"""The lab of three hosts as shipped in deploy/lab/, on Linux network namespaces, with faults.

One run (services.bench.multihost.run_lab, ~40 s): simulator, control and recording host each in a
namespace with its own router (`ecopilot up --profile deploy/lab/<host>.toml`), labsim on the
simulator host, joined by an emulated switch (5 ms +- 2 ms delay and 1 % loss per uplink, then a 2 s
partition of the control host, then of the recording host), all inside one trial run by
`ecopilot session` on the control host and recorded by the recording host's recorder service.
The tests below check what the processes wrote: labsim's per-step torque log, the trial's MCAP
file on the recording host (with the clock offsets measured at its START_TRIAL), the session's log.
Skips with the reason where namespaces are not permitted.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.bench.netlab import namespaces_permitted

REPO = Path(__file__).resolve().parents[1]
OK, WHY = namespaces_permitted()
# In the CI gate: 41-42 s for the module here (three hosts' `ecopilot up`, five phases, the lockstep run)
pytestmark = [pytest.mark.skipif(not OK, reason=f"network namespaces not permitted here: {WHY}"), pytest.mark.realtime]


@pytest.fixture(scope="module")
def lab_run(tmp_path_factory):
    from services.bench.multihost import analyse, run_lab

    d = tmp_path_factory.mktemp("multihost")
    obs = run_lab(d / "hosts", REPO)
    res = analyse(obs, REPO)
    (d / "figures.json").write_text(json.dumps(res, indent=1, default=str))
    print("\nmultihost figures:", json.dumps({k: res.get(k) for k in (
        "partition_torque_before_nm", "partition_zero_torque_ms", "heal_reengage_ms", "reengage_max_rate_nm_s", "ramp_rate_nm_s",
        "rtt_p99_ms", "recording")}, default=str))
    print("impaired:", json.dumps(res["impaired"]))
    print("recording gap markers:", json.dumps([(g["topic"], g["missing"], round(g["silent_s"], 3))
                                                for g in res["recording_gap"]["markers"]]))
    return obs, res


def test_profiles_as_shipped_parse_and_name_their_hosts():
    from services.runtime.profile import load_launch_profile as load_profile

    hosts = {"simulator": "10.10.0.10", "control": "10.10.0.20", "recording": "10.10.0.30"}
    for name, addr in hosts.items():
        p = load_profile(REPO / "deploy" / "lab" / f"{name}.toml")
        assert p.rig == "lab" and p.router.embedded
        assert f"tcp/{addr}:7447" in p.router.listen and "tcp/127.0.0.1:7447" in p.router.listen
        assert p.router.config == f"deploy/lab/zenoh-{name}.json5"
        assert f"clock-{name}" in [s.name for s in p.services]
    assert "udp-adapter" in [s.name for s in load_profile(REPO / "deploy/lab/simulator.toml").services]
    assert "assistance" in [s.name for s in load_profile(REPO / "deploy/lab/control.toml").services]
    assert "recorder" in [s.name for s in load_profile(REPO / "deploy/lab/recording.toml").services]


def test_impaired_loop_keeps_running_and_every_lost_message_is_counted(lab_run):
    obs, res = lab_run
    imp = res["impaired"]
    assert imp["switch_frames_dropped"] > 0, "the 1 % loss did not act"
    # the loop kept running: labsim stepped through the phase and got torques back
    assert imp["labsim_steps"] >= 0.5 * obs["rate"] * imp["seconds"]
    for topic, t in imp["topics"].items():
        assert t["messages"] > 0, topic
        assert t["missing"] == t["marked"], f"{topic}: {t['missing']} missing by sequence, {t['marked']} marked"
    rec = res["recording"]
    assert rec["total_missing_by_seq"] == rec["recorder_gaps"] == rec["markers_missing_sum"]


def test_no_torque_at_the_simulator_before_the_first_trial(lab_run):
    """The loop runs (the adapter applies the assistance's commands) before any START_TRIAL: the
    assistance rests at exactly 0 N m (deploy/lab/control.toml, --rest-between-trials)."""
    _obs, res = lab_run
    assert res["before_trial_steps"] > 0, "the loop did not run before the trial"
    assert res["before_trial_max_torque_nm"] == 0.0


def test_control_partition_zero_torque_within_100ms_then_ramps_in(lab_run):
    _obs, res = lab_run
    # cut while the assistance applied a torque (CUT_TORQUE_NM at the simulator, read from its log up
    # to 0.15 s before the cut): 0.0155 N m in a run before, when the cut came at any moment
    from services.bench.multihost import CUT_TORQUE_NM

    assert res["partition_torque_before_nm"] >= CUT_TORQUE_NM / 2, res["partition_torque_before_nm"]
    assert res["partition_zero_torque_ms"] is not None and res["partition_zero_torque_ms"] <= 100.0
    assert res["partition_max_torque_after_cut_nm"] <= res["torque_cap_nm"]   # bounded meanwhile
    assert res["heal_reengage_ms"] is not None, "no torque after the heal"
    # links back within ~1 s of the heal (without wait_before_close in deploy/lab/zenoh-*.json5 the
    # simulator's router blocked for zenoh's default 5 s on the dead link: 6.8 s here)
    assert res["heal_reengage_ms"] <= 3000.0
    ramp = res["ramp_rate_nm_s"]
    # the first torque the simulator gets rose at most at the ramp rate since the last zero it got
    # (plus the supervisor's stall guard: a step after a stall rises by up to RISE_DT_PERIODS periods);
    # a fixed 5 ms here assumed the simulator steps every 1 ms, which a loaded machine breaks
    # (0.0324 N m after a 5.4 ms window failed it once in 10 runs)
    from services.adapters.safety import RISE_DT_PERIODS

    window = res["reengage_first_window_s"] + RISE_DT_PERIODS / _obs["rate"]
    assert res["reengage_first_torque_nm"] <= ramp * window, (res["reengage_first_torque_nm"], window)
    assert res["reengage_max_rate_nm_s"] <= 1.5 * ramp, "re-engaged without the ramp"
    # from zero, not a step: the supervisor's first rise after a zero is at most the ramp over
    # RISE_DT_PERIODS control periods (a fixed 5 ms assumed 1 kHz: 0.056 N m at 200 Hz failed it once,
    # within the supervisor's own 0.063 N m)
    assert res["reengage_applied_first_nm"] <= ramp * RISE_DT_PERIODS / _obs["rate"] * (1 + 1e-9)


def test_recording_partition_states_the_gap(lab_run):
    """The recording host cut off for 3 s: never a silent hole. Every message missing by sequence
    number is stated by a gap marker, and each host's loop topic shows the cut: a gap marker; or a
    silence marker, when the trial ended before that host's link was back (no later message shows
    a hole: the control host's assist/command, 2 runs of 10, unmarked before the recorder stated
    silences); or, with nothing lost, a pause of about the cut in receive time (a link kept
    through the cut, TCP retransmitting)."""
    _obs, res = lab_run
    gap = res["recording_gap"]
    by_topic: dict[str, int] = {}
    for g in gap["markers"]:
        by_topic[g["topic"].split("/", 2)[2]] = by_topic.get(g["topic"].split("/", 2)[2], 0) + g["missing"]
    cut = _obs["recording_partition_s"]
    assert by_topic, f"no gap marker for the partition: missing by sequence {gap['missing']}, silences {gap['silence_s']}"
    assert any(g["silent_s"] >= 1.0 for g in gap["markers"]), gap
    # the partition plus the reconnection, not a router stalled on the dead link
    assert max(g["silent_s"] for g in gap["markers"]) <= cut + 3.0
    for topic, missing in gap["missing"].items():
        assert by_topic.get(topic, 0) == missing, f"{topic}: {missing} missing, {by_topic.get(topic, 0)} marked"
    silent = {g["topic"].split("/", 2)[2]: g["silent_s"] for g in gap["silences"]}
    for topic in ("vehicle/state", "assist/command"):
        if not by_topic.get(topic):
            assert silent.get(topic, 0.0) >= 0.8 * cut or gap["silence_s"][topic] >= 0.8 * cut, (
                f"{topic}: no gap marker, no silence marker, no pause of the cut in receive time: {gap}")
    print("recording partition, marked by topic:", by_topic, "silent until the end:", silent,
          "pauses [s]:", gap["silence_s"])


def test_a_recording_host_cut_does_not_invalidate_the_trial_for_the_recorder(lab_run):
    """The session on the control host: the control host's own cut invalidates the trial (the
    simulator's adapter and input lost). The recording host's cut does not, through the recorder:
    it is back, recording the trial, before the trial ends (the newcomer's run ended with it
    'unreachable since 13.4 s', invalid for that too). The session may lose the simulator's adapter
    a second time during the recording cut: seen in 1 of 7 runs even once the control host's own
    link to the simulator host was back (its liveliness routed through the recording host?). It
    is printed, not asserted."""
    obs, _res = lab_run
    log = obs["session_log"]
    lost = log.count("on host recording unreachable (its liveliness")
    assert lost >= 1, "the recording cut was not seen"
    # back, recording the trial, before it ended (a liveliness flap as the trial ends may add a loss
    # whose return the session does not get to print: 3 losses, 2 backs in 1 run of 9)
    assert log.count("on host recording back after") >= 1
    invalid = [ln for ln in log.splitlines() if "trial INVALID" in ln]
    assert invalid and "unreachable since" not in invalid[-1] and "udp-adapter lost" in invalid[-1], invalid
    assert obs["session_rc"] == 3, obs["session_rc"]   # invalid: the control host's cut
    print(f"control-simulator link back {obs['control_sim_link_back_s']:.2f} s after the control heal; the session "
          f"lost the adapter {log.count('udp-adapter is gone')} time(s); {invalid[-1]}")


def test_clock_offsets_measured_at_trial_start(lab_run):
    """The recording host's recorder measured every host's clock at the trial's START_TRIAL and the
    trial's file carries them (metadata clock_offsets: an offset and its error bound per host)."""
    _obs, res = lab_run
    clk = res["clock"]
    meta = res["trial"]["clock_meta"]
    assert set(clk) == {"simulator", "control", "recording"}, meta
    assert meta["reference_host"] == "recording" and meta["hosts"] == "control,recording,simulator"
    assert int(meta["measured_ns"]) <= res["trial"]["start_log_ns"] + int(1e9)   # at the trial's start
    for host, e in clk.items():   # the namespaces share one clock: the true offset is 0
        assert e["samples"] >= 1 and e["error_ns"] >= 0.0 and e["error_ns"] == pytest.approx(e["delay_ns"] / 2, abs=1)
        assert abs(e["offset_ns"]) <= e["error_ns"] + 0.5e6, (host, e)


def test_session_on_the_control_host_records_the_trial_on_the_recording_host(lab_run):
    """ecopilot session on the control host ([session] recorder = "recorder"): the recording host's
    recorder service wrote the trial's file there, named by recording_path, START_TRIAL to
    STOP_TRIAL, and confirmed the STOP_TRIAL only once the file was finished."""
    from services.bench.multihost import TRIAL
    from services.recorder.writer import recording_path

    obs, res = lab_run
    tr = res["trial"]
    rec_dir = Path(obs["workdir"]) / "recording" / "recordings"
    path = Path(tr["path"])
    assert tr["recordings"] == [str(path)], "one file: the trial's"
    assert path.parent == rec_dir / TRIAL["participant"]
    assert path.name == recording_path(Path("/nonexistent"), TRIAL["participant"], TRIAL["condition"],
                                       TRIAL["trial"]).name
    sm = tr["session_meta"]
    assert (sm["participant"], sm["condition"], sm["trial"]) == (TRIAL["participant"], TRIAL["condition"], "1")
    assert tr["commands"] == ["START_TRIAL", "STOP_TRIAL"] and tr["stopped_by"] == "STOP_TRIAL", (
        tr["commands"], tr["stopped_by"], tr["session_rc"], tr["session_log"][-3000:])   # 1 in 20 runs: see the log
    # the file starts at START_TRIAL and ends at STOP_TRIAL (a few ms of receive-thread interleaving)
    assert tr["first_log_ns"] >= tr["start_log_ns"] - 5_000_000
    assert tr["last_log_ns"] <= tr["stop_log_ns"] + 5_000_000
    assert tr["stop_log_ns"] - tr["start_log_ns"] > 8e9    # clean, impaired and both partitions in it
    log = tr["session_log"]
    rel = path.relative_to(Path(obs["workdir"]) / "recording")
    # named with the recording host and its full path there: not read as a path on the control PC
    assert f"recording {rel} on host recording ({path}, recorder service 'recorder')" in log, log[-2000:]
    assert "STOP_TRIAL recorded" in log and tr["session_rc"] in (0, 3), log[-2000:]   # 3: driver input cut (valid=false)
    # the control host keeps the session's own record: the progress-free .trial.json names the file
    doc = json.loads(next((Path(obs["workdir"]) / "control" / "recordings").rglob("*.trial.json")).read_text())
    assert doc["recorder"] == "recorder" and doc["stop_recorded"] is True
    assert doc["recording"] == str(path.relative_to(Path(obs["workdir"]) / "recording"))
    assert doc["recording_host"] == "recording" and Path(doc["recording_dir"]) / doc["recording"] == path


def test_lockstep_loop_across_hosts_reproduces_cosim_under_delay_and_loss(tmp_path):
    """vehicle (simulator host), driver and assistance (control host), recorder (recording host),
    every uplink 5 ms +- 2 ms and 1 % loss: the lockstep run equals simulate(cosim) to 1e-9."""
    import numpy as np

    from services.bench.multihost import run_lockstep
    from services.metrics.recording import loop_signals
    from services.assistance.laws import scenario_of
    from services.simulation import simulate

    out = run_lockstep(tmp_path, REPO)
    assert out["recorder_exit"] == 0
    assert sum(p["dropped_loss"] for p in out["switch"].values()) > 0, "the loss did not act"
    run = out["run"]
    n = run.steps()
    sim = simulate(scenario_of(run))
    rec = loop_signals(out["recording"])
    assert rec["step"].size == n and rec["step"][-1] == n - 1
    for name in ("lateral_offset_cg", "driver_torque", "assist_torque"):
        err = float(np.max(np.abs(rec[name] - sim[name])))
        assert err <= 1e-9, (name, err)
    assert np.max(np.abs(sim["assist_torque"])) > 0.01
    print(f"\nlockstep across hosts: {n} steps in {out['wall_s']:.2f} s under 5 +- 2 ms, 1 % loss")
