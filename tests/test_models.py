"""Vehicle-road and driver models against REFERENCE section 1 check figures (to 0.5 %)."""

import math

import numpy as np
import pytest

from services.driver.model import driver_vehicle_road, dvr_design_ss, driver_ss
from services.driver.params import DriverParams, INTEGRAL, driver_of
from services.driver.stepper import DriverStepper, FastDriver
from services.vehicle.model import INPUTS, OUTPUTS, vehicle_road_ss
from services.vehicle.params import LS2N, SCANER, ParameterError, VehicleParams, vehicle_of
from services.vehicle.stepper import FastVehicle, VehicleStepper


def steady_state(model, rho=0.01):
    u = np.zeros(model.B.shape[1])
    u[model.input_index("curvature")] = rho
    u[model.input_index("far_curvature")] = rho
    x = np.linalg.solve(model.A, -model.B @ u)
    return dict(zip(model.outputs, model.C @ x + model.D @ u))


def test_vehicle_open_loop_eigenvalues():
    sys = vehicle_road_ss(LS2N, 18.0)
    eig = np.sort(np.linalg.eigvals(sys.A).real)
    expected = np.sort([0, 0, -112.1, -11.7, -5.83, -1.91])
    np.testing.assert_allclose(eig, expected, rtol=5e-3, atol=1e-9)
    assert list(sys.input_labels) == list(INPUTS)
    assert list(sys.output_labels) == list(OUTPUTS)


def test_dvr_eigenvalues():
    m = driver_vehicle_road(LS2N, DriverParams(), 18.0)
    assert m.A.shape == (9, 9)
    eig = np.linalg.eigvals(m.A)
    expected = [-112.5, -50.1, -11.5 + 6.0j, -11.5 - 6.0j, -2.29 + 2.50j, -2.29 - 2.50j,
                -1.00 + 2.53j, -1.00 - 2.53j, -0.359]
    for e in expected:
        assert np.min(np.abs(eig - e)) / abs(e) < 5e-3, (e, eig)


def test_steady_state_on_a_bend():
    y = steady_state(driver_vehicle_road(LS2N, DriverParams(), 18.0))
    assert math.degrees(y["steering_angle"]) == pytest.approx(27.17, rel=5e-3)
    assert y["driver_torque"] == pytest.approx(4.087, rel=5e-3)
    assert y["aligning_torque"] == pytest.approx(4.087, rel=5e-3)
    assert y["yaw_rate"] == pytest.approx(0.18, rel=5e-3)
    assert y["heading_error"] == pytest.approx(0.0078, rel=5e-3)
    assert y["lateral_offset"] == pytest.approx(0.248, rel=5e-3)
    assert y["lateral_offset_cg"] == pytest.approx(0.209, rel=5e-3)
    # a_y = v (beta' + r) = v^2 rho in steady state
    assert y["lateral_acceleration"] == pytest.approx(18.0**2 * 0.01, rel=1e-9)


def test_integral_driver_removes_the_assistance_dependence():
    # y_CG = -7.8 rho independent of a constant assistance torque (REFERENCE section 4)
    m = driver_vehicle_road(LS2N, INTEGRAL, 18.0)
    assert m.A.shape == (10, 10)
    assert np.all(np.linalg.eigvals(m.A).real < 0)
    y0 = steady_state(m)
    u = np.zeros(m.B.shape[1]); u[m.input_index("assist_torque")] = 1.0
    x = np.linalg.solve(m.A, -m.B @ u)
    assert abs((m.C @ x)[m.output_index("lateral_offset_cg")]) < 1e-9
    assert y0["lateral_offset_cg"] == pytest.approx(-7.8 * 0.01, rel=2e-2)


def test_nominal_driver_trade_off_with_assistance():
    # y_CG = 20.9 rho + 0.40 Gamma_a (REFERENCE section 4)
    m = driver_vehicle_road(LS2N, DriverParams(), 18.0)
    u = np.zeros(m.B.shape[1]); u[m.input_index("assist_torque")] = 1.0
    x = np.linalg.solve(m.A, -m.B @ u)
    assert (m.C @ x)[m.output_index("lateral_offset_cg")] == pytest.approx(0.40, rel=2e-2)


def test_split_form_equals_pade_at_low_frequency():
    # closing the split form with a Pade delay by hand reproduces the Pade model's DC gain
    pade = driver_vehicle_road(LS2N, DriverParams(), 18.0, "pade")
    split = driver_vehicle_road(LS2N, DriverParams(), 18.0, "split")
    ic, idl = split.output_index("command"), split.input_index("delayed_command")
    # without delay dynamics at DC delta_sw = u_v: close the loop statically
    A = split.A + np.outer(split.B[:, idl], split.C[ic]) / (1 - split.D[ic, idl])
    u = np.zeros(split.B.shape[1]); u[split.input_index("curvature")] = 0.01; u[split.input_index("far_curvature")] = 0.01
    B = split.B + np.outer(split.B[:, idl], split.D[ic]) / (1 - split.D[ic, idl])
    x = np.linalg.solve(A, -B @ u)
    ys = dict(zip(split.outputs, split.C @ x))
    yp = steady_state(pade)
    assert ys["steering_angle"] == pytest.approx(yp["steering_angle"], rel=1e-9)


def test_design_model_inputs():
    sys = dvr_design_ss()
    assert list(sys.input_labels) == ["assist_torque", "curvature", "wind_force"]
    assert driver_ss().nstates == 3


def test_scaner_set_and_toml(tmp_path):
    assert SCANER.B_s == 0.57 and SCANER.M == 1834.9
    f = tmp_path / "v.toml"
    f.write_text('base = "scaner"\nM = 1500.0\n')
    p = VehicleParams.from_toml(f)
    assert p.M == 1500.0 and p.I_z == SCANER.I_z


@pytest.mark.parametrize("text, needle", [
    ("M = 1500.0\nmass = 3\n", "unknown vehicle parameter(s) 'mass'"),
    ("M = -1.0\n", "M must be a finite number > 0, got -1.0"),
    ("M = \"heavy\"\n", "M must be a number, got 'heavy'"),
    ("M = 1\n[[", "not valid TOML"),
])
def test_bad_parameters_name_the_field(tmp_path, text, needle):
    f = tmp_path / "v.toml"
    f.write_text(text)
    with pytest.raises(ParameterError, match=None) as err:
        VehicleParams.from_toml(f)
    assert needle in str(err.value)


def test_bad_speed():
    with pytest.raises(ParameterError, match="speed must be a finite number > 0, got 0"):
        vehicle_road_ss(LS2N, 0)
    with pytest.raises(ParameterError, match="driver parameter T_N must be > 0"):
        DriverParams(T_N=0)
    with pytest.raises(ParameterError, match="unknown driver parameter"):
        DriverParams.from_mapping({"K_x": 1})


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_fast_steppers_match_numpy_steppers(dt):
    """The nodes' Python-float step maths (FastVehicle, FastDriver) is the steppers' to rounding."""
    from services.runtime.profile import RunProfile

    p = RunProfile()
    vs, ds = VehicleStepper(vehicle_of(p), p.speed, dt), DriverStepper(driver_of(p), p.speed, dt)
    fv, fd = FastVehicle(vs), FastDriver(ds)
    rng = np.random.default_rng(3)
    rho = rng.standard_normal(401) * 0.01
    force = fv.forcing(5.0, rho)
    x, xf, xd = tuple(vs.x), tuple(vs.x), tuple(ds.x)
    for k in range(400):
        tq = float(rng.standard_normal())
        vs.step(tq, 5.0, rho[k], 5.0, rho[k + 1])
        x = fv.step(x, tq, 5.0, rho[k], 5.0, rho[k + 1])
        xf = fv.step_forced(xf, tq, force[k])
        scale = 1.0 + np.max(np.abs(vs.x))
        assert np.max(np.abs(np.array(x) - vs.x)) <= 1e-12 * scale
        assert np.max(np.abs(np.array(xf) - vs.x)) <= 1e-12 * scale
        out = vs.outputs(5.0)
        gs, ycg, ay = fv.outputs(x, 5.0)
        assert gs == pytest.approx(out["aligning_torque"], rel=1e-12, abs=1e-12)
        assert ycg == pytest.approx(out["lateral_offset_cg"], rel=1e-12, abs=1e-12)
        assert ay == pytest.approx(out["lateral_acceleration"], rel=1e-12, abs=1e-12)
        u = rng.standard_normal(4) * 0.1
        ds.step(*u)
        xd = fd.step(xd, *u)
        assert np.max(np.abs(np.array(xd) - ds.x)) <= 1e-12 * (1.0 + np.max(np.abs(ds.x)))
        assert fd.torque(xd) == pytest.approx(ds.torque, rel=1e-12, abs=1e-12)
    assert np.max(np.abs(vs.x)) > 0 and np.max(np.abs(ds.x)) > 0
