"""The discrete closed loop with torque limits (the discretisation is :mod:`services.lti`'s).

Continuous inputs known in advance (curvature, wind, remnant, delayed commands) are
held first-order (linear between samples, ``FOH``); the assistance torque, computed
at the sample instants by a digital controller, is held zero-order (``ZOH``).

The closed loop is written once for every scheme::

    X[k+1] = Phi X[k] + B_a a[k] + G0 u[k] + G1 u[k+1]
    a[k]   = limit( K X[k] + g[k] )                      (cap and slew rate)

:func:`run_loop` simulates it fast: while no limit is active the loop is linear, and
chunks of it are solved in complex Schur coordinates with one first-order recursion
(:func:`services.lti.first_order`) per state (upper-triangular recursion, exact up to
rounding); where a limit acts it steps sample by sample (:func:`services.lti.bound_torque`)
until the limits have been idle for a while.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..lti import Limits, bound_torque, first_order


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
                Z[1:, i] = first_order(T[i, i], drive, Z[0, i])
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
            ak = bound_torque(c, prev, cap, step_lim)[0]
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
