"""Mixed H2/H-infinity static output feedback synthesis (paper problem P1).

    minimise   ||T_zw(K)||_2
    subject to A_cl(K) stable (spectral abscissa <= -``abscissa_margin``)
               ||S_input(K)||_inf <= 1 / Mm_min

over the 1x6 gain ``K`` of ``u = K (x_vr - x_ref)``, or with integral action (the plant
augmented with ``xi = int (y_L - y_L_ref) dt``, ``weights.c_int > 0``) the 1x7 gain of
``u = K [x_vr - x_ref; xi]``, its last entry the integral gain ``k_I`` [N m / (m s)]: stability,
the margin and the damping floor are then those of the augmented loop (the integrator's pole
included). ``K = 0`` leaves that pole at 0, so every start with integral action goes through
the stabilising phase.

* H2 value and exact gradient from two Lyapunov equations::

      A_cl P + P A_cl' + B1 B1' = 0,   A_cl' L + L A_cl + C_cl' C_cl = 0,
      J = tr(C_cl P C_cl'),            dJ/dK = 2 (B2' L + D12' C_cl) P C2'

  (the cost is ``J = ||T_zw||_2^2``; reported ``h2_norm = sqrt(J)``).
* H-infinity value of ``S_input`` from slycot ``ab13dd``; its gradient at the peak
  frequency ``w0``: with ``G(jw) = C_io (jw - A_io,cl)^-1 B_io``,
  ``dS/dK = G(jw0) S(jw0)`` and ``d|S|/dK = Re(conj(S) dS/dK) / |S|``.
* Spectral abscissa and its gradient from the left and right eigenvectors of the
  rightmost eigenvalue (only the DVR block depends on ``K``).
* SLSQP on ``K`` scaled entry-wise, several starts (``K = 0`` is always stabilising since the
  driver alone is; then the LQR gain projected on the measurements, then seeded random
  starts); an unstable start first goes through a stabilising phase (minimise the spectral
  abscissa). Every candidate is re-verified independently (closed loop rebuilt with
  python-control, ``control.norm(.., 2)`` and ``control.norm(.., 'inf')``, eigenvalues) before
  it is accepted.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import control
import numpy as np
import scipy.linalg
import scipy.optimize
import slycot

from ..errors import InputError
from .design_model import DesignPlant, s_input_ss


class InfeasibleMarginError(InputError):
    """No stabilising gain met the requested input modulus margin.

    Parameters
    ----------
    message : str
        The error text (states the best margin found).
    best_margin : float
        Best input modulus margin reached by a verified gain (dimensionless).
    best_K : ndarray, shape (ny,), or None
        The gain reaching it [N m per unit], None if no start gave a stable loop.
    """

    def __init__(self, message: str, best_margin: float, best_K: np.ndarray | None):
        super().__init__(message)
        self.best_margin = best_margin
        self.best_K = best_K


# ----------------------------------------------------------------------------- norms and gradients

def h2_cost(plant: DesignPlant, K: np.ndarray, grad: bool = True) -> tuple[float, np.ndarray | None]:
    """H2 cost ``J = ||T_zw||_2^2`` and its exact gradient.

    Parameters
    ----------
    plant : DesignPlant
        The partitioned design plant (DVR model, H2 weights, measurements ``x_vr``).
    K : array_like, shape (ny,) or (1, ny), ny = plant.ny (6, or 7 with integral action)
        Static gain of ``u = K y`` [N m per unit of each measurement: rad, rad/s, rad, m, rad,
        rad/s].
    grad : bool, default True
        Also compute the gradient.

    Returns
    -------
    J : float
        The cost (``inf`` if the closed loop is unstable).
    dJ : ndarray, shape (ny,), or None
        ``dJ/dK``; None without ``grad`` or when unstable.
    """
    K = np.asarray(K, dtype=float).reshape(1, -1)
    Acl, Bcl, Ccl = plant.closed_loop(K)
    if np.max(np.linalg.eigvals(Acl).real) >= 0:
        return math.inf, None
    P = scipy.linalg.solve_continuous_lyapunov(Acl, -Bcl @ Bcl.T)
    J = float(np.trace(Ccl @ P @ Ccl.T))
    if not grad:
        return J, None
    L = scipy.linalg.solve_continuous_lyapunov(Acl.T, -Ccl.T @ Ccl)
    G = 2.0 * (plant.B2.T @ L + plant.D12.T @ Ccl) @ P @ plant.C2.T
    return J, G.ravel()


def h2_cost_generic(A, B1, B2, C1, D12, C2, K) -> tuple[float, np.ndarray]:
    """The H2 cost formulas for a generic plant (used by the tests on small systems).

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix.
    B1 : ndarray, shape (n, nw)
        Disturbance input matrix.
    B2 : ndarray, shape (n, nu)
        Control input matrix.
    C1 : ndarray, shape (nz, n)
        Performance output matrix.
    D12 : ndarray, shape (nz, nu)
        Control feedthrough to the performance output.
    C2 : ndarray, shape (ny, n)
        Measurement matrix.
    K : array_like, shape (nu, ny)
        Static output feedback ``u = K y``; the closed loop must be stable.

    Returns
    -------
    J : float
        ``||T_zw||_2^2``.
    dJ : ndarray, shape (nu, ny)
        ``dJ/dK``.
    """
    K = np.atleast_2d(np.asarray(K, dtype=float))
    Acl = A + B2 @ K @ C2
    Ccl = C1 + D12 @ K @ C2
    P = scipy.linalg.solve_continuous_lyapunov(Acl, -B1 @ B1.T)
    L = scipy.linalg.solve_continuous_lyapunov(Acl.T, -Ccl.T @ Ccl)
    J = float(np.trace(Ccl @ P @ Ccl.T))
    return J, 2.0 * (B2.T @ L + D12.T @ Ccl) @ P @ C2.T


def hinf_norm(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray) -> tuple[float, float]:
    """H-infinity norm and peak frequency of a stable continuous system (slycot ``ab13dd``).

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix (stable).
    B : ndarray, shape (n, m)
        Input matrix.
    C : ndarray, shape (p, n)
        Output matrix.
    D : ndarray, shape (p, m)
        Feedthrough matrix.

    Returns
    -------
    gpeak : float
        The norm (gain, in the system's units).
    fpeak : float
        Frequency of the peak [rad/s] (``inf`` when reached at infinite frequency).
    """
    A = np.asarray(A, float); B = np.asarray(B, float); C = np.asarray(C, float); D = np.asarray(D, float)
    n, m = B.shape
    p = C.shape[0]
    gpeak, fpeak = slycot.ab13dd("C", "I", "N", "D", n, m, p, A, np.eye(n), B, C, D)
    return float(gpeak), float(fpeak)


def sinput_norm(plant: DesignPlant, K: np.ndarray, grad: bool = True) -> tuple[float, np.ndarray | None, float]:
    """``||S_input||_inf`` of the loop closed by ``K`` and its gradient at the peak.

    Parameters
    ----------
    plant : DesignPlant
        The partitioned design plant (DVR model, H2 weights, measurements ``x_vr``).
    K : array_like, shape (ny,) or (1, ny), ny = plant.ny (6, or 7 with integral action)
        Static gain of ``u = K y`` [N m per unit of each measurement: rad, rad/s, rad, m, rad,
        rad/s].
    grad : bool, default True
        Also compute the gradient.

    Returns
    -------
    norm : float
        ``||S_input||_inf`` (dimensionless; ``inf`` if unstable).
    grad : ndarray, shape (ny,), or None
        Gradient at the peak frequency; None without ``grad`` or when unstable.
    w0 : float
        Peak frequency [rad/s] (NaN when unstable).
    """
    K = np.asarray(K, dtype=float).reshape(1, plant.ny)
    A = plant.A_io + plant.B_io @ K @ plant.C_io
    if np.max(np.linalg.eigvals(A).real) >= 0:
        return math.inf, None, math.nan
    Cs = K @ plant.C_io
    gpeak, w0 = hinf_norm(A, plant.B_io, Cs, np.ones((1, 1)))
    if not grad:
        return gpeak, None, w0
    n = A.shape[0]
    if not math.isfinite(w0):
        w0 = 1e6
    Gv = plant.C_io @ np.linalg.solve(1j * w0 * np.eye(n) - A, plant.B_io)  # (6, 1)
    S = 1.0 + (K @ Gv)[0, 0]
    dS = Gv[:, 0] * S
    g = np.real(np.conj(S) * dS) / max(abs(S), 1e-300)
    return gpeak, g, w0


def spectral_abscissa(plant: DesignPlant, K: np.ndarray) -> tuple[float, np.ndarray]:
    """Rightmost real part of the K-dependent poles (DVR block) and its gradient.

    Parameters
    ----------
    plant : DesignPlant
        The partitioned design plant (DVR model, H2 weights, measurements ``x_vr``).
    K : array_like, shape (ny,) or (1, ny), ny = plant.ny (6, or 7 with integral action)
        Static gain of ``u = K y`` [N m per unit of each measurement: rad, rad/s, rad, m, rad,
        rad/s].

    Returns
    -------
    alpha : float
        Spectral abscissa [1/s].
    grad : ndarray, shape (ny,)
        ``d alpha / dK``.
    """
    K = np.asarray(K, dtype=float).reshape(1, plant.ny)
    A = plant.A_io + plant.B_io @ K @ plant.C_io
    w, vl, vr = scipy.linalg.eig(A, left=True, right=True)
    i = int(np.argmax(w.real))
    u, v = vl[:, i], vr[:, i]
    denom = np.conj(u) @ v
    # d lambda / dK_j = u^H B (C v)_j / (u^H v)
    g = (np.conj(u) @ plant.B_io[:, 0]) * (plant.C_io @ v) / denom
    return float(w[i].real), np.real(g)


def damping_margin(plant: DesignPlant, K: np.ndarray, zeta: float) -> tuple[float, np.ndarray]:
    """Damping margin ``min_i (-Re l_i - zeta |l_i|)`` over the K-dependent poles.

    Parameters
    ----------
    plant : DesignPlant
        The partitioned design plant (DVR model, H2 weights, measurements ``x_vr``).
    K : array_like, shape (ny,) or (1, ny), ny = plant.ny (6, or 7 with integral action)
        Static gain of ``u = K y`` [N m per unit of each measurement: rad, rad/s, rad, m, rad,
        rad/s].
    zeta : float
        Required damping ratio, in [0, 1].

    Returns
    -------
    margin : float
        [1/s]; >= 0 means every pole has a damping ratio >= ``zeta``.
    grad : ndarray, shape (ny,)
        Gradient at the minimising pole.
    """
    K = np.asarray(K, dtype=float).reshape(1, plant.ny)
    A = plant.A_io + plant.B_io @ K @ plant.C_io
    w, vl, vr = scipy.linalg.eig(A, left=True, right=True)
    val = -w.real - zeta * np.abs(w)
    i = int(np.argmin(val))
    u, v = vl[:, i], vr[:, i]
    dl = (np.conj(u) @ plant.B_io[:, 0]) * (plant.C_io @ v) / (np.conj(u) @ v)
    lam = w[i]
    g = -np.real(dl) - zeta * np.real(np.conj(lam) * dl) / max(abs(lam), 1e-300)
    return float(val[i]), g


def min_damping(plant: DesignPlant, K: np.ndarray) -> float:
    """Smallest damping ratio of the K-dependent closed-loop poles.

    Parameters
    ----------
    plant : DesignPlant
        The partitioned design plant (DVR model, H2 weights, measurements ``x_vr``).
    K : array_like, shape (ny,) or (1, ny), ny = plant.ny (6, or 7 with integral action)
        Static gain of ``u = K y`` [N m per unit of each measurement: rad, rad/s, rad, m, rad,
        rad/s].

    Returns
    -------
    float
        Damping ratio (dimensionless), 1 if all poles are real.
    """
    K = np.asarray(K, dtype=float).reshape(1, plant.ny)
    w = np.linalg.eigvals(plant.A_io + plant.B_io @ K @ plant.C_io)
    w = w[np.abs(w.imag) > 1e-9]
    return float(np.min(-w.real / np.abs(w))) if w.size else 1.0


def closed_loop_poles(plant: DesignPlant, K: np.ndarray) -> np.ndarray:
    """Poles of the full closed loop, rightmost first.

    Parameters
    ----------
    plant : DesignPlant
        The partitioned design plant (DVR model, H2 weights, measurements ``x_vr``).
    K : array_like, shape (ny,) or (1, ny), ny = plant.ny (6, or 7 with integral action)
        Static gain of ``u = K y`` [N m per unit of each measurement: rad, rad/s, rad, m, rad,
        rad/s].

    Returns
    -------
    ndarray of complex, shape (n,)
        Eigenvalues of the closed-loop state matrix [1/s].
    """
    Acl, _, _ = plant.closed_loop(K)
    ev = np.linalg.eigvals(Acl)
    return ev[np.argsort(-ev.real)]


# ----------------------------------------------------------------------------- verification

@dataclass(frozen=True)
class Verification:
    """Independent check of a gain (see :func:`verify`).

    Parameters
    ----------
    stable : bool
        The rebuilt closed loop is stable.
    h2_norm : float
        ``||T_zw||_2`` from ``control.norm`` (``inf`` if unstable).
    hinf_sinput : float
        ``||S_input||_inf`` from ``control.norm`` (dimensionless).
    input_modulus_margin : float
        ``1 / hinf_sinput`` (0 if unstable).
    spectral_abscissa : float
        Rightmost pole real part of the rebuilt loop [1/s].
    h2_rel_gap : float
        Relative gap between the Lyapunov and the python-control H2 norms.
    """
    stable: bool
    h2_norm: float
    hinf_sinput: float
    input_modulus_margin: float
    spectral_abscissa: float
    h2_rel_gap: float


def verify(plant: DesignPlant, K: np.ndarray) -> Verification:
    """Independent check of a gain.

    The closed loop is rebuilt with python-control from the plant's system (lower linear
    fractional transformation of the partitioned plant), ``control.norm`` gives H2 and
    H-infinity, and the eigenvalues of the rebuilt loop its stability.

    Parameters
    ----------
    plant : DesignPlant
        The partitioned design plant (DVR model, H2 weights, measurements ``x_vr``).
    K : array_like, shape (ny,) or (1, ny), ny = plant.ny (6, or 7 with integral action)
        Static gain of ``u = K y`` [N m per unit of each measurement: rad, rad/s, rad, m, rad,
        rad/s].

    Returns
    -------
    Verification
    """
    K = np.asarray(K, dtype=float).reshape(1, plant.ny)
    cl = _close(plant.ss(), K, plant.nz)
    ev = np.linalg.eigvals(cl.A)
    stable = bool(np.max(ev.real) < 0)
    if not stable:
        return Verification(False, math.inf, math.inf, 0.0, float(np.max(ev.real)), math.inf)
    h2 = float(control.norm(cl, 2))
    S = s_input_ss(plant, K)
    sinf = float(control.norm(S, "inf"))
    J, _ = h2_cost(plant, K, grad=False)
    # a negative J means an inaccurate Lyapunov solution (nearly unstable loop): not verified
    gap = abs(math.sqrt(J) - h2) / max(h2, 1e-300) if (J > 0 and math.isfinite(J) and math.isfinite(h2)) else math.inf
    return Verification(True, h2, sinf, 1.0 / sinf, float(np.max(ev.real)), gap)


def _close(P: control.StateSpace, K: np.ndarray, nz: int = 6) -> control.StateSpace:
    """Close ``u = K y`` on the partitioned plant ``P`` (inputs [w(2), u], outputs [z(nz), y])
    by the general lower linear fractional transformation, from ``P``'s own matrices."""
    A, B, C, D = (np.asarray(M) for M in (P.A, P.B, P.C, P.D))
    B1, B2 = B[:, :2], B[:, 2:]
    C1, C2 = C[:nz], C[nz:]
    D11, D12, D21, D22 = D[:nz, :2], D[:nz, 2:], D[nz:, :2], D[nz:, 2:]
    M = np.linalg.inv(np.eye(1) - K @ D22)
    Acl = A + B2 @ M @ K @ C2
    Bcl = B1 + B2 @ M @ K @ D21
    Ccl = C1 + D12 @ M @ K @ C2
    Dcl = D11 + D12 @ M @ K @ D21
    return control.ss(Acl, Bcl, Ccl, Dcl)


# ----------------------------------------------------------------------------- synthesis

@dataclass
class StartResult:
    """Outcome of one start of :func:`synthesize`.

    Parameters
    ----------
    index : int
        Position of the start.
    kind : str
        ``given<i>``, ``zero``, ``lqr`` or ``random``.
    K : ndarray, shape (ny,), or None
        Gain found [N m per unit], None when the start failed.
    h2_norm : float
        ``||T_zw||_2`` of that gain.
    input_modulus_margin : float
        Its input modulus margin (dimensionless).
    accepted : bool
        Verified and meeting the margin.
    iterations : int
        SLSQP iterations.
    wall_s : float
        Wall time of the start [s].
    message : str
        Optimiser or verification message.
    """
    index: int
    kind: str
    K: np.ndarray | None
    h2_norm: float
    input_modulus_margin: float
    accepted: bool
    iterations: int
    wall_s: float
    message: str


@dataclass
class SynthesisResult:
    """Outcome of :func:`synthesize` (the best verified start).

    Parameters
    ----------
    K : ndarray, shape (ny,)
        The gain [N m per unit of rad, rad/s, rad, m, rad, rad/s].
    h2_norm : float
        ``||T_zw||_2`` (verified).
    h2_cost : float
        ``J = h2_norm**2``.
    input_modulus_margin : float
        ``1 / ||S_input||_inf`` (dimensionless).
    closed_loop_stable : bool
        The verified loop is stable.
    closed_loop_poles : ndarray of complex, shape (n,)
        Closed-loop poles [1/s].
    spectral_abscissa : float
        Rightmost pole real part [1/s].
    mm_min : float
        Required margin.
    starts, accepted_starts : int
        Starts tried and accepted.
    seed : int
        Seed of the random starts.
    wall_s : float
        Wall time [s].
    h2_open_loop : float
        ``||T_zw||_2`` with K = 0 (driver alone).
    h2syn_lower_bound, lqr_lower_bound : float or None
        Full-order output feedback and state-feedback H2 optima (None when not computed).
    margin_active : bool
        The margin constraint is active at the optimum.
    min_damping_ratio : float, default 1.0
        Smallest damping ratio of the K-dependent poles.
    zeta_min : float, default 0.0
        Required damping ratio.
    per_start : list of StartResult, default []
        Every start, in order.
    """

    K: np.ndarray
    h2_norm: float
    h2_cost: float
    input_modulus_margin: float
    closed_loop_stable: bool
    closed_loop_poles: np.ndarray
    spectral_abscissa: float
    mm_min: float
    starts: int
    accepted_starts: int
    seed: int
    wall_s: float
    h2_open_loop: float
    h2syn_lower_bound: float | None
    lqr_lower_bound: float | None
    margin_active: bool
    min_damping_ratio: float = 1.0
    zeta_min: float = 0.0
    per_start: list[StartResult] = field(default_factory=list)

    def as_dict(self) -> dict:
        """JSON-ready form (lists of floats; poles as ``[re, im]``).

        Returns
        -------
        dict
        """
        return {
            "K": [float(k) for k in self.K],
            "h2_norm": self.h2_norm,
            "h2_cost": self.h2_cost,
            "input_modulus_margin": self.input_modulus_margin,
            "mm_min": self.mm_min,
            "margin_active": self.margin_active,
            "min_damping_ratio": self.min_damping_ratio,
            "zeta_min": self.zeta_min,
            "closed_loop_stable": self.closed_loop_stable,
            "closed_loop_poles": [[float(p.real), float(p.imag)] for p in self.closed_loop_poles],
            "spectral_abscissa": self.spectral_abscissa,
            "h2_open_loop": self.h2_open_loop,
            "h2syn_lower_bound": self.h2syn_lower_bound,
            "lqr_lower_bound": self.lqr_lower_bound,
            "starts": self.starts,
            "accepted_starts": self.accepted_starts,
            "seed": self.seed,
            "wall_s": self.wall_s,
            "per_start": [
                {"index": s.index, "kind": s.kind, "K": None if s.K is None else [float(k) for k in s.K],
                 "h2_norm": s.h2_norm, "input_modulus_margin": s.input_modulus_margin,
                 "accepted": s.accepted, "iterations": s.iterations, "wall_s": s.wall_s, "message": s.message}
                for s in self.per_start
            ],
        }


def lqr_start(plant: DesignPlant) -> np.ndarray:
    """The LQR gain of the full plant for the H2 weights, projected on the measurements.

    Parameters
    ----------
    plant : DesignPlant
        The design plant.

    Returns
    -------
    ndarray, shape (ny,)
        Least-squares ``K`` with ``K C2 ~ -K_lqr`` [N m per unit].
    """
    Q = plant.C1.T @ plant.C1
    R = plant.D12.T @ plant.D12
    N = plant.C1.T @ plant.D12
    Kf, _, _ = control.lqr(plant.A, plant.B2, Q, R, N)
    # u = -Kf x ; want K C2 ~ -Kf
    K, *_ = np.linalg.lstsq(plant.C2.T, -np.asarray(Kf).ravel(), rcond=None)
    return K


def gain_scale(plant: DesignPlant) -> np.ndarray:
    """Natural scale of each gain entry.

    The driver-alone rms driver torque over the rms of each measurement (both from the K = 0
    Lyapunov solution).

    Parameters
    ----------
    plant : DesignPlant
        The design plant.

    Returns
    -------
    ndarray, shape (ny,)
        [N m per unit of each measurement].
    """
    A, B1, _, C1, _, C2 = plant.base()
    P = scipy.linalg.solve_continuous_lyapunov(A, -B1 @ B1.T)
    std_y = np.sqrt(np.maximum(np.diag(C2 @ P @ C2.T), 1e-300))
    row = C1[4] / max(plant.weights.c5, 1e-12) if plant.weights.c5 > 0 else C1[4]
    std_t = math.sqrt(max(float(row @ P @ row), 1e-300))
    scale = std_t / std_y
    if plant.n_int:   # xi has no driver-alone variance (a pole at 0): the y_L scale per INTEGRAL_RATE
        scale = np.append(scale, scale[3] * INTEGRAL_RATE)
    return scale


def lower_bounds(plant: DesignPlant) -> tuple[float | None, float | None]:
    """Lower bounds of the H2 norm a static output feedback can reach.

    Parameters
    ----------
    plant : DesignPlant
        The design plant.

    Returns
    -------
    h2syn : float or None
        Full-order dynamic output feedback optimum from ``control.h2syn`` (with the 1e-4
        measurement-noise regularisation it requires, the controller evaluated on the
        noise-free plant); None when it fails.
    lqr : float or None
        Full-state-feedback optimum (a strict lower bound for any output feedback).
    """
    lqr_val = None
    try:
        Q = plant.C1.T @ plant.C1
        R = plant.D12.T @ plant.D12
        N = plant.C1.T @ plant.D12
        X = scipy.linalg.solve_continuous_are(plant.A, plant.B2, Q, R, s=N)
        lqr_val = float(math.sqrt(max(np.trace(plant.B1.T @ X @ plant.B1), 0.0)))
    except Exception:  # noqa: BLE001 - a bound is optional
        lqr_val = None
    h2s = None
    for eps in (1e-4, 1e-3):
        h2s = _h2syn_value(plant, eps)
        if h2s is not None:
            break
    return h2s, lqr_val


def _h2syn_value(plant: DesignPlant, eps: float) -> float | None:
    h2s = None
    try:
        n = plant.n
        ny, nz = plant.ny, plant.nz
        B = np.hstack([plant.B1, np.zeros((n, ny)), plant.B2])
        C = np.vstack([plant.C1, plant.C2])
        D = np.zeros((nz + ny, 3 + ny))
        D[:nz, 2 + ny:] = plant.D12
        D[nz:, 2:2 + ny] = eps * np.eye(ny)
        P = control.ss(plant.A, B, C, D)
        Kd = control.h2syn(P, ny, 1)
        Kd = control.ss(Kd.A, Kd.B, Kd.C, Kd.D)
        # close and evaluate on the original w (noise channel excluded)
        nk = Kd.A.shape[0]
        Ak, Bk, Ck = np.asarray(Kd.A), np.asarray(Kd.B), np.asarray(Kd.C)
        Acl = np.block([[plant.A, plant.B2 @ Ck], [Bk @ plant.C2, Ak]])
        Bcl = np.vstack([plant.B1, np.zeros((nk, 2))])
        Ccl = np.hstack([plant.C1, plant.D12 @ Ck])
        if np.max(np.linalg.eigvals(Acl).real) < 0:
            Pc = scipy.linalg.solve_continuous_lyapunov(Acl, -Bcl @ Bcl.T)
            h2s = float(math.sqrt(max(np.trace(Ccl @ Pc @ Ccl.T), 0.0)))
    except Exception:  # noqa: BLE001
        h2s = None
    return h2s


def _stabilise(plant: DesignPlant, K0: np.ndarray, target: float, max_iter: int = 200) -> np.ndarray | None:
    """HIFOO-style first phase: minimise the spectral abscissa from ``K0`` until it is below ``target``."""
    def f(k):
        a, g = spectral_abscissa(plant, k)
        return a, g

    K = K0.copy()
    a, _ = f(K)
    if a < target:
        return K
    res = scipy.optimize.minimize(f, K, jac=True, method="BFGS", options={"maxiter": max_iter})
    a, _ = f(res.x)
    return res.x if a < target else None


def _optimise_start(plant, K0, scale, J0, smax, abs_margin, maxiter, zeta_min=0.0):
    """One SLSQP run from ``K0``; returns ``(K, iterations, message)``."""
    last = {"J": J0}

    def obj(p):
        K = p * scale
        J, g = h2_cost(plant, K)
        if not math.isfinite(J):
            return 1e3 * last["J"] / J0, np.zeros_like(p)
        return J / J0, g * scale / J0

    def c_hinf(p):
        s, _, _ = sinput_norm(plant, p * scale, grad=False)
        return (smax - s) if math.isfinite(s) else -1e3

    def c_hinf_jac(p):
        s, g, _ = sinput_norm(plant, p * scale)
        return -(g * scale) if g is not None else np.zeros_like(p)

    def c_abs(p):
        a, _ = spectral_abscissa(plant, p * scale)
        return -abs_margin - a

    def c_abs_jac(p):
        _, g = spectral_abscissa(plant, p * scale)
        return -g * scale

    cons = [{"type": "ineq", "fun": c_hinf, "jac": c_hinf_jac},
            {"type": "ineq", "fun": c_abs, "jac": c_abs_jac}]
    if zeta_min > 0:
        cons.append({"type": "ineq", "fun": lambda p: damping_margin(plant, p * scale, zeta_min)[0],
                     "jac": lambda p: damping_margin(plant, p * scale, zeta_min)[1] * scale})
    p0 = K0 / scale
    res = scipy.optimize.minimize(lambda p: obj(p)[0], p0, jac=lambda p: obj(p)[1], method="SLSQP",
                                  constraints=cons, options={"maxiter": maxiter, "ftol": 1e-10})
    return res.x * scale, int(res.nit), str(res.message)


def _best_margin(plant: DesignPlant, starts: list[np.ndarray]) -> tuple[float, np.ndarray | None]:
    """Maximise Mm_i alone (minimise ||S_input||_inf) from the given starts."""
    best, bestK = 0.0, None
    for K0 in starts:
        def f(k):
            s, g, _ = sinput_norm(plant, k)
            if not math.isfinite(s):
                return 1e6, np.zeros(plant.ny)
            return s, g
        try:
            res = scipy.optimize.minimize(f, K0, jac=True, method="BFGS", options={"maxiter": 200})
            K = res.x
        except Exception:  # noqa: BLE001
            K = K0
        s, _, _ = sinput_norm(plant, K, grad=False)
        if math.isfinite(s) and 1.0 / s > best:
            best, bestK = 1.0 / s, K
    return best, bestK


#: [1/s] the natural scale of the integral gain: the y_L gain's scale times this rate
INTEGRAL_RATE = 0.5


def _fit(K0: np.ndarray, ny: int) -> np.ndarray:
    """A given start (6 or 7 entries) fitted to ``ny`` measurements (the integral gain 0 or dropped)."""
    K0 = np.asarray(K0, dtype=float).ravel()
    return np.concatenate([K0[:ny], np.zeros(max(ny - K0.size, 0))])


def synthesize(
    plant: DesignPlant,
    mm_min: float = 0.5,
    starts: int = 10,
    seed: int = 0,
    maxiter: int = 200,
    abscissa_margin: float = 1e-3,
    zeta_min: float = 0.0,
    bounds: bool = True,
    extra_starts: list[np.ndarray] | None = None,
) -> SynthesisResult:
    """Solve problem P1 (see the module doc) and return the best verified gain.

    Parameters
    ----------
    plant : DesignPlant
        The design plant.
    mm_min : float, default 0.5
        Required input modulus margin > 0 (``||S_input||_inf <= 1/mm_min``). Since
        ``S_input(inf) = 1``, no gain reaches a margin above 1; K = 0 (driver alone, stable)
        has exactly 1.
    starts : int, default 10
        Number of starts (>= 1): ``K = 0``, the projected LQR gain, then seeded random ones.
    seed : int, default 0
        Seed of the random starts (the result is deterministic given it).
    maxiter : int, default 200
        SLSQP iterations per start.
    abscissa_margin : float, default 1e-3
        Required closed-loop stability degree [1/s].
    zeta_min : float, default 0.0
        Lower bound on the damping ratio of the closed-loop DVR poles (0 = none).
    bounds : bool, default True
        Also compute the full-order ``h2syn`` and state-feedback lower bounds.
    extra_starts : list of ndarray, shape (ny,), optional
        Gains tried first (for instance a previous design, a schedule neighbour) [N m per unit].

    Returns
    -------
    SynthesisResult

    Raises
    ------
    InfeasibleMarginError
        When no start gives a verified gain meeting the margin; the message states the best
        margin found.
    """
    if not (isinstance(mm_min, (int, float)) and math.isfinite(mm_min) and mm_min > 0.0):
        raise InputError(f"mm_min must be a finite number > 0, got {mm_min!r}")
    if not (isinstance(starts, int) and starts >= 1):
        raise InputError(f"starts must be an integer >= 1, got {starts!r}")
    t0 = time.perf_counter()
    smax = 1.0 / mm_min
    rng = np.random.default_rng(seed)
    ny = plant.ny
    # the driver alone's cost (K = 0; with integral action its xi, a pole at 0, is not part of it)
    J_ol = h2_cost_generic(*plant.base(), np.zeros((1, ny - plant.n_int)))[0]
    scale = gain_scale(plant)
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            K_lqr = lqr_start(plant)
        if not np.all(np.isfinite(K_lqr)):
            K_lqr = np.zeros(ny)
    except Exception:  # noqa: BLE001 - an optional start
        K_lqr = np.zeros(ny)
    cand: list[tuple[str, np.ndarray]] = [(f"given{i}", np.asarray(k, float).ravel()) for i, k in enumerate(extra_starts or [])]
    cand = [(k, _fit(K0, ny)) for k, K0 in cand]
    cand += [("zero", np.zeros(ny)), ("lqr", K_lqr)]
    while len(cand) < starts + len(extra_starts or []):
        # random directions around zero and around the LQR projection, spread over magnitudes
        base = np.zeros(ny) if len(cand) % 2 == 0 else K_lqr
        cand.append(("random", base + scale * rng.standard_normal(ny) * 10 ** rng.uniform(-1.5, -0.3)))
    cand = cand[: starts + len(extra_starts or [])]
    results: list[StartResult] = []
    best: tuple[float, np.ndarray, Verification] | None = None
    for i, (kind, K0) in enumerate(cand):
        ts = time.perf_counter()
        Ks = _stabilise(plant, K0, -abscissa_margin)
        if Ks is None:
            results.append(StartResult(i, kind, None, math.inf, 0.0, False, 0, time.perf_counter() - ts,
                                       "stabilising phase failed"))
            continue
        try:
            K, nit, msg = _optimise_start(plant, Ks, scale, J_ol, smax, abscissa_margin, maxiter, zeta_min)
        except (np.linalg.LinAlgError, ValueError, slycot.exceptions.SlycotError) as exc:  # pragma: no cover
            results.append(StartResult(i, kind, None, math.inf, 0.0, False, 0, time.perf_counter() - ts, str(exc)))
            continue
        try:
            ver = verify(plant, K)
        except (np.linalg.LinAlgError, ValueError, slycot.exceptions.SlycotError) as exc:
            results.append(StartResult(i, kind, K, math.inf, 0.0, False, nit, time.perf_counter() - ts,
                                       f"verification failed: {exc}"))
            continue
        ok = ver.stable and ver.input_modulus_margin >= mm_min * (1 - 1e-6) and ver.h2_rel_gap < 1e-6 \
            and (zeta_min <= 0 or min_damping(plant, K) >= zeta_min * (1 - 1e-4)) \
            and ver.spectral_abscissa < 0
        results.append(StartResult(i, kind, K, ver.h2_norm, ver.input_modulus_margin, ok, nit,
                                   time.perf_counter() - ts, msg))
        if ok and (best is None or ver.h2_norm < best[0]):
            best = (ver.h2_norm, K, ver)
    if best is None:
        mm, Kb = _best_margin(plant, [np.zeros(ny), K_lqr] + [r.K for r in results if r.K is not None])
        raise InfeasibleMarginError(
            f"mm-min: no stabilising gain met Mm_i >= {mm_min:g}"
            + (f" with damping >= {zeta_min:g}" if zeta_min > 0 else "") + f" in {len(cand)} starts; "
            f"best input modulus margin found {mm:.4f}"
            + (f" (K = {np.round(Kb, 4).tolist()})" if Kb is not None else ""),
            mm, Kb)
    h2, K, ver = best
    h2s, lqrb = lower_bounds(plant) if bounds else (None, None)
    return SynthesisResult(
        K=K, h2_norm=h2, h2_cost=h2 * h2, input_modulus_margin=ver.input_modulus_margin,
        closed_loop_stable=ver.stable, closed_loop_poles=closed_loop_poles(plant, K),
        spectral_abscissa=ver.spectral_abscissa, mm_min=mm_min, starts=len(cand),
        accepted_starts=sum(r.accepted for r in results), seed=seed,
        wall_s=time.perf_counter() - t0, h2_open_loop=math.sqrt(J_ol), h2syn_lower_bound=h2s,
        lqr_lower_bound=lqrb, margin_active=bool(ver.input_modulus_margin < mm_min * 1.01),
        min_damping_ratio=min_damping(plant, K), zeta_min=float(zeta_min),
        per_start=results)


__all__ = ["synthesize", "SynthesisResult", "InfeasibleMarginError", "h2_cost", "h2_cost_generic",
           "hinf_norm", "sinput_norm", "spectral_abscissa", "verify", "lower_bounds", "lqr_start",
           "closed_loop_poles"]
