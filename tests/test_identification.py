"""Identification: accuracy on a known system with coloured noise, covariance, readers, errors, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.cli import main as cli_main
from services.errors import InputError
from services.identification import bench
from services.identification.dataset import DatasetError, from_arrays, read_csv, write_csv
from services.identification.recording import read_dataset
from services.identification.etfe import etfe
from services.identification.modelfile import ModelFileError, load_model, model_to_dict, save_model
from services.identification.oe import (IdentificationError, OEModel, coeffs_from_numerators, fit_percent,
                                        identify, newey_west, numerators_from_coeffs, regressors,
                                        sections_from_denominator)
from services.identification.order import order_report


@pytest.fixture(scope="module")
def case():
    """10 minutes at 100 Hz, 7 outputs, AR(2) noise at 15 dB SNR, and the identified model."""
    t, u, noisy, clean = bench.synthetic_case(10.0, seed=3)
    m = identify(u, noisy, 0.01, order=2)
    return t, u, noisy, clean, m


def test_known_system_poles_and_zeros_within_2_percent(case):
    *_, m = case
    err = bench.errors(m)
    assert err["pole_error_percent"] < 2.0, m.poles
    # the paper's Table 1 outputs (zero -0.64 inside the excited band)
    for o in ("driver_torque", "steering_angle"):
        z, _, k = m.zpk(o)
        kt, zt = bench.TRUE_NUM[o]
        assert abs(z[0] - zt) / abs(zt) < 0.02, (o, z)
        assert abs(k - kt) / abs(kt) < 0.02, (o, k)
    # every zero, including those beyond the fast pole (-3.3, -6), within 5 %
    assert err["zero_error_percent"] < 5.0, err
    # the same optimum from every start
    assert m.info["starts_within_1e-6"] == m.info["starts"]


def test_fit_on_validation_matches_noise_level(case):
    t, u, noisy, clean, m = case
    n_id = m.info["identification_samples"]
    assert m.info["fit_on"] == "validation" and n_id == round(0.7 * t.size)
    for o in noisy:
        # at 15 dB SNR the noise-free output scores 1 - 10^(-15/20) = 82 % against the data
        ideal = fit_percent(noisy[o][n_id:], clean[o][n_id:])
        assert m.fit[o] > ideal - 1.0, (o, m.fit[o], ideal)


def test_sandwich_larger_than_naive_under_coloured_noise(case):
    *_, m = case
    sw = np.sqrt(np.diag(m.cov))
    nv = np.sqrt(np.diag(m.cov_naive))
    assert np.all(np.isfinite(sw)) and m.info["nw_lag"] >= 2
    # AR(2) with positive correlation at short lags: the white-noise formula is too optimistic
    assert np.median(sw / nv) > 1.2
    # and the truth lies within 4 sandwich standard deviations of the estimate
    a_true = bench.TRUE_DEN[1:]
    assert np.all(np.abs(m.denominator[1:] - a_true) < 4 * sw[:2])


def test_newey_west_matches_direct_sum():
    rng = np.random.default_rng(0)
    G = rng.standard_normal((200, 3))
    L = 5
    direct = G.T @ G
    for lag in range(1, L + 1):
        w = 1 - lag / (L + 1)
        Gl = G[lag:].T @ G[:-lag]
        direct += w * (Gl + Gl.T)
    assert np.allclose(newey_west(G, L), direct, rtol=1e-12, atol=1e-10)


def test_foh_regressors_exact_against_python_control():
    import control

    dt = 0.01
    t = np.arange(3000) * dt
    u = np.interp(t, [0, 5, 9, 15, 30], [0, 0.02, -0.01, 0.03, 0.0])
    den = np.polymul(np.polymul([1, 0.7, 6.0], [1, 3.0]), [1, 12.0, 40.0])
    secs = sections_from_denominator(den)
    nums = np.array([[0, 0.5, -1, 3, 2.0], [1.0, 0, 0, 0, 5.0]])
    m = OEModel(outputs=("a", "b"), sections=secs, coeffs=coeffs_from_numerators(secs, nums), dt=dt)
    assert np.allclose(numerators_from_coeffs(secs, m.coeffs), nums)
    Y = m.simulate(u)
    for i in range(2):
        ref = control.forced_response(control.tf(nums[i], den), t, u).outputs   # FOH-exact lsim
        assert np.max(np.abs(Y[:, i] - ref)) < 1e-9 * np.max(np.abs(ref))


def test_high_order_fits_a_high_order_system():
    dt = 0.01
    t, u, _, _ = bench.synthetic_case(1.5, seed=1)
    den = np.polymul(np.polymul([1, 1.0, 6.0], [1, 0.4]), [1, 8.0, 30.0])
    secs = sections_from_denominator(den)
    nums = np.array([[0.0, 2.0, 5.0, 8.0, 10.0], [0.0, 0.0, 1.0, 3.0, 4.0]])
    truth = OEModel(outputs=("y1", "y2"), sections=secs, coeffs=coeffs_from_numerators(secs, nums), dt=dt)
    Y = truth.simulate(u)
    m = identify(u, {"y1": Y[:, 0], "y2": Y[:, 1]}, dt, order=5, covariance=False)
    assert min(m.fit.values()) > 99.0
    assert np.allclose(np.sort_complex(m.poles), np.sort_complex(np.roots(den)), rtol=1e-3)


# -- bad input -------------------------------------------------------------------------------

def test_bad_inputs_raise_named_errors():
    t = np.arange(2000) * 0.01
    u = 0.01 * np.sin(0.5 * t)
    y = np.sin(0.5 * t - 0.3)
    with pytest.raises(IdentificationError, match="order must be an integer in 1..6, got 7"):
        identify(u, {"driver_torque": y}, 0.01, order=7)
    with pytest.raises(IdentificationError, match="too few samples for order 6"):
        identify(u[:150], {"driver_torque": y[:150]}, 0.01, order=6)
    with pytest.raises(IdentificationError, match="not persistently exciting"):
        identify(np.zeros_like(u), {"driver_torque": y}, 0.01)
    with pytest.raises(IdentificationError, match="not persistently exciting"):
        identify(np.full_like(u, 0.01), {"driver_torque": y}, 0.01)
    yb = y.copy()
    yb[1234] = np.nan
    with pytest.raises(IdentificationError, match="driver_torque: non-finite value nan at sample 1234"):
        identify(u, {"driver_torque": yb}, 0.01)
    with pytest.raises(IdentificationError, match="split"):
        identify(u, {"driver_torque": y}, 0.01, split=1.5)
    assert issubclass(IdentificationError, InputError) and issubclass(DatasetError, InputError)


def _csv(tmp_path, text, name="d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_reader_errors_name_row_column_value(tmp_path):
    head = "t [s],curvature [1/m],driver_torque [N m]\n"
    with pytest.raises(DatasetError, match=r"line 3, column driver_torque: nan is not finite"):
        read_csv(_csv(tmp_path, head + "0,0,0\n0.01,0.001,nan\n0.02,0,0\n"))
    with pytest.raises(DatasetError, match=r"line 2, column curvature: 'abc' is not a number"):
        read_csv(_csv(tmp_path, head + "0,abc,0\n"))
    with pytest.raises(DatasetError, match=r"unknown column 'speed'"):
        read_csv(_csv(tmp_path, "t,curvature,driver_torque,speed\n0,0,0,1\n"))
    with pytest.raises(DatasetError, match=r"missing column\(s\) driver_torque"):
        read_csv(_csv(tmp_path, "t,curvature,yaw_rate\n0,0,0\n"))
    with pytest.raises(DatasetError, match=r"steering_angle is in 'deg', expected SI 'rad'"):
        read_csv(_csv(tmp_path, "t,curvature,driver_torque,steering_angle [deg]\n0,0,0,0\n"))
    with pytest.raises(DatasetError, match=r"line 3: 2 fields, the header has 3"):
        read_csv(_csv(tmp_path, head + "0,0,0\n0.01,0\n"))
    with pytest.raises(DatasetError, match=r"line 4: t = 0.0 s is not after"):
        read_csv(_csv(tmp_path, head + "0,0,0\n0.01,0,0\n0,0,0\n"))
    with pytest.raises(DatasetError, match="unknown data format '.txt'"):
        read_dataset(_csv(tmp_path, head, "d.txt"))


def test_csv_nonuniform_resampled_with_note_or_rejected(tmp_path):
    t = np.cumsum(np.r_[0.0, np.full(499, 0.01)])
    t[200:] += 0.004                                    # one 14 ms step
    rows = "\n".join(f"{a:.6f},{0.01 * math.sin(a):.8f},{math.cos(a):.8f}" for a in t)
    p = _csv(tmp_path, "t,curvature,driver_torque\n" + rows + "\n")
    ds = read_csv(p)
    assert ds.notes and "resampled" in ds.notes[0]
    assert np.allclose(np.diff(ds.t), 0.01) and ds.sha256 and len(ds.sha256) == 64
    with pytest.raises(DatasetError, match="line 202: non-uniform sampling"):
        read_csv(p, resample="reject")


def test_csv_roundtrip_and_provenance(tmp_path, case):
    t, u, noisy, _, _ = case
    ds = from_arrays(t[:3000], u[:3000], {k: v[:3000] for k, v in noisy.items()})
    p = write_csv(ds, tmp_path / "x.csv")
    back = read_dataset(p)
    assert back.samples == 3000 and back.notes == []
    assert np.allclose(back.outputs["yaw_rate"], ds.outputs["yaw_rate"], rtol=1e-8, atol=1e-12)
    prov = back.provenance()
    assert prov["source"] == str(p) and prov["t_start"] == 0.0 and abs(prov["t_end"] - 29.99) < 1e-9


def _record(path, sig, topics=("vehicle", "road", "driver"), n=None):
    from schemas import driver_pb2, vehicle_pb2
    from services.bus import keys
    from services.recorder.writer import RecordingWriter

    n = sig["t"].size if n is None else n
    w = RecordingWriter(path)
    t0 = 1_700_000_000_000_000_000
    for k in range(n):
        ns = t0 + int(round(sig["t"][k] * 1e9))
        if "vehicle" in topics:
            m = vehicle_pb2.VehicleState(**{f: float(sig[f][k]) for f in ("slip_angle", "yaw_rate", "heading_error",
                                                                          "lateral_offset", "steering_angle",
                                                                          "steering_rate")})
            m.header.sim_time = float(sig["t"][k])
            m.header.seq = k
            w.write(keys.vehicle_state("sim"), m.SerializeToString(), ns)
        if "road" in topics:
            m = vehicle_pb2.RoadPreview(curvature=float(sig["curvature"][k]))
            m.header.sim_time = float(sig["t"][k])
            m.header.seq = k
            w.write(keys.road_preview("sim"), m.SerializeToString(), ns + 1000)
        if "driver" in topics:
            m = driver_pb2.DriverInput(torque=float(sig["driver_torque"][k]))
            m.header.sim_time = float(sig["t"][k])
            m.header.seq = k
            w.write(keys.driver_input("sim"), m.SerializeToString(), ns + 2000)
    w.close()
    return path


@pytest.fixture(scope="module")
def driver_signals():
    from services.identification.experiments import driver_alone

    return driver_alone("circuit", 18.0)


def test_join_segments_keeps_each_parts_segments_in_time_order_and_refuses_overlap():
    """The parts of one trial as segments of one dataset: bounds over all of them (a part's own
    segments kept), the common sample time, one-line errors for parts that overlap or differ."""
    from services.identification.dataset import Dataset, join_segments

    def part(t0, n, bounds=None, dt=0.01, outs=("driver_torque",)):
        t = t0 + dt * np.arange(n)
        return Dataset(t=t, curvature=np.sin(t), outputs={o: np.cos(t) for o in outs}, source=f"p{t0:g}",
                       sha256=f"sha{t0:g}", bounds=None if bounds is None else np.asarray(bounds), sample_time=dt)

    a, b = part(0.0, 300, bounds=[0, 100, 300]), part(5.0, 200)
    j = join_segments([a, b])
    assert j.segment_bounds.tolist() == [0, 100, 300, 500] and j.samples == 500 and j.dt == 0.01
    assert np.array_equal(j.t[300:], b.t) and j.sha256 == "sha0"
    assert [x["source"] for x in j.window["parts"]] == ["p0", "p5"] and j.source == "p0 + p5"
    assert join_segments([a]) is a
    with pytest.raises(DatasetError, match="before p0 ends"):
        join_segments([a, part(2.0, 100)])
    with pytest.raises(DatasetError, match="sampled at 0.02 s"):
        join_segments([a, part(5.0, 100, dt=0.02)])
    with pytest.raises(DatasetError, match="has outputs"):
        join_segments([a, part(5.0, 100, outs=("yaw_rate",))])
    with pytest.raises(DatasetError, match="no dataset"):
        join_segments([])


def test_mcap_recording_reads_into_the_same_dataset(tmp_path, driver_signals):
    sig = driver_signals
    n = 6000
    p = _record(tmp_path / "run.mcap", sig, n=n)
    ds = read_dataset(p)
    assert ds.samples == n and abs(ds.dt - 0.01) < 1e-12 and len(ds.sha256) == 64
    for o in ("driver_torque", "yaw_rate", "steering_rate"):
        assert np.allclose(ds.outputs[o], sig[o][:n], rtol=0, atol=1e-12)
    assert np.allclose(ds.curvature, sig["curvature"][:n], atol=1e-15)
    from services.identification.oe import identify_dataset

    m = identify_dataset(ds, order=2, covariance=False)
    assert m.provenance["source"] == str(p) and m.fit["steering_angle"] > 80


def test_mcap_missing_channels_named(tmp_path, driver_signals):
    p = _record(tmp_path / "veh.mcap", driver_signals, topics=("vehicle",), n=50)
    with pytest.raises(DatasetError, match=r"lacks the channel\(s\) driver/input, road/preview"):
        read_dataset(p)
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(DatasetError, match="x.mcap"):
        read_dataset(bad)


# -- model file ------------------------------------------------------------------------------

def test_model_file_roundtrip_and_errors(tmp_path, case):
    *_, m = case
    p = save_model(m, tmp_path / "m.json")
    back = load_model(p)
    assert back.outputs == m.outputs and back.order == 2
    assert np.allclose(back.numerators, m.numerators) and np.allclose(back.cov, m.cov)
    tf = back.tf("driver_torque")
    assert np.allclose(np.sort(tf.poles().real), np.sort(m.poles.real))
    ss = back.ss()
    w = np.array([0.1, 1.0, 10.0])
    assert np.allclose(ss(1j * w)[0, 0], tf(1j * w).ravel())
    doc = model_to_dict(m)
    for change, msg in [({"kind": "other"}, "kind is 'other'"),
                        ({"schema_version": 2}, "schema_version 2 is not supported"),
                        ({"denominator": [1.0, -1.0, 2.0]}, "not stable"),
                        ({"numerators": {"driver_torque": [1.0, 2.0]}}, "no entry for output 'slip_angle'")]:
        bad = dict(doc, **change)
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(ModelFileError, match=msg):
            load_model(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text("{ not json")
    with pytest.raises(ModelFileError, match="invalid JSON"):
        load_model(tmp_path / "bad.json")


# -- ETFE, order selection ---------------------------------------------------------------------

def test_etfe_tracks_the_true_response(case):
    t, u, noisy, _, _ = case
    e = etfe(u, {"driver_torque": noisy["driver_torque"]}, 0.01, gamma=30)
    assert e.factor == 25 and e.gamma == 30
    k, z = bench.TRUE_NUM["driver_torque"]
    sel = e.omega < 3.0
    G = k * (1j * e.omega[sel] - z) / np.polyval(bench.TRUE_DEN, 1j * e.omega[sel])
    err_db = np.abs(20 * np.log10(np.abs(e.response["driver_torque"][sel]) / np.abs(G)))
    assert np.median(err_db) < 1.5


def test_order_report_recommends_the_true_order():
    t, u, noisy, clean = bench.synthetic_case(2.0, seed=5, snr_db=25.0)
    noisy = {k: noisy[k] for k in ("driver_torque", "yaw_rate", "steering_angle")}
    rep = order_report(u, noisy, 0.01, orders=[1, 2, 3], starts=3)
    fits = [r["mean_fit"] for r in rep["orders"]]
    assert fits[1] > fits[0] + 5
    assert rep["recommended"] == 2, rep["reason"]


# -- CLI ------------------------------------------------------------------------------------

def test_cli_identify_json_model_plots(tmp_path, case, capsys):
    t, u, noisy, _, _ = case
    n = 12000
    ds = from_arrays(t[:n], u[:n], {k: noisy[k][:n] for k in ("driver_torque", "steering_angle")})
    p = write_csv(ds, tmp_path / "in.csv")
    out, mod, plots = tmp_path / "o.json", tmp_path / "m.json", tmp_path / "plots"
    rc = cli_main(["identify", str(p), "--order", "2", "--json", str(out), "--model", str(mod),
                   "--plots", str(plots), "--split", "0.7", "--quiet"])
    assert rc == 0
    doc = json.loads(out.read_text())
    for key in ("order", "denominator", "poles", "outputs", "samples", "wall_s"):
        assert key in doc
    assert doc["denominator"][0] == 1.0 and doc["samples"] == n
    for o in ("driver_torque", "steering_angle"):
        assert set(doc["outputs"][o]) >= {"numerator", "zeros", "gain", "fit_percent"}
    assert doc["provenance"]["sha256"] and load_model(mod).order == 2
    for f in ("validation.png", "bode.png", "etfe.png"):
        assert (plots / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # bad input: one line on stderr, exit code 2
    bad = tmp_path / "bad.csv"
    bad.write_text("t,curvature,driver_torque\n0,0,0\n0.01,nan,0\n")
    capsys.readouterr()
    assert cli_main(["identify", str(bad), "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "line 3, column curvature" in err[0]
    assert cli_main(["identify", str(p), "--order", "9"]) == 2


def test_simulate_csv_is_identifiable(tmp_path):
    """The CSV of ``ecopilot simulate --csv`` reads as a dataset: its extra signals are ignored, with a note."""
    from services.identification.dataset import read_csv
    from services.road.tracks import builtin_track
    from services.simulation import Scenario, simulate
    from services.simulation.commands import write_csv

    r = simulate(Scenario(track=builtin_track("circuit"), dt=0.01, duration=30.0))
    write_csv(tmp_path / "sim.csv", r.signals)
    ds = read_csv(tmp_path / "sim.csv")
    assert "driver_torque" in ds.outputs and "steering_rate" in ds.outputs
    assert "lateral_offset_cg" not in ds.outputs
    assert any("ignored simulator columns" in n and "lateral_offset_cg" in n for n in ds.notes)
