"""The paper's second experiment and the FIT-per-order report of the generator.

:func:`second_experiment`: the driver-vehicle-road model (the virtual driver alone, no
assistance) drives a track at 60 km/h; the feedforward model is identified from that data and
shown next to the paper's Table 1 row "DVR model at 60 km/h".

:func:`fit_by_order`: FIT on validation data of every output for orders 1..6 on the virtual
driver's data (REFERENCE section 4: psi_L, y_L and delta_d_dot are the lever).
"""

from __future__ import annotations

import time

import numpy as np

from .dataset import OUTPUT_NAMES
from .oe import identify

#: Paper's Table 1, row "DVR model at 60 km/h".
PAPER_DVR_60 = {
    "driver_torque": "2358.8(s + 1.07)/(s^2 + 1.05s + 6.62)",
    "steering_angle": "69.66(s + 4.45)/(s^2 + 1.05s + 6.62)",
}


def driver_alone(track: str = "circuit", speed: float = 60 / 3.6, dt: float = 0.01, vehicle=None, driver=None,
                 remnant_rms: float = 0.0, seed: int = 0, laps: int = 1) -> dict[str, np.ndarray]:
    """Signals of the virtual driver alone on ``track`` (see :func:`services.simulation.simulate`)."""
    from ..driver.params import NOMINAL
    from ..road.tracks import get_track
    from ..simulation import Scenario, simulate
    from ..vehicle.params import LS2N

    tr = get_track(track)
    sc = Scenario(track=tr, speed=speed, dt=dt, duration=laps * tr.length / speed,
                  vehicle=vehicle or LS2N, driver=driver or NOMINAL, remnant_rms=remnant_rms, seed=seed)
    return simulate(sc).signals


def second_experiment(track: str = "circuit", speed: float = 60 / 3.6, orders=(2, 4), dt: float = 0.01,
                      vehicle=None, driver=None, split: float = 0.7) -> dict:
    """Identify the driver-alone data at each order; rows with zpk, poles and FIT [%] per output,
    next to :data:`PAPER_DVR_60`."""
    sig = driver_alone(track, speed, dt, vehicle, driver)
    rows = []
    for n in orders:
        t0 = time.perf_counter()
        m = identify(sig["curvature"], {o: sig[o] for o in OUTPUT_NAMES}, dt, order=n, split=split)
        rows.append({"order": n, "wall_s": time.perf_counter() - t0,
                     "driver_torque": m.zpk_string("driver_torque"), "steering_angle": m.zpk_string("steering_angle"),
                     "poles": [[p.real, p.imag] for p in m.poles],
                     "pole_sd": m.pole_sd().tolist(),
                     "fit_percent": dict(m.fit)})
    return {"track": track, "speed": speed, "samples": int(sig["t"].size), "paper": PAPER_DVR_60, "rows": rows}


def fit_by_order(track: str = "circuit", speed: float = 18.0, orders=range(1, 7), dt: float = 0.01,
                 vehicle=None, driver=None, split: float = 0.7) -> list[dict]:
    """FIT [%] per output for each order on the virtual driver's data (no covariance)."""
    sig = driver_alone(track, speed, dt, vehicle, driver)
    out = []
    for n in orders:
        t0 = time.perf_counter()
        m = identify(sig["curvature"], {o: sig[o] for o in OUTPUT_NAMES}, dt, order=n, split=split, covariance=False)
        out.append({"order": n, "fit_percent": dict(m.fit), "wall_s": time.perf_counter() - t0,
                    "poles": [[p.real, p.imag] for p in m.poles]})
    return out


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    what = sys.argv[1] if len(sys.argv) > 1 else "second"
    if what == "second":
        print(json.dumps(second_experiment(orders=(2, 3, 4)), indent=1))
    else:
        for r in fit_by_order(speed=float(sys.argv[2]) if len(sys.argv) > 2 else 18.0):
            print(r["order"], " ".join(f"{k}={v:.1f}" for k, v in r["fit_percent"].items()), f"{r['wall_s']:.2f}s")
