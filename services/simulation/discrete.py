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

from ..lti import Integrator, Limits, bound_torque, first_order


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
    integral: tuple[float, np.ndarray, np.ndarray] | None = None,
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
    integral : ``(k_I, c, r)`` a controller state of the law: ``k_I`` [N m / (m s)], ``c`` (n,)
        the row of the integrated output over ``X``, ``r`` (N,) its reference. The state
        ``xi[k+1] = xi[k] + dt (c X[k] - r[k])`` (``xi[0] = 0``) is appended as the last column of
        the result's ``X`` and adds ``k_I xi[k]`` to the command; where a limit acts (or the clamp
        ``|k_I xi| <= cap``) it is stepped by :class:`services.lti.Integrator` (conditional
        integration), elsewhere it is part of the linear loop.
    """
    integ = None
    if integral is not None:
        k_I, c_row, r = integral
        Nw, n0 = W.shape
        c_row = np.asarray(c_row, dtype=float).reshape(n0)
        r = np.asarray(r, dtype=float).reshape(Nw)
        Phi = np.block([[Phi, np.zeros((n0, 1))], [dt * c_row[None, :], np.ones((1, 1))]])
        B_a = np.append(B_a, 0.0)
        W = np.column_stack([W, -dt * r])
        K = np.append(K, float(k_I))
        x0 = np.append(x0, 0.0)
        integ = Integrator(float(k_I), dt, limits.cap)
        e_row = np.append(c_row, 0.0)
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
            with np.errstate(over="ignore", invalid="ignore"):   # a chunk past a limit may diverge: cut below
                Xc = (Z @ Q.T).real
                u = Xc[:L] @ K + g[k:k + L]
            if has_limits:
                du = np.diff(np.concatenate([[prev], u]))
                over = (np.abs(u) > cap) | (np.abs(du) > step_lim) | ~np.isfinite(u)
                if integ is not None:   # the clamp of the integrator would act in the update of sample i
                    over |= np.abs(integ.k_I * Xc[1:, -1]) > integ.cap
                bad = np.flatnonzero(over)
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
            if integ is not None:
                integ.xi = float(x[-1])
                clamped = integ.clamped
                integ.advance(float(e_row @ x - r[k]), c, ak)
                if integ.clamped != clamped:
                    idle = 0
                x = Phi @ x + B_a * ak + W[k]
                x[-1] = integ.xi
            else:
                x = Phi @ x + B_a * ak + W[k]
            prev = ak
            k += 1
    return LoopResult(X=X, a=a, command=cmd, limited=limited, linear_fraction=linear_steps / max(N, 1))
