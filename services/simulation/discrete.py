"""Exact discretisation and the discrete closed loop with torque limits.

Continuous inputs known in advance (curvature, wind, remnant, delayed commands) are
held first-order (linear between samples, ``FOH``); the assistance torque, computed
at the sample instants by a digital controller, is held zero-order (``ZOH``).

The closed loop is written once for every scheme::

    X[k+1] = Phi X[k] + B_a a[k] + G0 u[k] + G1 u[k+1]
    a[k]   = limit( K X[k] + g[k] )                      (cap and slew rate)

:func:`run_loop` simulates it fast: while no limit is active the loop is linear, and
chunks of it are solved in complex Schur coordinates with one ``lfilter`` call per
state (upper-triangular recursion, exact up to rounding); where a limit acts it
steps sample by sample until the limits have been idle for a while.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.signal import lfilter


def c2d_foh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First-order-hold discretisation.

    Returns ``(Phi, G0, G1)`` with ``x[k+1] = Phi x[k] + G0 u[k] + G1 u[k+1]`` exact for
    inputs linear between samples. ``A`` (n, n), ``B`` (n, m), ``dt`` [s].
    """
    n, m = B.shape
    M = np.zeros((n + 2 * m, n + 2 * m))
    M[:n, :n] = A * dt
    M[:n, n:n + m] = B * dt
    M[n:n + m, n + m:] = np.eye(m)
    E = scipy.linalg.expm(M)
    Phi = E[:n, :n]
    Gam1 = E[:n, n:n + m]
    Gam2 = E[:n, n + m:]
    return Phi, Gam1 - Gam2, Gam2


def c2d_zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation: ``(Phi, Gamma)``."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * dt
    M[:n, n:] = B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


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

    Returns ``(Phi, G)``, shapes ``(n + m + 1, n + m + 1)`` and ``(n + m + 1, len(u))``, of
    ``X[k+1] = Phi X[k] + G u[k]``. Raises ValueError when ``delay < dt``.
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


@dataclass(frozen=True)
class Limits:
    """Torque limits applied to the assistance: ``|a| <= cap`` [N m], ``|da/dt| <= slew`` [N m/s]."""

    cap: float = np.inf
    slew: float = np.inf

    def apply(self, command: float, previous: float, dt: float) -> float:
        step = self.slew * dt
        a = min(max(command, previous - step), previous + step)
        return min(max(a, -self.cap), self.cap)


@dataclass
class LoopResult:
    """States ``X`` (N, n), applied torque ``a`` (N,), unlimited command ``command`` (N,),
    ``limited`` (N,) bool, and ``linear_fraction`` of steps solved on the linear path."""

    X: np.ndarray
    a: np.ndarray
    command: np.ndarray
    limited: np.ndarray
    linear_fraction: float


def run_loop(
    Phi: np.ndarray, B_a: np.ndarray, W: np.ndarray, K: np.ndarray, g: np.ndarray,
    x0: np.ndarray, limits: Limits, dt: float, a0: float = 0.0,
    chunk: int = 2048, idle_steps: int = 25, force_steps: bool = False,
) -> LoopResult:
    """Simulate the closed loop of the module doc for ``N = len(g)`` samples.

    Parameters
    ----------
    Phi : (n, n) discrete state matrix.
    B_a : (n,) input vector of the assistance torque (ZOH).
    W : (N, n) known forcing ``G0 u[k] + G1 u[k+1]`` per step.
    K : (n,) linear part of the law; ``g`` (N,) its known part.
    x0 : (n,) initial state; ``a0`` the torque applied before the start (slew reference).
    limits : cap and slew rate.
    force_steps : step every sample (reference path, used by tests and benchmarks).
    """
    N, n = W.shape
    X = np.empty((N, n))
    a = np.empty(N)
    cmd = np.empty(N)
    limited = np.zeros(N, dtype=bool)
    x = np.array(x0, dtype=float)
    prev = float(a0)
    step_lim = limits.slew * dt
    cap = limits.cap
    has_limits = np.isfinite(cap) or np.isfinite(step_lim)

    Acl = Phi + np.outer(B_a, K)
    Wcl = W + np.outer(g, B_a)
    T = Q = Wt = None
    linear_steps = 0
    size = chunk
    k = 0
    while k < N:
        if not force_steps:
            if T is None:
                T, Q = scipy.linalg.schur(Acl, output="complex")
                Wt = Wcl @ Q.conj()
            L = min(size, N - k)
            Z = np.empty((L + 1, n), dtype=complex)
            Z[0] = Q.conj().T @ x
            for i in range(n - 1, -1, -1):
                drive = Wt[k:k + L, i].copy()
                if i < n - 1:
                    drive += Z[:L, i + 1:] @ T[i, i + 1:]
                lam = T[i, i]
                Z[1:, i] = lfilter([1.0], [1.0, -lam], drive, zi=[lam * Z[0, i]])[0]
            Xc = (Z @ Q.T).real
            u = Xc[:L] @ K + g[k:k + L]
            if has_limits:
                du = np.diff(np.concatenate([[prev], u]))
                bad = np.flatnonzero((np.abs(u) > cap) | (np.abs(du) > step_lim))
                m = int(bad[0]) if bad.size else L
            else:
                m = L
            X[k:k + m] = Xc[:m]
            a[k:k + m] = u[:m]
            cmd[k:k + m] = u[:m]
            if m:
                prev = float(u[m - 1])
                x = Xc[m]
            linear_steps += m
            k += m
            # grow the chunk while the loop stays linear, shrink it after a limit hit
            size = min(size * 2, 32768) if m == L else chunk
            if k >= N:
                break
        # sample-by-sample until the limits have been idle for ``idle_steps``
        idle = 0
        while k < N and (force_steps or idle < idle_steps):
            X[k] = x
            c = float(K @ x + g[k])
            ak = min(max(c, prev - step_lim), prev + step_lim)
            ak = min(max(ak, -cap), cap)
            a[k] = ak
            cmd[k] = c
            if ak != c:
                limited[k] = True
                idle = 0
            else:
                idle += 1
            x = Phi @ x + B_a * ak + W[k]
            prev = ak
            k += 1
    return LoopResult(X=X, a=a, command=cmd, limited=limited, linear_fraction=linear_steps / max(N, 1))
