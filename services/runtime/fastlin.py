"""Small affine maps compiled to straight-line Python float code (the nodes' per-step maths).

numpy costs about a microsecond per call on 6-vectors (array creation, dispatch), more than the
arithmetic itself; the step matrices of the vehicle (6x6) and the driver (7x7 at 100 Hz, 43x43
at 1 kHz, mostly the delay line) are small and sparse. :func:`affine` turns

    ``y = M_1 @ v_1 + M_2 @ v_2 + ...``

(each ``v_i`` a tuple of named scalars or a state vector) into a generated function of Python
floats that skips the zero coefficients. Coefficients are written with ``repr`` (exact round
trip), so the result differs from numpy's only by the summation order (a few ulp).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def _row_expr(coeffs: np.ndarray, names: Sequence[str]) -> str | None:
    terms = []
    for c, n in zip(coeffs, names):
        c = float(c)
        if c == 0.0:
            continue
        terms.append(n if c == 1.0 else f"{c!r} * {n}")
    return " + ".join(terms) if terms else None


def affine(groups: Sequence[tuple[np.ndarray, Sequence[str]]], args: Sequence[str], *,
           prelude: Sequence[str] = (), scalar: bool = False, name: str = "affine"):
    """Compile ``y = sum_i groups[i][0] @ groups[i][1]`` into ``f(*args) -> tuple`` (or a float).

    Parameters
    ----------
    groups : ``(M, names)`` with ``M`` (m, len(names)) (or (len(names),) for a scalar output);
        ``names`` are Python expressions over ``args`` and the ``prelude`` variables.
    args : argument names of the generated function.
    prelude : statements run first (e.g. ``"x0, x1 = x"`` to unpack a state tuple).
    scalar : the output is one number (each ``M`` is 1-D).
    """
    mats = [np.atleast_2d(np.asarray(m, dtype=float)) for m, _ in groups]
    rows = mats[0].shape[0]
    if any(m.shape[0] != rows for m in mats) or any(m.shape[1] != len(n) for m, (_, n) in zip(mats, groups)):
        raise ValueError("affine: inconsistent group shapes")
    exprs = []
    for i in range(rows):
        parts = [e for e in (_row_expr(m[i], n) for m, (_, n) in zip(mats, groups)) if e is not None]
        exprs.append(" + ".join(f"({p})" for p in parts) if parts else "0.0")
    body = [f"def {name}({', '.join(args)}):"] + [f"    {s}" for s in prelude]
    if scalar:
        body.append(f"    return {exprs[0]}")
    else:
        body.append("    return (" + ", ".join(exprs) + ("," if rows == 1 else "") + ")")
    ns: dict = {}
    exec(compile("\n".join(body), f"<fastlin {name}>", "exec"), ns)  # noqa: S102 (generated from floats)
    return ns[name]


def state_names(n: int, prefix: str = "x") -> list[str]:
    return [f"{prefix}{i}" for i in range(n)]


def unpack(n: int, var: str = "x", prefix: str = "x") -> str:
    """``"x0, x1, ... = x"`` (a one-element tuple unpacks too)."""
    return f"{', '.join(state_names(n, prefix))}{',' if n == 1 else ''} = {var}"


class FastVehicle:
    """The :class:`services.vehicle.stepper.VehicleStepper` update and outputs in Python floats.

    ``step(x, torque, wind, rho, wind_next, rho_next) -> x_next`` (tuples of 6 floats);
    ``step_forced(x, torque, f)`` with ``f`` from :meth:`forcing` (precomputed per step);
    ``outputs(x, wind) -> (aligning_torque, lateral_offset_cg, lateral_acceleration)``.
    """

    def __init__(self, stepper) -> None:
        xs = state_names(6)
        pre = [unpack(6)]
        self.step = affine([(stepper.Phi, xs), (stepper.Gt[:, None], ["T"]), (stepper.G0, ["w", "r"]),
                            (stepper.G1, ["wn", "rn"])], ["x", "T", "w", "r", "wn", "rn"], prelude=pre,
                           name="vehicle_step")
        fs = state_names(6, "f")
        self.step_forced = affine([(stepper.Phi, xs), (stepper.Gt[:, None], ["T"]), (np.eye(6), fs)],
                                  ["x", "T", "f"], prelude=pre + [unpack(6, "f", "f")], name="vehicle_step_forced")
        self.G0, self.G1 = np.asarray(stepper.G0, dtype=float), np.asarray(stepper.G1, dtype=float)
        m = stepper.m
        C = np.vstack([m.C_gs, m.C_ycg, m.C_ay])
        D = np.array([[0.0], [0.0], [float(m.D_ay_w)]])
        self.outputs = affine([(C, xs), (D, ["w"])], ["x", "w"], prelude=pre, name="vehicle_outputs")

    def forcing(self, wind: np.ndarray, rho: np.ndarray) -> list[tuple]:
        """Known forcing ``G0 [w, rho][k] + G1 [w, rho][k+1]`` for each step (``len(rho) - 1`` tuples)."""
        u = np.column_stack([np.broadcast_to(np.asarray(wind, dtype=float), rho.shape), rho])
        F = u[:-1] @ self.G0.T + u[1:] @ self.G1.T
        return [tuple(r) for r in F.tolist()]


class FastDriver:
    """The :class:`services.driver.stepper.DriverStepper` update in Python floats.

    ``step(x, u0, u1, u2, u3) -> x_next``; ``torque(x) -> float`` (``C_torque @ x``).
    """

    def __init__(self, stepper) -> None:
        n = stepper.n
        xs = state_names(n)
        pre = [unpack(n)]
        self.n = n
        self.step = affine([(stepper.Phi, xs), (stepper.Gu, ["u0", "u1", "u2", "u3"])],
                           ["x", "u0", "u1", "u2", "u3"], prelude=pre, name="driver_step")
        self.torque = affine([(stepper.C_torque, xs)], ["x"], prelude=pre, scalar=True, name="driver_torque")
