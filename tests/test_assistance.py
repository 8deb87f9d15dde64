"""Shared controller, laws, design files, schedules, CLI of the assistance room."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.assistance.controller import SharedController
from services.assistance.design import DesignSpec, load_gains, run_design, save_gains
from services.assistance.design_model import Weights, WeightsError, design_plant
from services.assistance.generator import consistent_references, exact_generator, steady_state_generator
from services.assistance.schedule import build_schedule, load_schedule
from services.cli import main
from services.driver.params import DriverParams
from services.errors import InputError
from services.road.tracks import track_from_segments
from services.assistance.laws import make_law
from services.simulation import Scenario, simulate

TRACK = track_from_segments("test", [(60.0, 0.0, 0.0), (80.0, 0.0, 0.02), (80.0, 0.02, 0.02), (60.0, 0.02, 0.0),
                                     (80.0, 0.0, -0.015), (60.0, -0.015, 0.0), (50.0, 0.0, 0.0)])


@pytest.fixture(scope="module")
def design():
    return run_design(DesignSpec(starts=2), bounds=False)


def test_weights_validation(tmp_path):
    with pytest.raises(WeightsError, match="c2"):
        Weights(c2=-1.0)
    f = tmp_path / "w.toml"
    f.write_text("[weights]\nc1 = 200\nc4 = -3\n")
    with pytest.raises(WeightsError, match=r"w\.toml.*c4"):
        Weights.from_toml(f)
    f.write_text("c1 = 100\nbogus = 1\n")
    with pytest.raises(WeightsError, match="bogus"):
        Weights.from_toml(f)
    f.write_text("c1 = 100\nc_da = -4\n")
    w = Weights.from_toml(f)
    assert w.c1 == 100 and w.c_da == -4 and w.Qz()[4, 5] == -4


def test_generators_static_gains():
    gen = exact_generator()
    ss = steady_state_generator()
    # same steady torque, slip, yaw rate and steering angle; consistent y_CG_ref = 0
    assert np.allclose(gen.dc_gain()[[0, 1, 2, 5]], ss.D[[0, 1, 2, 5]], rtol=1e-6)
    c = consistent_references(gen, 5.0)
    g = c.dc_gain()
    assert g[4] - 5.0 * g[3] == pytest.approx(0.0, abs=1e-9)
    assert g[6] == pytest.approx(0.0, abs=1e-9)


def test_generator_run_matches_stepper():
    gen = exact_generator()
    rho = 0.01 * np.sin(np.linspace(0, 6, 400)) ** 2
    g, x = gen.run(rho, 0.01)
    st = gen.stepper(0.01)
    for k in range(rho.size):
        gk, xk = st.step(rho[k])
        assert gk == pytest.approx(g[k], rel=1e-9, abs=1e-12)
        assert np.allclose(xk, x[k], rtol=1e-9, atol=1e-12)


def test_unstable_generator_rejected():
    from services.assistance.generator import LinearGenerator

    bad = LinearGenerator(A=np.array([[0.5]]), B=np.array([1.0]), C=np.ones((7, 1)), D=np.zeros(7), name="bad")
    with pytest.raises(InputError, match="unstable"):
        design_plant(generator=bad)


def test_unstable_design_model_rejected():
    with pytest.raises(InputError, match="design model unstable"):
        design_plant(dp=DriverParams(K_i=3.0))


def test_controller_stepwise_bounded_and_matches_simulation(design):
    law = SharedController(design.K, exact_generator(), 0.5, cap=0.5, slew=5.0)
    sc = Scenario(track=TRACK, speed=18.0, dt=0.01, assist=law, torque_cap=0.5, torque_slew=5.0,
                  remnant_rms=0.2, seed=3)
    r = simulate(sc)
    assert np.max(np.abs(r["assist_torque"])) <= 0.5 + 1e-12
    assert r["assist_limited"].any()  # the bounds acted
    law.reset(0.01)
    X = np.column_stack([r[n] for n in ("slip_angle", "yaw_rate", "heading_error", "lateral_offset",
                                        "steering_angle", "steering_rate")])
    a = np.array([law.step(X[k], r["curvature"][k]) for k in range(X.shape[0])])
    assert np.max(np.abs(a - r["assist_torque"])) < 1e-8
    # absurd states: still bounded by cap and slew
    law.reset(0.01)
    prev = 0.0
    for k in range(50):
        t = law.step(np.full(6, 1e6 * (-1) ** k), 0.05)
        assert abs(t) <= 0.5 and abs(t - prev) <= 5.0 * 0.01 + 1e-12
        prev = t
    # a non-finite state after the cap: the command is 0, reached at the slew rate, never a NaN
    for _ in range(30):
        law.step(np.full(6, 1e6), 0.05)
    at_cap = law.step(np.full(6, 1e6), 0.05)
    assert abs(at_cap) == 0.5
    seen = [law.step(np.full(6, np.nan), 0.05) for _ in range(30)]
    assert all(np.isfinite(seen)) and np.all(np.abs(np.diff([at_cap] + seen)) <= 5.0 * 0.01 + 1e-12)
    assert seen[-1] == 0.0
    with pytest.raises(InputError):
        law.step(np.zeros(5), 0.0)


def test_laws_registered_and_distinct(design, tmp_path):
    g = tmp_path / "g.json"
    save_gains(design, g)
    res = {}
    for name in ("shared", "feedforward", "feedback", "rajamani"):
        law = make_law(name, speed=18.0, alpha_ant=0.5, alpha_comp=0.5, gains=str(g))
        r = simulate(Scenario(track=TRACK, speed=18.0, dt=0.01, assist=law, remnant_rms=0.2, seed=2))
        res[name] = r["assist_torque"]
        if name == "feedback":
            # exact generator, no remnant: the loop follows x_ref exactly, the feedback stays silent
            quiet = simulate(Scenario(track=TRACK, speed=18.0, dt=0.01, assist=law))["assist_torque"]
            assert np.max(np.abs(quiet)) < 1e-8
        assert np.all(np.isfinite(res[name])) and np.max(np.abs(res[name])) > 0.05
    assert not np.allclose(res["shared"], res["feedforward"])
    assert not np.allclose(res["shared"], res["rajamani"])
    gf = load_gains(g)
    assert np.allclose(gf.K, design.K)


def test_gains_file_errors(tmp_path):
    f = tmp_path / "x.json"
    f.write_text(json.dumps({"kind": "something-else", "version": 1}))
    with pytest.raises(InputError, match="kind"):
        load_gains(f)
    f.write_text(json.dumps({"kind": "ecopilot.assistance.gains", "version": 99, "K": [0] * 6}))
    with pytest.raises(InputError, match="version"):
        load_gains(f)


def test_schedule_interpolation(tmp_path):
    sch = build_schedule(DesignSpec(starts=2), speeds=(14.0, 22.0), levels=(0.3, 0.6))
    assert np.all(sch.margin >= 0.5 - 1e-9)
    assert np.allclose(sch.gains(14.0, 0.3), sch.K[0, 0])
    assert np.allclose(sch.gains(22.0, 0.6), sch.K[1, 1])
    mid = sch.gains(18.0, 0.45)
    assert np.allclose(mid, sch.K.mean(axis=(0, 1)))
    assert np.allclose(sch.gains(16.0, 0.3), 0.75 * sch.K[0, 0] + 0.25 * sch.K[1, 0])
    with pytest.raises(InputError, match="outside"):
        sch.gains(40.0, 0.5, extrapolate=False)
    f = tmp_path / "s.json"
    sch.save(f)
    back = load_schedule(f)
    assert np.allclose(back.gains(18.0, 0.45), mid)
    chk = back.check(18.0, 0.45)
    assert chk["stable"]
    # a schedule file is accepted by the laws as --gains, interpolated at the run's speed and level
    law = make_law("shared", speed=18.0, alpha_ant=0.45, gains=str(f))
    assert np.allclose(law.K, mid)


def test_cli_design_json_and_errors(tmp_path, capsys):
    out = tmp_path / "d.json"
    gains = tmp_path / "g.json"
    rc = main(["design", "--starts", "2", "--driver", "integral", "--json", str(out), "--gains", str(gains)])
    assert rc == 0
    d = json.loads(out.read_text())
    for k in ("K", "h2_norm", "input_modulus_margin", "closed_loop_stable", "starts", "wall_s",
              "closed_loop_poles", "h2syn_lower_bound"):
        assert k in d
    assert len(d["K"]) == 6 and d["closed_loop_stable"] and d["input_modulus_margin"] >= 0.5 - 1e-9
    assert load_gains(gains).K.size == 6
    w = tmp_path / "neg.toml"
    w.write_text("c3 = -1\n")
    assert main(["design", "--weights", str(w), "--json", str(out)]) == 2
    assert "c3" in capsys.readouterr().err
    assert main(["design", "--mm-min", "1.5", "--starts", "2", "--json", str(out)]) == 2
    assert "best input modulus margin found" in capsys.readouterr().err


def test_compare_row_and_table():
    from services.assistance.compare import COLUMNS, Row, markdown_table, run_row

    spec = DesignSpec(starts=1, preview=0.5, ref_preview=0.5, preview_in_design=False)
    out, sim = run_row(Row("x", DriverParams(), "shared", spec), TRACK, 0.2, 1)
    for k in COLUMNS:
        assert k in out and np.isfinite(out[k])
    alone, _ = run_row(Row("alone", DriverParams(), "none", None), TRACK, 0.2, 1)
    assert alone["P_m"] == 0.0
    assert out["driver_torque_hf_rms_Nm"] > 0
    table = markdown_table([("x", out), ("alone", alone)])
    assert table.count("\n") == 3 and "| x |" in table


def test_design_gain_is_the_designs_k_kept_on_disk_and_remade_when_unreadable(tmp_path):
    """The assistance starts from the cached gain of its spec: the same K as the design itself,
    a second process reads it without python-control, a torn or foreign file is designed again,
    and another spec gets another file."""
    import subprocess
    import sys

    from _proc import REPO, env
    from services.assistance.design import DesignSpec, cached_design, design_gain

    spec = DesignSpec(starts=2)
    K = design_gain(spec, cache_dir=tmp_path)
    files = list(tmp_path.glob("design-*.json"))
    assert len(files) == 1 and np.array_equal(K, cached_design(spec).K)
    code = ("import sys; from services.assistance.design import DesignSpec, design_gain; "
            f"K = design_gain(DesignSpec(starts=2), cache_dir={str(tmp_path)!r}); "
            "print([float(k) for k in K], 'control' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env(),
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"{[float(k) for k in K]} False"
    for bad in ("{torn", '{"key": "another", "K": [1, 2, 3, 4, 5, 6]}'):
        files[0].write_text(bad)
        assert np.array_equal(design_gain(spec, cache_dir=tmp_path), K)
        assert json.loads(files[0].read_text())["key"] != "another"
    design_gain(spec.replace(alpha_ant=0.3), cache_dir=tmp_path)
    assert len(list(tmp_path.glob("design-*.json"))) == 2
