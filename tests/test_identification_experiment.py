"""The paper's second experiment: the virtual driver alone at 60 km/h, identified, against Table 1."""

from __future__ import annotations

import math

import numpy as np

from services.identification.experiments import second_experiment


def test_second_experiment_against_table_1():
    res = second_experiment(track="circuit", speed=60 / 3.6, orders=(2, 4))
    r2, r4 = res["rows"]
    # order 4 reproduces the driver's torque and steering angle from curvature alone
    assert r4["fit_percent"]["driver_torque"] >= 90.0, r4["fit_percent"]
    assert r4["fit_percent"]["steering_angle"] >= 90.0, r4["fit_percent"]
    # order 2 (the paper's): same structure as Table 1's DVR row, 2358.8(s+1.07)/(s^2+1.05s+6.62)
    assert r2["fit_percent"]["steering_angle"] >= 90.0
    poles = np.array([complex(*p) for p in r2["poles"]])
    assert np.all(poles.imag != 0)                                 # a complex pair, as in the paper
    wn = math.sqrt(abs(poles[0]) ** 2)
    assert abs(wn - math.sqrt(6.62)) / math.sqrt(6.62) < 0.3       # natural frequency within 30 %
    assert abs(-2 * poles[0].real - 1.05) / 1.05 < 0.3             # s coefficient within 30 %
    zero = float(r2["driver_torque"].split("(s + ")[1].split(")")[0])
    assert abs(zero - 1.07) / 1.07 < 0.25                          # torque zero within 25 %
