"""The assistance torque as a second input of the identification (an assisted trial).

In an assisted trial the driver answers the assistance's torque as well as the road: from the
curvature alone an order-4 model explains the driver's torque of the lab path's 75 % condition
77-80 % (the lab e2e), while the driver-vehicle-road loop with the applied assistance torque as a
second input is the same order-4 loop as the driver alone's. These tests check the MISO fit
against a known system (analytic truth), against the lab loop run in lockstep from its real cores
(labsim's vehicle and virtual participant, the assistance core, the adapter's safety supervisor),
and the file formats and errors around it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.cli import main as cli_main
from services.errors import InputError
from services.identification.dataset import DatasetError, assist_input, from_arrays, read_csv, write_csv
from services.identification.modelfile import load_model, save_model, to_message, from_message
from services.identification.oe import (IdentificationError, OEModel, coeffs_from_numerators, identify,
                                        sections_from_denominator)

REPO = Path(__file__).resolve().parents[1]
OUTS = ("driver_torque", "slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle")


def _smooth(rng, n, dt, scale, hz):
    """Band-limited random signal (white noise through a first-order low-pass at ``hz``)."""
    from scipy.signal import lfilter

    a = np.exp(-2 * np.pi * hz * dt)
    return scale * lfilter([1 - a], [1, -a], rng.standard_normal(n)) / np.sqrt((1 - a) / (1 + a))


@pytest.fixture(scope="module")
def truth():
    """A known order-4 two-input (curvature, assist torque), two-output system and its data."""
    dt, n = 0.01, 6000
    rng = np.random.default_rng(3)
    den = np.polymul([1, 1.4, 8.0], np.polymul([1, 6.0], [1, 0.4]))
    secs = sections_from_denominator(den)
    nk = np.array([[0.0, 40.0, 90.0, 20.0], [0.0, 0.0, 3.0, 1.0]])     # per 1/m
    na = np.array([[0.5, 4.0, 6.0, 1.0], [0.0, 0.02, 0.05, 0.01]])     # per N m
    m = OEModel(outputs=("driver_torque", "lateral_offset"), sections=secs, coeffs=coeffs_from_numerators(secs, nk),
                dt=dt, extra_inputs=("assist_torque",), extra_coeffs=coeffs_from_numerators(secs, na))
    u = _smooth(rng, n, dt, 0.01, 0.2)
    a = _smooth(rng, n, dt, 1.0, 0.5)
    Y = m.simulate(u, inputs={"assist_torque": a})
    return m, den, nk, na, u, a, Y


def test_two_input_system_recovered_exactly(truth):
    m, den, nk, na, u, a, Y = truth
    fit = identify(u, {"driver_torque": Y[:, 0], "lateral_offset": Y[:, 1]}, m.dt, order=4,
                   inputs={"assist_torque": a})
    assert fit.extra_inputs == ("assist_torque",) and fit.inputs == ("curvature", "assist_torque")
    assert min(fit.fit.values()) > 99.9, fit.fit
    assert np.allclose(np.sort_complex(fit.poles), np.sort_complex(np.roots(den)), rtol=1e-4)
    assert np.allclose(fit.numerators, nk, rtol=1e-3, atol=1e-3 * np.abs(nk).max())
    assert np.allclose(fit.input_numerators("assist_torque"), na, rtol=1e-3, atol=1e-3 * np.abs(na).max())
    # the covariance has the further input's numerators after the curvature's, as param_names says
    assert fit.cov.shape == (4 + 4 * 2 * 2,) * 2 and len(fit.param_names()) == fit.cov.shape[0]
    assert fit.param_names()[12].startswith("assist_torque.driver_torque.")
    # from the curvature alone the same data are not explained
    alone = identify(u, {"driver_torque": Y[:, 0], "lateral_offset": Y[:, 1]}, m.dt, order=4)
    assert alone.fit["driver_torque"] < 60.0, alone.fit


def test_model_file_keeps_the_second_input_and_the_message_is_the_curvature_channel(truth, tmp_path):
    m, den, nk, na, u, a, Y = truth
    fit = identify(u, {"driver_torque": Y[:, 0], "lateral_offset": Y[:, 1]}, m.dt, order=4,
                   inputs={"assist_torque": a})
    back = load_model(save_model(fit, tmp_path / "m.json"))
    assert back.extra_inputs == ("assist_torque",)
    assert np.array_equal(back.simulate(u, inputs={"assist_torque": a}), fit.simulate(u, inputs={"assist_torque": a}))
    doc = json.loads((tmp_path / "m.json").read_text())
    assert set(doc["extra_inputs"]["assist_torque"]["numerators"]) == {"driver_torque", "lateral_offset"}
    # the assistance swaps in a generator: curvature in, its covariance block, nothing else
    msg = from_message(to_message(fit))
    assert msg.extra_inputs == () and msg.cov.shape == (12, 12)
    assert np.allclose(msg.cov, fit.cov[:12, :12]) and np.allclose(msg.numerators, fit.numerators)
    with pytest.raises(InputError, match="has the input 'assist_torque' beside the curvature"):
        back.simulate(u)


def test_bad_second_inputs_are_named():
    t = np.arange(4000) * 0.01
    u = 0.01 * np.sin(0.3 * t) + 0.004 * np.sin(1.3 * t)
    y = np.sin(0.3 * t - 0.3)
    with pytest.raises(IdentificationError, match="input assist_torque is constant"):
        identify(u, {"driver_torque": y}, 0.01, order=2, inputs={"assist_torque": np.zeros(t.size)})
    with pytest.raises(IdentificationError, match="input assist_torque has 10 samples"):
        identify(u, {"driver_torque": y}, 0.01, order=2, inputs={"assist_torque": np.ones(10)})
    bad = np.ones(t.size)
    bad[7] = np.nan
    with pytest.raises(IdentificationError, match="assist_torque: non-finite value nan at sample 7"):
        identify(u, {"driver_torque": y}, 0.01, order=2, inputs={"assist_torque": bad})
    with pytest.raises(DatasetError, match="unknown input"):
        from_arrays(t, u, {"driver_torque": y}, inputs={"wind": u})


def test_csv_assist_column_rule(tmp_path, capsys):
    """A CSV's assist_torque column: an input when it moves, dropped with a note when it is 0,
    and ``--assist-torque input`` on data without one is a one-line error naming the option."""
    t = np.arange(4000) * 0.01
    u = 0.01 * np.sin(0.3 * t)
    y = np.sin(0.3 * t - 0.3)
    ds = from_arrays(t, u, {"driver_torque": y}, inputs={"assist_torque": np.zeros(t.size)})
    p = write_csv(ds, tmp_path / "zero.csv")
    back = read_csv(p)
    assert "assist_torque" in back.inputs
    auto = assist_input(back, "auto")
    assert auto.inputs == {} and any("not an input" in n for n in auto.notes)
    assert "assist_torque" in assist_input(read_csv(p), "input").inputs
    bare = write_csv(from_arrays(t, u, {"driver_torque": y}), tmp_path / "bare.csv")
    rc = cli_main(["identify", str(bare), "--assist-torque", "input", "--quiet"])
    err = capsys.readouterr().err
    assert rc != 0 and "--assist-torque input" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------------
# the lab loop in lockstep, from its real cores
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def twins():
    """The lab loop in lockstep from its cores (:func:`services.labsim.twin.lab_twin`), 90 s."""
    from services.labsim.twin import lab_twin

    return {s: lab_twin(s) for s in (0.0, 0.75)}


def test_lab_loop_assisted_driver_identified_with_the_assist_input(twins):
    """75 % sharing, 90 s (the lab e2e's trials): from the curvature alone FIT < 85 % on the driver torque; with the
    applied assistance torque as a second input >= 90 %, and the curvature channel's poles
    within 10 % of the driver alone's (the manual run, identified the same way)."""
    ref = identify(twins[0.0]["curvature"], {o: twins[0.0][o] for o in OUTS}, 0.01, order=4)
    tw = twins[0.75]
    assert np.max(np.abs(tw["assist_torque"])) > 1.0        # the assistance really acted
    outs = {o: tw[o] for o in OUTS}
    alone = identify(tw["curvature"], outs, 0.01, order=4)
    miso = identify(tw["curvature"], outs, 0.01, order=4, inputs={"assist_torque": tw["assist_torque"]})
    assert alone.fit["driver_torque"] < 85.0, alone.fit
    assert miso.fit["driver_torque"] >= 90.0, miso.fit
    # the slow real pole and the driver loop's complex pair (the fast real pole is weakly
    # determined by curvature excitation even for the driver alone: within 20 %)
    p, r = np.sort_complex(miso.poles), np.sort_complex(ref.poles)
    err = np.abs(p - r) / np.abs(r)
    assert np.all(err[1:] <= 0.10) and err[0] <= 0.20, (p, r, err)
