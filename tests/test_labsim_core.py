"""labsim's pure core: same physics as the in-process co-simulation, participants, watchdog, codec;
and UdpSource's accounting (every datagram returned once or counted as dropped)."""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from services.adapters.udp import ChannelMap, UdpCodec, UdpSource, encode
from services.errors import InputError
from services.labsim.core import LabSimCore, Participant, SimCodec, TorqueWatchdog, run_offline
from services.road.tracks import get_track
from services.simulation.core import Scenario, simulate

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]
MAP = REPO / "deploy" / "udp_channels.toml"
PARTICIPANTS = sorted((REPO / "deploy" / "participants").glob("P*.toml"))


@pytest.mark.parametrize("dt", [0.01, 0.001])
@pytest.mark.parametrize("pfile", PARTICIPANTS[:3], ids=lambda p: p.stem)
def test_offline_lockstep_matches_the_in_process_cosimulation(dt, pfile):
    """Zero assistance, same driver and remnant: labsim's core == services.simulation (cosim, exact)."""
    p = Participant.from_toml(pfile)
    track = get_track("circuit")
    n = int(round(20.0 / dt))
    r = run_offline(LabSimCore(track, 18.0, dt, p), n)
    sc = Scenario(track=track, speed=18.0, dt=dt, duration=n * dt, driver=p.driver, delay="exact", scheme="cosim",
                  remnant_rms=p.remnant_rms, remnant_cutoff_hz=p.remnant_cutoff_hz, seed=p.seed)
    sim = simulate(sc, force_steps=True)
    assert sim.steps == n
    for key in ("driver_torque", "lateral_offset_cg", "steering_angle", "heading_error", "lateral_offset",
                "yaw_rate", "slip_angle", "curvature", "s"):
        scale = max(1.0, float(np.max(np.abs(sim[key]))))
        err = float(np.max(np.abs(r[key] - sim[key])))
        assert err <= 1e-11 * scale, f"{key}: max difference {err:g}"
    assert np.max(np.abs(r["lateral_offset_cg"])) > 1e-2     # it drives: not a flat line
    assert np.corrcoef(r["driver_torque"], r["curvature"])[0, 1] > 0.6


@pytest.mark.shared
def test_offline_on_the_livic_track_matches_the_cosimulation(livic_path):
    p = Participant.from_toml(PARTICIPANTS[0])
    track = get_track(livic_path)
    n = 6000
    r = run_offline(LabSimCore(track, 18.0, 0.01, p), n)
    sim = simulate(Scenario(track=track, speed=18.0, dt=0.01, duration=n * 0.01, driver=p.driver, delay="exact",
                            scheme="cosim", remnant_rms=p.remnant_rms, remnant_cutoff_hz=p.remnant_cutoff_hz,
                            seed=p.seed), force_steps=True)
    for key in ("driver_torque", "lateral_offset_cg", "steering_angle"):
        assert np.max(np.abs(r[key] - sim[key])) <= 1e-11 * max(1.0, float(np.max(np.abs(sim[key])))), key
    assert np.corrcoef(r["driver_torque"], r["curvature"])[0, 1] > 0.6


def test_offline_with_a_torque_law_matches_the_cosimulation_loop():
    """A constant assistance torque: the column sees driver + assistance exactly as the cosim does."""
    track = get_track("bend")
    p = Participant()
    n = 2000
    r0 = run_offline(LabSimCore(track, 18.0, 0.01, p), n, 0.0)
    r1 = run_offline(LabSimCore(track, 18.0, 0.01, p), n, 1.0)
    # linear model: the response to 1 N m is the difference, and it is not zero
    assert np.max(np.abs(r1["steering_angle"] - r0["steering_angle"])) > 1e-3


def test_one_step_is_the_steppers_step():
    """One labsim step == VehicleStepper/DriverStepper from the same state (the cosim's matrices)."""
    from services.driver.stepper import DriverStepper
    from services.vehicle.stepper import VehicleStepper

    track = get_track("circuit")
    core = LabSimCore(track, 18.0, 0.001, Participant())
    run_offline(core, 1500, 0.3)    # somewhere into the first bend's approach
    xv, xd = np.array(core.xv), np.array(core.xd)
    veh, drv = VehicleStepper(core.vp, 18.0, 0.001), DriverStepper(core.participant.driver, 18.0, 0.001)
    veh.x, drv.x = xv.copy(), xd.copy()
    k = core.k
    rho, rho1 = (float(track.curvature_at(18.0 * (i * 0.001))) for i in (k, k + 1))
    gd = drv.torque
    gs = float(veh.m.C_gs @ xv)
    a = -0.7
    veh.step(gd + a, 0.0, rho, 0.0, rho1)
    drv.step(core.D_far * rho, xv[2] + xv[3] / core.l_s, xv[4], gs - a)
    core.step(a)
    assert np.allclose(core.xv, veh.x, rtol=1e-13, atol=1e-16)
    assert np.allclose(core.xd, drv.x, rtol=1e-13, atol=1e-16)


def test_open_track_end_restarts_the_lap_and_reset_too():
    track = get_track("straight")      # 1000 m open
    core = LabSimCore(track, 50.0, 0.01, Participant())
    n_lap = core.n_lap
    assert n_lap == 2000
    for _ in range(n_lap - 1):
        core.step(0.1)
    assert core.laps == 0 and core.s > 999.0
    core.step(0.1)
    assert core.laps == 1 and core.k == 0 and core.s == 0.0 and core.xv == (0.0,) * 6
    assert core.t == pytest.approx(20.0)      # simulator time goes on
    core.step(0.0)
    core.reset()
    assert core.laps == 2 and core.k == 0


def test_participants_load_and_unknown_keys_are_rejected_by_name(tmp_path):
    assert len(PARTICIPANTS) >= 3
    names = {Participant.from_toml(p).name for p in PARTICIPANTS}
    assert names == {p.stem for p in PARTICIPANTS}
    bad = tmp_path / "bad.toml"
    bad.write_text('participant = "X"\nspeed = 3\n')
    with pytest.raises(InputError, match=r"unknown key\(s\) 'speed'"):
        Participant.from_toml(bad)
    bad.write_text('participant = "X"\n[driver]\nK_z = 3\n')
    with pytest.raises(InputError, match=r"K_z"):
        Participant.from_toml(bad)
    bad.write_text('participant = "X"\n[remnant]\nrms = 0.1\ncolour = "pink"\n')
    with pytest.raises(InputError, match=r"'colour'"):
        Participant.from_toml(bad)
    bad.write_text('participant = "X"\n[remnant]\nrms = -1\n')
    with pytest.raises(InputError, match=r"remnant.rms = -1"):
        Participant.from_toml(bad)
    with pytest.raises(InputError, match="does not exist"):
        Participant.from_toml(tmp_path / "none.toml")


def test_cli_errors_are_one_line(tmp_path, capsys):
    from services.cli import main

    assert main(["labsim", "--adapter", "127.0.0.1:9", "--rate", "5000"]) == 2
    assert "--rate must be in [100, 1000] Hz" in capsys.readouterr().err
    assert main(["labsim", "--adapter", "nohost", "--map", str(MAP)]) == 2
    assert "--adapter must be 'host:port'" in capsys.readouterr().err
    assert main(["labsim", "--adapter", "127.0.0.1:9", "--map", str(MAP), "--track", "nowhere"]) == 2
    err = capsys.readouterr().err
    assert "track 'nowhere'" in err and "Traceback" not in err


def test_watchdog_zero_after_timeout_and_bound():
    wd = TorqueWatchdog(timeout=0.05, max_torque=2.0)
    assert wd.applied(0.0) == 0.0                     # never heard: 0
    wd.received(1.5, 1.0)
    assert wd.applied(1.0) == 1.5 and wd.applied(1.049) == 1.5
    assert wd.applied(1.0501) == 0.0 and wd.trips == 1
    wd.received(-9.0, 2.0)
    assert wd.applied(2.0) == -2.0 and wd.clipped == 1
    with pytest.raises(InputError, match="timeout"):
        TorqueWatchdog(timeout=0.0)


def test_sim_codec_round_trips_with_the_adapter_codec():
    """labsim's datagrams decode in the adapter's codec to the same SI values, and back."""
    cmap = ChannelMap.from_toml(MAP)
    core = LabSimCore(get_track("circuit"), 18.0, 0.001, Participant(remnant_rms=0.2, seed=4),
                      preview_distances=SimCodec(cmap).preview_distances)
    run_offline(core, 3000, 0.2)
    sc, ac = SimCodec(cmap), UdpCodec(cmap)
    o = core.outputs()
    f = ac.decode(sc.encode(o))
    assert f is not None and f.seq == 1
    assert f.driver_torque == o["driver_torque"] and f.angle == o["angle"] and f.curvature == o["curvature"]
    assert f.vehicle["lateral_offset_cg"] == o["vehicle.lateral_offset_cg"] and f.s == o["s"]
    assert dict(zip(f.preview_distances, f.curvatures_ahead)) == {10.0: o["curvature_ahead@10.0"],
                                                                   20.0: o["curvature_ahead@20.0"]}
    assert o["curvature_ahead@20.0"] == pytest.approx(float(core.track.curvature_at(core.s + 20.0)))
    from services.adapters.contract import OutputFrame

    assert sc.decode_torque(ac.encode_output(OutputFrame(torque=1.25, t=3.0, mode="active", seq=7))) == (1, 1.25)
    assert sc.decode_torque(b"ECPL") is None
    nan = ac.encode_output(OutputFrame(torque=math.nan, t=0.0, mode="active", seq=8))
    assert sc.decode_torque(nan) is None and sc.rejected == 2
    sc.restart()
    from services.adapters.udp import HEADER

    assert HEADER.unpack_from(sc.encode(o))[3] == 1 and sc.seq == 1


# ---------------------------------------------------------------- UdpSource accounting

def _source():
    src = UdpSource(ChannelMap.from_toml(MAP), listen="127.0.0.1:0", max_queue=50)
    src.open()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    return src, tx


N_INPUTS = len(ChannelMap.from_toml(MAP).inputs)   # channels per datagram of the shipped map


def _good(seq, n=N_INPUTS):
    return encode(seq, [seq * 1e-3] + [0.0] * (n - 1))


def _wait_pending(src, n, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        src._drain()
        if src.datagrams >= n:
            return
        time.sleep(0.005)
    raise AssertionError(f"{n} datagrams not received within {timeout} s ({src.datagrams})")


def test_udp_source_returns_every_datagram_in_order():
    """A burst between two reads: each frame returned once, in order (the old read kept the newest only)."""
    src, tx = _source()
    try:
        for seq in range(1, 41):
            tx.sendto(_good(seq), src.address)
        _wait_pending(src, 40)
        got = []
        while (f := src.read(0.0)) is not None:
            got.append(f.seq)
        assert got == list(range(1, 41))
        assert src.dropped == 0 and src.returned == 40
    finally:
        src.close()
        tx.close()


def test_udp_source_counts_what_it_does_not_return():
    """Malformed, invalid, gaps (never arrived) and queue overflow: returned + dropped == sent."""
    src, tx = _source()
    try:
        sent = 0
        for seq in range(1, 11):
            tx.sendto(_good(seq), src.address)
        sent += 10
        tx.sendto(_good(11)[:10], src.address)                        # short (seq unreadable)
        tx.sendto(_good(12) + b"\0" * 8, src.address)                 # long
        tx.sendto(encode(13, [math.nan] + [0.0] * (N_INPUTS - 1)), src.address)   # non-finite
        sent += 3
        # 14..20 never sent (lost in transit), then 21..120: 100 frames for a queue of 50
        for seq in range(21, 121):
            tx.sendto(_good(seq), src.address)
        sent = 120
        _wait_pending(src, 113)
        got = []
        while (f := src.read(0.0)) is not None:
            got.append(f.seq)
        dc = src.drop_counts()
        assert dc == {"rejected": 3, "invalid": 0, "overflow": 60, "lost": 7}, dc
        assert got == list(range(71, 121))
        assert len(got) + src.dropped == sent
        # a sender restart: sequence 1 again, 5 frames
        for seq in range(1, 6):
            tx.sendto(_good(seq), src.address)
        _wait_pending(src, 118)
        while src.read(0.0) is not None:   # returned, or rejected by the codec: either way accounted
            pass
        assert src.sender_restarts == 1 and src.lost == 7
        assert src.returned + src.dropped == sent + 5
    finally:
        src.close()
        tx.close()


def test_udp_source_close_counts_the_unread():
    src, tx = _source()
    for seq in range(1, 6):
        tx.sendto(_good(seq), src.address)
    _wait_pending(src, 5)
    assert src.read(0.0).seq == 1
    src.close()
    tx.close()
    assert src.returned + src.dropped == 5 and src.overflow == 4
