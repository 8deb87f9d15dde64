"""Probe (not a law): the shipped ``tuned`` schedule plus integral action on the lateral-offset error,
``Gamma_a += k_I * int (y_L - y_L_ref) dt``, simulated by augmenting the in-process loop with the
integrator state (cap 3 N m, slew 60 N m/s, remnant 0.2, seed 1). K is the tuned one, designed without
the integrator, and the augmented loop's margins are not re-verified: this only shows the direction
of the lever. Run: ``python -m services.tuning.integral_probe`` (README, tuning section).
"""

from __future__ import annotations

import numpy as np


def run(track: str, v: float, drv: str, kI: float, seed: int = 1) -> tuple[float, ...]:
    """(max |y_CG| m, mean |y_CG| m, T_cont, P_m, P_c) of one probe run; ``kI`` [N m/(m s)]."""
    from ..metrics.indicators import run_indicators
    from ..simulation.core import Scenario, _signals, build_loop, known_inputs
    from ..simulation.discrete import Limits, run_loop
    from ..assistance.laws import make_law
    from ..laws import LawContext
    from .core import _track, driver_params

    dp = driver_params(drv)
    law = make_law("tuned", speed=v, driver=dp)
    sc = Scenario(track=_track(track), speed=v, driver=dp, assist=law, remnant_rms=0.2, seed=seed,
                  torque_cap=3.0, torque_slew=60.0)
    n = sc.steps
    loop = build_loop(sc)
    t, s, U = known_inputs(sc, n)
    ctx = LawContext(t=t[:n], s=s[:n], curvature=U[:n, 1], track=sc.track, speed=v, dt=sc.dt, vehicle=sc.vehicle,
                     driver=dp)
    aff = law.affine(ctx)
    N0 = loop.Phi.shape[0]
    Phi = np.zeros((N0 + 1, N0 + 1))
    Phi[:N0, :N0] = loop.Phi
    Phi[N0, loop.iv[3]] = sc.dt
    Phi[N0, N0] = 1.0
    W = np.column_stack([U[:n] @ loop.G0.T + U[1:] @ loop.G1.T, -sc.dt * aff.parts["ref_lateral_offset"]])
    K = np.zeros(N0 + 1)
    K[loop.iv] = aff.K
    K[N0] = kI
    res = run_loop(Phi, np.append(loop.B_a, 0.0), W, K, aff.g, np.zeros(N0 + 1), Limits(3.0, 60.0), sc.dt)

    class _R:
        X = res.X[:, :N0]
        a, command, limited = res.a, res.command, res.limited

    i = run_indicators(_signals(sc, loop, _R, t[:n], s[:n], U[:n], aff), sc.dt)
    return tuple(float(i[k]) for k in ("lateral_error_max_m", "lateral_error_mean_m", "T_cont", "P_m", "P_c"))


def main() -> None:
    for drv in ("nominal", "integral"):
        for tr in ("circuit", "livic"):
            for v in (12.0, 18.0):
                row = []
                for kI in (0.0, -2.0, -5.0, -10.0, -20.0):
                    mx, mn, tc, pm, _ = run(tr, v, drv, kI)
                    row.append(f"kI {kI:g}: {mx:.2f}/{mn:.3f} Tc{tc:.2f} Pm{pm:.3f}")
                print(drv, tr, f"{v:g}", " | ".join(row), flush=True)


if __name__ == "__main__":
    main()
