"""Indicators on hand-made signals with answers worked out by hand."""

import math

import numpy as np
import pytest

from services.errors import InputError
from services.metrics.indicators import lateral_error, run_indicators, sharing_indicators, steering_reversal_rate

GA = [1.0, -1.0, 2.0, -3.0, 0.0, 1.0]
GD = [2.0, 2.0, -1.0, 1.0, 1.0, 1.0]


def test_sharing_by_hand():
    # products 2, -2, -2, -3, 0, 1: consistent at 0 and 5; opposite at 1 (|a|<=|d|), 2 and 3 (|a|>|d|)
    r = sharing_indicators(GA, GD)
    assert r["T_co"] == pytest.approx(2 / 6)
    assert r["T_res"] == pytest.approx(1 / 6)
    assert r["T_cont"] == pytest.approx(2 / 6)
    assert r["P_m"] == pytest.approx(16 / 12)
    assert r["P_c"] == pytest.approx(-4 / math.sqrt(16 * 12))


def test_deadband_by_hand():
    # with 1.5 N m, samples 4 (0, 1) and 5 (1, 1) are ignored: 4 samples remain
    r = sharing_indicators(GA, GD, deadband=1.5)
    assert r["samples_counted"] == 4
    assert (r["T_co"], r["T_res"], r["T_cont"]) == pytest.approx((0.25, 0.25, 0.5))
    assert r["P_m"] == pytest.approx(16 / 12)  # energies are not dead-banded


def test_identical_and_opposite_torques():
    x = np.sin(np.linspace(0, 10, 1001)) + 2.0
    r = sharing_indicators(0.5 * x, x)
    assert r["T_co"] == 1.0 and r["P_c"] == pytest.approx(1.0) and r["P_m"] == pytest.approx(0.25)
    r = sharing_indicators(-2 * x, x)
    assert r["T_cont"] == 1.0 and r["P_c"] == pytest.approx(-1.0) and r["P_m"] == pytest.approx(4.0)


def test_lateral_error_by_hand():
    r = lateral_error([0.1, -0.3, 0.2])
    assert r["lateral_error_max_m"] == pytest.approx(0.3)
    assert r["lateral_error_mean_m"] == pytest.approx(0.2)
    assert r["lateral_error_std_m"] == pytest.approx(np.std([0.1, -0.3, 0.2]))
    assert r["sdlp_m"] == pytest.approx(np.std([0.1, -0.3, 0.2], ddof=1))


def test_steering_reversal_rate():
    dt = 0.01
    t = np.arange(0, 60, dt)
    big = np.radians(10) * np.sin(2 * np.pi * 0.1 * t)
    # 12 direction changes of 20 deg in one minute (the last one up from -10 deg at the end)
    assert steering_reversal_rate(big, dt) == pytest.approx(12.0)
    small = np.radians(1) * np.sin(2 * np.pi * 0.1 * t)
    assert steering_reversal_rate(small, dt) == 0.0  # below the 3 deg gap
    assert steering_reversal_rate(small, dt, cutoff_hz=2.0, gap_rad=math.radians(0.1)) == pytest.approx(12.0)


def test_run_indicators_reports_t_cont_both_ways():
    n = 1000
    sig = {"assist_torque": np.full(n, -0.01), "driver_torque": np.full(n, 0.001),
           "lateral_offset_cg": np.zeros(n), "steering_angle": np.zeros(n)}
    r = run_indicators(sig, 0.01)
    assert r["T_cont"] == 1.0
    assert math.isnan(r["T_cont_deadband"])  # every sample below the 0.05 N m dead-band


@pytest.mark.parametrize("ga, gd, needle", [
    ([1, 2], [1], "assist_torque has 2 samples, driver_torque 1"),
    ([1, float("nan")], [1, 1], "assist_torque has a non-finite value at sample 1"),
    ([], [], "assist_torque is empty"),
])
def test_bad_input(ga, gd, needle):
    with pytest.raises(InputError) as err:
        sharing_indicators(ga, gd)
    assert needle in str(err.value)
