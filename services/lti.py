"""The ground floor of the models: exact discretisation, the delay line, the torque bound, fast steppers.

Everything a discrete-time model needs and nothing that knows of a simulator, a bus or a runtime:

* :func:`c2d_zoh` / :func:`c2d_foh`: exact zero- and first-order-hold discretisation;
* :func:`delay_line`: close a discretised system through an exact (fractional) sample delay;
* :func:`first_order`: the vectorised recursion ``x[k+1] = p x[k] + d[k]`` (one ``lfilter`` call);
* :func:`bound_torque` and :class:`Limits`: the one cap-and-slew bound every torque path applies;
* :func:`affine`, :func:`state_names`, :func:`unpack`: small affine maps compiled to straight-line
  Python float code (the nodes' per-step maths, see :func:`affine`).

The vehicle and driver steppers (:mod:`services.vehicle.stepper`, :mod:`services.driver.stepper`),
the simulator and the identification build on these only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg


def c2d_zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``x' = A x + B u``.

    Parameters
    ----------
    A : (n, n) state matrix [1/s]; B : (n, m) input matrix; dt : sample time [s].

    Returns
    -------
    Phi, Gamma : (n, n), (n, m) with ``x[k+1] = Phi x[k] + Gamma u[k]``, exact for ``u``
        constant between samples.
    """
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * dt
    M[:n, n:] = B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


def c2d_foh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-order-hold discretisation of ``x' = A x + B u``.

    Parameters
    ----------
    A : (n, n) state matrix [1/s]; B : (n, m) input matrix; dt : sample time [s].

    Returns
    -------
    Phi, G0, G1 : (n, n), (n, m), (n, m) with ``x[k+1] = Phi x[k] + G0 u[k] + G1 u[k+1]``,
        exact for ``u`` linear between samples.
    """
    n, m = B.shape
    M = np.zeros((n + 2 * m, n + 2 * m))
    M[:n, :n] = A * dt
    M[:n, n:n + m] = B * dt
    M[n:n + m, n + m:] = np.eye(m)
    E = scipy.linalg.expm(M)
    Gam1, Gam2 = E[:n, n:n + m], E[:n, n + m:]
    return E[:n, :n], Gam1 - Gam2, Gam2


def delay_line(
    Phi_x: np.ndarray, G_x: np.ndarray, h0: np.ndarray, h1: np.ndarray,
    c_cmd: np.ndarray, d_cmd: np.ndarray, delay: float, dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Close a discretised system through an exact delay line of one of its outputs.

    The system ``x[k+1] = Phi_x x[k] + G_x u[k] + h0 w[k] + h1 w[k+1]`` is driven by the
    delayed command ``w(t) = c(t - delay)`` (first-order held), where the command is the output
    ``c[k] = c_cmd @ x[k] + d_cmd @ u[k]``. With ``delay = (m + f) dt`` (m >= 1 whole samples, f in
    [0, 1)), ``w[k] = (1 - f) c[k-m] + f c[k-m-1]``. The delay line ``R[i] = c[k-1-i]``,
    ``i = 0..m``, is appended to the state.

    Parameters
    ----------
    Phi_x : (n, n); G_x : (n, p); h0, h1 : (n,) FOH input vectors of ``w``;
    c_cmd : (n,); d_cmd : (p,); delay, dt : [s].

    Returns
    -------
    Phi, G : (n + m + 1, n + m + 1), (n + m + 1, p) of ``X[k+1] = Phi X[k] + G u[k]``.

    Raises
    ------
    ValueError when ``delay < dt``.
    """
    n = Phi_x.shape[0]
    ratio = delay / dt
    m = int(np.floor(ratio + 1e-9))
    if m < 1:
        raise ValueError(f"delay {delay} s is shorter than the sample time {dt} s")
    f = ratio - m
    if f < 1e-9:
        f = 0.0
    L = m + 1
    Phi = np.zeros((n + L, n + L))
    G = np.zeros((n + L, G_x.shape[1]))
    Phi[:n, :n] = Phi_x
    G[:n] = G_x
    # w[k] = (1-f) R[m-1] + f R[m]
    Phi[:n, n + m - 1] += h0 * (1 - f)
    Phi[:n, n + m] += h0 * f
    # w[k+1] = (1-f) c[k+1-m] + f R[m-1], and c[k+1-m] = R[m-2] if m >= 2 else c[k]
    if m >= 2:
        Phi[:n, n + m - 2] += h1 * (1 - f)
    else:
        Phi[:n, :n] += np.outer(h1 * (1 - f), c_cmd)
        G[:n] += np.outer(h1 * (1 - f), d_cmd)
    Phi[:n, n + m - 1] += h1 * f
    # shift: R'[0] = c[k], R'[i] = R[i-1]
    Phi[n, :n] = c_cmd
    G[n] = d_cmd
    for i in range(1, L):
        Phi[n + i, n + i - 1] = 1.0
    return Phi, G


def first_order(pole: complex, drive: np.ndarray, x0: complex) -> np.ndarray:
    """``x[1..N]`` (N,) of ``x[k+1] = pole x[k] + drive[k]``, ``k = 0..N-1``, from ``x[0] = x0``.

    One :func:`scipy.signal.lfilter` call (exact up to rounding); real or complex.
    """
    from scipy.signal import lfilter   # here: scipy.signal takes 1 s to import

    return lfilter([1.0], [1.0, -pole], drive, zi=[pole * x0])[0]


def bound_torque(command: float, previous: float, cap: float, step: float) -> tuple[float, bool, bool]:
    """The torque bound: the slew limit from ``previous``, then the cap.

    Parameters
    ----------
    command : requested torque [N m]; a non-finite command holds ``previous``.
    previous : torque applied at the previous sample [N m] (itself bounded).
    cap : ``|a| <= cap`` [N m]; step : ``|a - previous| <= step`` [N m] (slew rate times dt).

    Returns
    -------
    a, rate_limited, magnitude_limited : the bounded torque [N m], whether the slew limit
        changed the command, whether the cap changed the slewed value.
    """
    if not math.isfinite(command):
        command = previous
    slewed = min(max(command, previous - step), previous + step)
    a = min(max(slewed, -cap), cap)
    return a, slewed != command, a != slewed


@dataclass(frozen=True)
class Limits:
    """Torque limits: ``|a| <= cap`` [N m], ``|da/dt| <= slew`` [N m/s] (see :func:`bound_torque`)."""

    cap: float = np.inf
    slew: float = np.inf

    def apply(self, command: float, previous: float, dt: float) -> float:
        """The bounded torque [N m] after ``previous`` one sample ``dt`` [s] earlier."""
        return bound_torque(command, previous, self.cap, self.slew * dt)[0]


#: [N m] an applied torque this close to the command counts as unlimited (rounding of a torque
#: that travelled, e.g. the lockstep co-simulation against a controller fed the applied torque)
INTEGRATOR_TOL = 1e-9


class Integrator:
    """The assistance's integral action ``xi = int (y_L - y_L_ref) dt``, the one implementation
    (the in-process simulator's stepwise path, :class:`services.assistance.controller.SharedController`,
    the assistance service's track-mode evaluator).

    Discrete (forward Euler, the sample ``dt``)::

        torque part     k_I xi[k]
        xi[k+1]       = xi[k] + dt e[k]     only if the torque applied at k equals the command
                                            (conditional integration: no windup while the cap, the
                                            slew, an authority ramp or a condition's cap acts;
                                            equal: within INTEGRATOR_TOL)
        |k_I xi[k+1]| <= cap                (clamp: the integral part alone never exceeds the cap)

    A non-finite error, command or applied torque holds ``xi``; :meth:`reset` sets it to 0
    (every START_TRIAL, a vehicle restart or stale state, a fresh run).

    Parameters
    ----------
    k_I : float
        Integral gain [N m / (m s)] (finite).
    dt : float
        Sample time [s] (> 0).
    cap : float
        Torque cap [N m] (> 0, may be inf): bound of ``|k_I xi|``.
    """

    __slots__ = ("k_I", "dt", "cap", "xi", "held", "clamped")

    def __init__(self, k_I: float, dt: float, cap: float) -> None:
        if not math.isfinite(k_I):
            raise ValueError(f"k_I must be finite, got {k_I!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be > 0, got {dt!r}")
        if not cap > 0:
            raise ValueError(f"cap must be > 0, got {cap!r}")
        self.k_I, self.dt, self.cap = float(k_I), float(dt), float(cap)
        self.xi = 0.0
        self.held = 0      # samples not integrated (limited, ramping or non-finite), counted
        self.clamped = 0   # samples where the clamp acted, counted

    def reset(self) -> None:
        """``xi = 0`` (bumpless start: the integral part is exactly 0 N m)."""
        self.xi = 0.0

    @property
    def torque(self) -> float:
        """``k_I xi`` [N m], the integral part of the next command."""
        return self.k_I * self.xi

    def advance(self, error: float, command: float, applied: float) -> bool:
        """Integrate the error [m] of the sample whose unlimited ``command`` [N m] was answered by
        ``applied`` [N m] (the torque actually sent); returns True when it integrated."""
        if not (math.isfinite(error) and math.isfinite(command) and math.isfinite(applied)) \
                or abs(applied - command) > INTEGRATOR_TOL:
            self.held += 1
            return False
        xi = self.xi + self.dt * error
        if self.k_I != 0.0 and abs(self.k_I * xi) > self.cap:
            xi = math.copysign(self.cap / abs(self.k_I), xi)
            self.clamped += 1
        self.xi = xi
        return True


# ---------------------------------------------------------------- fast affine maps
# numpy costs about a microsecond per call on 6-vectors (array creation, dispatch), more than the
# arithmetic itself; the step matrices of the vehicle (6x6) and the driver (7x7 at 100 Hz, 43x43
# at 1 kHz, mostly the delay line) are small and sparse.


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

    The generated function works on Python floats and skips the zero coefficients. Coefficients
    are written with ``repr`` (exact round trip), so the result differs from numpy's only by the
    summation order (a few ulp).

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
    exec(compile("\n".join(body), f"<affine {name}>", "exec"), ns)  # noqa: S102 (generated from floats)
    return ns[name]


def state_names(n: int, prefix: str = "x") -> list[str]:
    """``["x0", ..., "x<n-1>"]``: the variable names of an unpacked state."""
    return [f"{prefix}{i}" for i in range(n)]


def unpack(n: int, var: str = "x", prefix: str = "x") -> str:
    """``"x0, x1, ... = x"`` (a one-element tuple unpacks too)."""
    return f"{', '.join(state_names(n, prefix))}{',' if n == 1 else ''} = {var}"
