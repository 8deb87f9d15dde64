"""Closed-loop simulator: REFERENCE check figures, discretisation, fast path, limits, bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from services.driver.model import driver_vehicle_road
from services.driver.params import DriverParams
from services.driver.stepper import remnant
from services.errors import InputError
from services.road.tracks import builtin_track, load_track
from services.laws import AffineLaw
from services.simulation import Scenario, simulate


@pytest.fixture(scope="module")
def livic(livic_path):
    return load_track(livic_path)


def test_driver_alone_on_livic_matches_reference(livic):
    # REFERENCE section 5: max 1.64, mean 0.174, std 0.291 m (Pade form, FOH, 100 Hz), within 5 %
    ind = simulate(Scenario(track=livic, speed=18.0, dt=0.01)).indicators()
    assert ind["lateral_error_max_m"] == pytest.approx(1.64, rel=0.05)
    assert ind["lateral_error_mean_m"] == pytest.approx(0.174, rel=0.05)
    assert ind["lateral_error_std_m"] == pytest.approx(0.291, rel=0.05)
    assert ind["driver_torque_peak_Nm"] == pytest.approx(22.0, rel=0.05)


def test_exact_delay_changes_little(livic):
    pade = simulate(Scenario(track=livic, dt=0.01, delay="pade")).indicators()
    exact = simulate(Scenario(track=livic, dt=0.01, delay="exact")).indicators()
    for k in ("lateral_error_max_m", "lateral_error_mean_m", "lateral_error_std_m"):
        assert exact[k] == pytest.approx(pade[k], rel=5e-3)


def test_converges_with_the_sample_time():
    track = builtin_track("circuit")
    a = simulate(Scenario(track=track, dt=0.01))
    b = simulate(Scenario(track=track, dt=0.001))
    yb = b["lateral_offset_cg"][::10]
    n = min(yb.size, a.steps)
    ya, yb = a["lateral_offset_cg"][:n], yb[:n]
    assert np.max(np.abs(ya - yb)) < 1e-3 * np.max(np.abs(yb))


def test_steady_state_on_the_bend_equals_the_model():
    track = builtin_track("bend")
    r = simulate(Scenario(track=track, dt=0.01, speed=18.0))
    m = driver_vehicle_road(speed=18.0)
    u = np.zeros(m.B.shape[1]); u[m.input_index("curvature")] = u[m.input_index("far_curvature")] = 0.01
    y = m.C @ np.linalg.solve(m.A, -m.B @ u)
    mid = np.argmin(np.abs(r["s"] - 500.0))  # deep in the 400 m arc
    assert r["lateral_offset_cg"][mid] == pytest.approx(y[m.output_index("lateral_offset_cg")], rel=1e-2)
    assert r["driver_torque"][mid] == pytest.approx(y[m.output_index("driver_torque")], rel=1e-2)


class _Law:
    """A corrective assistance plus a large square-wave feedforward that hits both limits."""

    name = "test"

    def affine(self, ctx):
        K = -2.0 * np.array([0, 0, 1.0, 0.2, 0, 0])
        pulses = 5.0 * ((ctx.t % 10.0) < 1.0)
        g = 1.5 * np.sin(2 * np.pi * 0.1 * ctx.t) + pulses
        return AffineLaw(K=K, g=g, parts={"feedforward_torque": g})


@pytest.mark.parametrize("delay, scheme", [("pade", "monolithic"), ("exact", "monolithic"), ("exact", "cosim")])
def test_fast_path_equals_step_by_step_and_respects_limits(delay, scheme):
    sc = Scenario(track=builtin_track("circuit"), dt=0.01, duration=40.0, assist=_Law(), delay=delay,
                  scheme=scheme, torque_cap=3.0, torque_slew=20.0, remnant_rms=0.2, seed=4)
    fast, slow = simulate(sc), simulate(sc, force_steps=True)
    assert fast.linear_fraction > 0.3
    for name in ("lateral_offset_cg", "driver_torque", "assist_torque"):
        np.testing.assert_allclose(fast[name], slow[name], atol=1e-9)
    a = fast["assist_torque"]
    assert np.max(np.abs(a)) <= 3.0 + 1e-12
    assert np.max(np.abs(np.diff(a))) <= 20.0 * 0.01 + 1e-12
    assert fast["assist_limited"].sum() > 10  # the limits really acted


def test_cosim_close_to_monolithic(livic):
    mono = simulate(Scenario(track=livic, dt=0.01)).indicators()
    cosim = simulate(Scenario(track=livic, dt=0.01, scheme="cosim", delay="exact")).indicators()
    assert cosim["lateral_error_max_m"] == pytest.approx(mono["lateral_error_max_m"], rel=0.02)
    assert cosim["lateral_error_mean_m"] == pytest.approx(mono["lateral_error_mean_m"], rel=0.02)


def test_remnant_is_seeded_and_scaled():
    r1 = remnant(200_000, 0.01, 0.2, 1.0, seed=7)
    r2 = remnant(200_000, 0.01, 0.2, 1.0, seed=7)
    np.testing.assert_array_equal(r1, r2)
    assert np.sqrt(np.mean(r1**2)) == pytest.approx(0.2, rel=0.05)
    assert not np.array_equal(r1, remnant(200_000, 0.01, 0.2, 1.0, seed=8))
    sim = simulate(Scenario(track=builtin_track("straight"), dt=0.01, remnant_rms=0.2, seed=7))
    assert np.std(sim["lateral_offset_cg"]) > 0


def test_side_wind_pushes_the_car():
    r = simulate(Scenario(track=builtin_track("straight"), dt=0.01, duration=10.0,
                          wind=lambda t: np.where(t > 1.0, 500.0, 0.0)))
    assert np.max(np.abs(r["lateral_offset_cg"])) > 0.01


def test_integral_driver_variant_runs(livic):
    ind = simulate(Scenario(track=livic, driver=DriverParams(K_i=0.5))).indicators()
    # REFERENCE section 4: max 1.59, mean 0.156, std 0.276 m
    assert ind["lateral_error_max_m"] == pytest.approx(1.59, rel=0.05)
    assert ind["lateral_error_mean_m"] == pytest.approx(0.156, rel=0.05)


@pytest.mark.parametrize("kwargs, needle", [
    ({"speed": 0.0}, "speed must be finite, > 0.0; got 0.0"),
    ({"speed": float("nan")}, "speed must be finite"),
    ({"dt": 0.0}, "dt must be finite"),
    ({"dt": 0.5}, "dt must be finite, > 0.0 and <= 0.05; got 0.5"),
    ({"delay": "none"}, "delay must be one of pade, exact, got 'none'"),
    ({"scheme": "x"}, "scheme must be one of"),
    ({"remnant_rms": -1.0}, "remnant_rms must be finite, >= 0.0"),
    ({"duration": -3.0}, "duration must be finite"),
])
def test_bad_scenarios(kwargs, needle):
    with pytest.raises(InputError) as err:
        simulate(Scenario(track=builtin_track("straight"), **kwargs))
    assert needle in str(err.value)


def test_cli_simulate_json_and_csv(tmp_path):
    out, csv = tmp_path / "o.json", tmp_path / "o.csv"
    p = subprocess.run([sys.executable, "-m", "services.cli", "simulate", "--track", "circuit", "--speed", "18",
                        "--assist", "none", "--duration", "20", "--json", str(out), "--csv", str(csv)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    data = json.loads(out.read_text())
    for key in ("lateral_error_max_m", "lateral_error_mean_m", "lateral_error_std_m", "T_co", "T_res", "T_cont",
                "P_m", "P_c", "sim_duration_s", "steps", "wall_s"):
        assert key in data
    assert data["steps"] == 2000 and data["sim_duration_s"] == pytest.approx(20.0)
    header = csv.read_text().splitlines()[0]
    assert "lateral_offset_cg [m]" in header and "driver_torque [N m]" in header
    assert len(csv.read_text().splitlines()) == 2001


@pytest.mark.parametrize("args, needle", [
    (["--speed", "-1"], "speed must be finite, > 0.0; got -1.0"),
    (["--track", "missing.csv"], "track file 'missing.csv' does not exist"),
    (["--assist", "nope"], "unknown law 'nope'"),
    (["--assist", "shared", "--alpha-ant", "2"], "alpha_ant = 2.0 must be a number in [0, 1]"),
    (["--alpha-ant", "0.3"], "unknown option(s) 'alpha_ant' of law 'none'; valid: (none)"),
])
def test_cli_bad_input_is_one_line(args, needle):
    p = subprocess.run([sys.executable, "-m", "services.cli", "simulate", *args], capture_output=True, text=True)
    assert p.returncode == 2
    assert needle in p.stderr and "Traceback" not in p.stderr
