"""Continuous-time SIMO output-error identification with a shared denominator.

Model (paper section 3, REFERENCE section 3)::

    y_i(t) = B_i(s) / A(s) rho(t) + (free response of the initial state) + e_i(t),
    A(s) = s^n + a_1 s^(n-1) + ... + a_n,   deg B_i <= n - 1 (relative degree >= 1),

one input ``rho`` (curvature [1/m]), ``m`` outputs, ``n`` in 1..6.

Method
------
* The denominator is a product of second-order factors ``s^2 + a1 s + a2`` (plus one
  first-order factor ``s + c`` when ``n`` is odd), each parametrised by
  ``(log w_n, log 2 zeta)`` (``log c``): every candidate is stable and the search space is
  well scaled for any order (no raw monomials).
* Regressors are the states of the *parallel* realisation ``{1, s}/F_k rho`` of each factor,
  simulated with an exact first-order-hold discretisation and :func:`scipy.signal.lfilter`
  on second-order recursions (well conditioned at 100 Hz). The free responses of the same
  factors give the initial-condition regressors.
* Variable projection: for given factors, every output is linear in its numerator and its
  initial-condition coefficients (linear least squares, shared regressors); only the factor
  parameters are optimised, by :func:`scipy.optimize.least_squares`, from several starts.
* Outputs are weighted by ``1/sigma_i``, with ``sigma_i`` re-estimated from the residuals.
* The covariance of the monomial parameters ``(a, b_i)`` is a Newey-West (Bartlett)
  sandwich, robust to coloured output noise; the naive ``(J'WJ)^-1`` is kept for comparison.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.signal import lfilter

from ..errors import InputError
from ..lti import c2d_foh
from ._blas import single_thread_blas
from .dataset import OUTPUT_NAMES
ORDERS = range(1, 7)


class IdentificationError(InputError):
    """Data or settings that do not allow an identification; the message says why."""


# ---------------------------------------------------------------------------------------------
# factors ("sections") of the denominator
# ---------------------------------------------------------------------------------------------

def theta_to_sections(theta: np.ndarray, n: int) -> list[np.ndarray]:
    """Section coefficients from the search parameters.

    Parameters
    ----------
    theta : ndarray, shape (n,)
        Search parameters: per second-order section ``log w`` [log rad/s] and ``log 2 zeta``,
        then ``log c`` [log 1/s] for the first-order one.
    n : int
        Denominator order.

    Returns
    -------
    list of ndarray
        ``[a1, a2]`` for ``s^2 + a1 s + a2`` and ``[c]`` for ``s + c`` (stable by construction).
    """
    secs = []
    for k in range(n // 2):
        w = math.exp(theta[2 * k])
        two_zeta = math.exp(theta[2 * k + 1])
        secs.append(np.array([two_zeta * w, w * w]))
    if n % 2:
        secs.append(np.array([math.exp(theta[-1])]))
    return secs


def sections_to_theta(secs: Sequence[np.ndarray]) -> np.ndarray:
    """Search parameters of denominator sections (inverse of :func:`theta_to_sections`).

    Parameters
    ----------
    secs : sequence of ndarray, each shape (2,) or (1,)
        Denominator factors: ``[a1, a2]`` for ``s^2 + a1 s + a2`` [1/s, 1/s^2] and ``[c]`` for
        ``s + c`` [1/s]; total order n.

    Returns
    -------
    ndarray, shape (n,)
    """
    out = []
    for s in secs:
        if len(s) == 2:
            w = math.sqrt(s[1])
            out += [math.log(w), math.log(s[0] / w)]
        else:
            out.append(math.log(s[0]))
    return np.array(out)


def section_poly(sec: np.ndarray) -> np.ndarray:
    """Monic polynomial of one section, highest power first.

    Parameters
    ----------
    sec : ndarray, shape (2,) or (1,)
        ``[a1, a2]`` or ``[c]``.

    Returns
    -------
    ndarray, shape (3,) or (2,)
        ``[1, a1, a2]`` or ``[1, c]``.
    """
    return np.concatenate([[1.0], sec])


def denominator(secs: Sequence[np.ndarray]) -> np.ndarray:
    """Monic denominator of the sections.

    Parameters
    ----------
    secs : sequence of ndarray, each shape (2,) or (1,)
        Denominator factors: ``[a1, a2]`` for ``s^2 + a1 s + a2`` [1/s, 1/s^2] and ``[c]`` for
        ``s + c`` [1/s]; total order n.

    Returns
    -------
    ndarray, shape (n + 1,)
        Coefficients, highest power first.
    """
    a = np.array([1.0])
    for s in secs:
        a = np.polymul(a, section_poly(s))
    return a


def _basis_polys(secs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Numerator polynomials of the parallel basis: regressor j is ``p_j(s)/A(s) rho``."""
    polys = []
    for k, s in enumerate(secs):
        rest = np.array([1.0])
        for j, o in enumerate(secs):
            if j != k:
                rest = np.polymul(rest, section_poly(o))
        if len(s) == 2:
            polys.append(rest)                           # 1/F_k
            polys.append(np.polymul([1.0, 0.0], rest))   # s/F_k
        else:
            polys.append(rest)
    return polys


def numerators_from_coeffs(secs: Sequence[np.ndarray], coeffs: np.ndarray) -> np.ndarray:
    """Monomial numerators from section-basis coefficients.

    Parameters
    ----------
    secs : sequence of ndarray, each shape (2,) or (1,)
        Denominator factors: ``[a1, a2]`` for ``s^2 + a1 s + a2`` [1/s, 1/s^2] and ``[c]`` for
        ``s + c`` [1/s]; total order n.
    coeffs : ndarray, shape (m, n)
        Coefficients in the parallel basis ``{1, s}/F_k`` (output units per 1/m).

    Returns
    -------
    ndarray, shape (m, n)
        Numerator coefficients, highest power first.
    """
    n = sum(len(s) for s in secs)
    polys = _basis_polys(secs)
    M = np.zeros((n, n))
    for j, p in enumerate(polys):
        M[n - len(p):, j] = p
    return np.atleast_2d(coeffs) @ M.T


def coeffs_from_numerators(secs: Sequence[np.ndarray], nums: np.ndarray) -> np.ndarray:
    """Inverse of :func:`numerators_from_coeffs` (partial fractions over the sections).

    Parameters
    ----------
    secs : sequence of ndarray, each shape (2,) or (1,)
        Denominator factors: ``[a1, a2]`` for ``s^2 + a1 s + a2`` [1/s, 1/s^2] and ``[c]`` for
        ``s + c`` [1/s]; total order n.
    nums : ndarray, shape (m, n)
        Numerator coefficients, highest power first.

    Returns
    -------
    ndarray, shape (m, n)
        Coefficients in the parallel basis.
    """
    n = sum(len(s) for s in secs)
    polys = _basis_polys(secs)
    M = np.zeros((n, n))
    for j, p in enumerate(polys):
        M[n - len(p):, j] = p
    return np.linalg.solve(M, np.atleast_2d(nums).T).T


def sections_from_denominator(den: Sequence[float]) -> list[np.ndarray]:
    """Sections of a monic stable denominator.

    The roots are grouped into second-order factors (complex pairs, then real roots paired in
    increasing magnitude) and one first-order factor if n is odd.

    Parameters
    ----------
    den : sequence of float, length n + 1
        Monic denominator, highest power first.

    Returns
    -------
    list of ndarray
        Sections as in :func:`theta_to_sections`.
    """
    den = np.asarray(den, float)
    den = den / den[0]
    n = den.size - 1
    if n == 1:
        return [np.array([den[1]])]
    r = np.roots(den)
    cplx = sorted([z for z in r if z.imag > 1e-9 * max(1.0, abs(z))], key=abs)
    real = sorted([z.real for z in r if abs(z.imag) <= 1e-9 * max(1.0, abs(z))], key=abs)
    secs = [np.array([-2.0 * z.real, abs(z) ** 2]) for z in cplx]
    if len(real) % 2:
        last = real.pop()         # the fastest real pole alone
        odd = [np.array([-last])]
    else:
        odd = []
    for i in range(0, len(real), 2):
        p, q = real[i], real[i + 1]
        secs.append(np.array([-(p + q), p * q]))
    return secs + odd


def block_matrices(secs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Block-diagonal realisation of the parallel basis (states ``{1, s}/F_k rho``).

    Parameters
    ----------
    secs : sequence of ndarray, each shape (2,) or (1,)
        Denominator factors: ``[a1, a2]`` for ``s^2 + a1 s + a2`` [1/s, 1/s^2] and ``[c]`` for
        ``s + c`` [1/s]; total order n.

    Returns
    -------
    A : ndarray, shape (n, n)
        State matrix [1/s].
    B : ndarray, shape (n,)
        Input vector (input: curvature [1/m]).
    """
    n = sum(len(s) for s in secs)
    A = np.zeros((n, n))
    B = np.zeros(n)
    i = 0
    for s in secs:
        if len(s) == 2:
            A[i, i + 1] = 1.0
            A[i + 1, i] = -s[1]
            A[i + 1, i + 1] = -s[0]
            B[i + 1] = 1.0
            i += 2
        else:
            A[i, i] = -s[0]
            B[i] = 1.0
            i += 1
    return A, B


def block_recursion(Phi: np.ndarray, G: np.ndarray, u: np.ndarray, xi0: np.ndarray) -> np.ndarray:
    """States of ``xi[k+1] = Phi xi[k] + G u[k]``, ``xi[0] = xi0``, for one block.

    By :func:`scipy.signal.lfilter` on the block's characteristic recursion (vectorised,
    exact up to rounding).

    Parameters
    ----------
    Phi : ndarray, shape (b, b)
        Discrete state matrix of a block of size b = 1 or 2.
    G : ndarray, shape (b,)
        Input vector.
    u : ndarray, shape (N,)
        Input samples.
    xi0 : ndarray, shape (b,)
        Initial state.

    Returns
    -------
    ndarray, shape (N, b)
        ``xi[0..N-1]``.
    """
    N = u.size
    b = Phi.shape[0]
    out = np.empty((N, b))
    if b == 1:
        ut = np.empty(N)
        ut[0] = xi0[0]
        ut[1:] = G[0] * u[:-1]
        out[:, 0] = lfilter([1.0], [1.0, -Phi[0, 0]], ut)
        return out
    den = [1.0, -(Phi[0, 0] + Phi[1, 1]), Phi[0, 0] * Phi[1, 1] - Phi[0, 1] * Phi[1, 0]]
    w = np.empty((2, N))
    for j in range(2):
        ut = np.empty(N)
        ut[0] = xi0[j]
        ut[1:] = G[j] * u[:-1]
        w[j] = lfilter([1.0], den, ut)
    w1 = np.zeros((2, N))
    w1[:, 1:] = w[:, :-1]
    out[:, 0] = w[0] - Phi[1, 1] * w1[0] + Phi[0, 1] * w1[1]
    out[:, 1] = Phi[1, 0] * w1[0] + w[1] - Phi[0, 0] * w1[1]
    return out


def regressors(secs: Sequence[np.ndarray], u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Forced and free-response regressors of the parallel basis.

    Parameters
    ----------
    secs : sequence of ndarray, each shape (2,) or (1,)
        Denominator factors: ``[a1, a2]`` for ``s^2 + a1 s + a2`` [1/s, 1/s^2] and ``[c]`` for
        ``s + c`` [1/s]; total order n.
    u : ndarray, shape (N,) or (N, r)
        Inputs, uniformly sampled: curvature [1/m] in the first column, then any further
        inputs (for instance the assistance torque [N m]).
    dt : float
        Sample time [s].

    Returns
    -------
    forced : ndarray, shape (N, n r)
        Responses from rest (exact FOH) of the basis states, input j's in columns
        ``j n:(j + 1) n``.
    free : ndarray, shape (N, n)
        Free responses of the basis states.
    """
    U = np.asarray(u, float)
    U = U[:, None] if U.ndim == 1 else U
    N, r = U.shape
    n = sum(len(s) for s in secs)
    F = np.empty((N, n * r))
    H = np.empty((N, n))
    i = 0
    imp = np.zeros(N)
    imp[0] = 1.0
    for s in secs:
        Ab, Bb = block_matrices([s])
        b = Ab.shape[0]
        Phi, G0, G1 = c2d_foh(Ab, Bb[:, None], dt)
        G0, G1 = G0[:, 0], G1[:, 0]
        # xi = x - G1 u ; xi[k+1] = Phi xi[k] + (Phi G1 + G0) u[k] ; x[0] = 0
        for j in range(r):
            uj = U[:, j]
            xi = block_recursion(Phi, Phi @ G1 + G0, uj, -G1 * uj[0])
            F[:, j * n + i:j * n + i + b] = xi + np.outer(uj, G1)
        if b == 1:
            H[:, i] = lfilter([1.0], [1.0, -Phi[0, 0]], imp)
        else:
            den = [1.0, -(Phi[0, 0] + Phi[1, 1]), Phi[0, 0] * Phi[1, 1] - Phi[0, 1] * Phi[1, 0]]
            h = lfilter([1.0], den, imp)
            H[:, i] = h
            H[1:, i + 1] = h[:-1]
            H[0, i + 1] = 0.0
        i += b
    return F, H


def check_bounds(bounds, N: int) -> np.ndarray:
    """Checked segment bounds.

    Parameters
    ----------
    bounds : sequence of int or None
        Start index of each segment then N; None for one segment.
    N : int
        Number of samples.

    Returns
    -------
    ndarray of int, shape (S + 1,)
        ``[0, ..., N]``, strictly increasing.

    Raises
    ------
    IdentificationError
        If the bounds are not ``0 < ... < N`` in order.
    """
    if bounds is None:
        return np.array([0, N])
    b = np.asarray(bounds)
    if b.ndim != 1 or b.size < 2 or b[0] != 0 or b[-1] != N or np.any(np.diff(b) <= 0):
        raise IdentificationError(f"segments must be increasing start indices from 0 ending with N = {N}, "
                                  f"got {np.asarray(bounds).tolist()[:8]!r}")
    return b.astype(int)


def seg_regressors(secs: Sequence[np.ndarray], u: np.ndarray, dt: float,
                   bounds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Regressors of several segments fitted jointly.

    Parameters
    ----------
    secs : sequence of ndarray, each shape (2,) or (1,)
        Denominator factors: ``[a1, a2]`` for ``s^2 + a1 s + a2`` [1/s, 1/s^2] and ``[c]`` for
        ``s + c`` [1/s]; total order n.
    u : ndarray, shape (N,) or (N, r)
        Inputs (curvature [1/m] first, see :func:`regressors`), uniformly sampled.
    dt : float
        Sample time [s].
    bounds : ndarray of int, shape (S + 1,), optional
        Segment start indices then N (default: one segment).

    Returns
    -------
    forced : ndarray, shape (N, n r)
        Forced responses, each segment started from rest.
    free : ndarray, shape (N, n S)
        Free responses, segment k's in columns ``k n:(k + 1) n`` and zero outside its rows (one
        initial state per segment).
    """
    N = u.shape[0]
    b = np.array([0, N]) if bounds is None else np.asarray(bounds, int)
    S = b.size - 1
    if S == 1:
        return regressors(secs, u, dt)
    n = sum(len(s) for s in secs)
    F = np.empty((N, n * (1 if u.ndim == 1 else u.shape[1])))
    H = np.zeros((N, n * S))
    for k in range(S):
        a, e = b[k], b[k + 1]
        F[a:e], H[a:e, k * n:(k + 1) * n] = regressors(secs, u[a:e], dt)
    return F, H


def _clip_bounds(b: np.ndarray, n_id: int) -> np.ndarray:
    """Bounds of the first ``n_id`` samples."""
    inner = b[(b > 0) & (b < n_id)]
    return np.concatenate([[0], inner, [n_id]]).astype(int)


def _subsample(u: np.ndarray, Y: np.ndarray, b: np.ndarray, q: int, cap: int):
    """Every q-th sample of each segment (at most ``cap`` in all); returns (u, Y, bounds)."""
    idx, nb = [], [0]
    for k in range(b.size - 1):
        ii = np.arange(b[k], b[k + 1], q)
        ii = ii[: max(cap - nb[-1], 0)]
        if ii.size == 0:
            break
        idx.append(ii)
        nb.append(nb[-1] + ii.size)
    ii = np.concatenate(idx)
    return u[ii], Y[ii], np.array(nb)


# ---------------------------------------------------------------------------------------------
# result
# ---------------------------------------------------------------------------------------------

def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    """Normalised fit ``(1 - ||y - yhat|| / ||y - mean(y)||) * 100``.

    Parameters
    ----------
    y : ndarray, shape (N,)
        Measured output (any unit).
    yhat : ndarray, shape (N,)
        Simulated output (same unit).

    Returns
    -------
    float
        FIT [%] (100 is perfect; can be negative).
    """
    d = np.linalg.norm(y - np.mean(y))
    if d == 0.0:
        return float("nan")
    return float((1.0 - np.linalg.norm(y - yhat) / d) * 100.0)


def stack_inputs(curvature: np.ndarray, inputs: dict | None, names: Sequence[str]) -> np.ndarray:
    """The curvature and the further inputs as one array (the input of a MISO model).

    Parameters
    ----------
    curvature : ndarray, shape (N,)
        Road curvature [1/m].
    inputs : dict of str to ndarray, each shape (N,), or None
        Further inputs by name (SI units, e.g. ``assist_torque`` [N m]).
    names : sequence of str
        The further inputs taken, in this order (r - 1 of them).

    Returns
    -------
    ndarray, shape (N,) or (N, r)
        The curvature alone when ``names`` is empty, else the curvature then each input as columns.

    Raises
    ------
    IdentificationError
        Naming an input that is missing or whose length is not the curvature's.
    """
    u = np.asarray(curvature, float).ravel()
    if not names:
        return u
    cols = [u]
    for k in names:
        if inputs is None or k not in inputs:
            raise IdentificationError(f"the model has the input {k!r} beside the curvature; give its samples "
                                      f"(data with a {k} column)")
        v = np.asarray(inputs[k], float).ravel()
        if v.size != u.size:
            raise IdentificationError(f"input {k} has {v.size} samples but the curvature has {u.size}")
        cols.append(v)
    return np.column_stack(cols)


@dataclass
class OEModel:
    """An identified (or loaded) curvature-to-outputs model with a shared denominator.

    Parameters
    ----------
    outputs : tuple of str
        Output names, length m.
    sections : list of ndarray
        Denominator factors (see :func:`theta_to_sections`), total order n.
    coeffs : ndarray, shape (m, n)
        Numerator coefficients in the parallel basis ``{1, s}/F_k`` (output SI units per 1/m).
    dt : float
        Sample time of the data [s].
    cov : ndarray, shape (n + m n r, n + m n r), optional
        Covariance of the monomial parameters ``[a_1..a_n, b_1 (n, highest power first), ...,
        b_m]`` (curvature), then the further inputs' numerators in the same layout, input after
        input (:meth:`param_names`; r = 1 without further input), a Newey-West sandwich.
    cov_naive : ndarray, shape (n + m n r, n + m n r), optional
        The same from ``(J'WJ)^-1`` (white-noise assumption).
    fit : dict of str to float
        FIT [%] per output on validation data (or identification data if no split).
    fit_identification : dict of str to float
        FIT [%] per output on the identification data.
    sigma : dict of str to float
        Residual rms per output (units of the output).
    ic : ndarray, shape (m, n S), optional
        Initial-condition coefficients (free-response regressors) of the fit.
    extra_inputs : tuple of str, default ()
        Names of further inputs beside the curvature (for instance ``assist_torque`` [N m]: the
        assistance's torque at the wheel, an input of the driver-vehicle-road loop), r - 1 of them.
        The curvature channel is then the loop without them (the driver alone).
    extra_coeffs : ndarray, shape (m, n (r - 1)), optional
        Numerator coefficients of the further inputs in the parallel basis, input j's in
        columns ``j n:(j + 1) n`` (output SI units per input unit).
    info : dict
        Settings and diagnostics (starts, cost, wall time, NW lag, samples, split...).
    provenance : dict
        Source path, sha256, time range of the data.
    """

    outputs: tuple[str, ...]
    sections: list[np.ndarray]
    coeffs: np.ndarray
    dt: float
    cov: np.ndarray | None = None
    cov_naive: np.ndarray | None = None
    fit: dict[str, float] = field(default_factory=dict)
    fit_identification: dict[str, float] = field(default_factory=dict)
    sigma: dict[str, float] = field(default_factory=dict)
    ic: np.ndarray | None = None
    extra_inputs: tuple[str, ...] = ()
    extra_coeffs: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    @property
    def order(self) -> int:
        return int(sum(len(s) for s in self.sections))

    @property
    def denominator(self) -> np.ndarray:
        return denominator(self.sections)

    @property
    def numerators(self) -> np.ndarray:
        return numerators_from_coeffs(self.sections, self.coeffs)

    @property
    def poles(self) -> np.ndarray:
        return np.sort_complex(np.roots(self.denominator))

    @property
    def inputs(self) -> tuple[str, ...]:
        """Input names: ``curvature`` then :attr:`extra_inputs`."""
        return ("curvature",) + tuple(self.extra_inputs)

    def input_numerators(self, name: str) -> np.ndarray:
        """Numerators of one further input, shape (m, n) (highest power first).

        Parameters
        ----------
        name : str
            One of :attr:`extra_inputs`.

        Returns
        -------
        ndarray, shape (m, n)

        Raises
        ------
        InputError
            Naming the model's inputs if ``name`` is not one.
        """
        if name not in self.extra_inputs:
            raise InputError(f"input {name!r} is not in the model; it has {', '.join(self.inputs)}")
        j = self.extra_inputs.index(name)
        n = self.order
        return numerators_from_coeffs(self.sections, np.asarray(self.extra_coeffs)[:, j * n:(j + 1) * n])

    def curvature_channel(self) -> "OEModel":
        """The model of the curvature input alone (itself when it has no further input).

        For a model identified with the assistance torque as a second input, this is the
        driver-vehicle-road loop without the assistance: the feedforward generator. Its
        covariances are the curvature block of the joint ones (the marginal distribution); its
        FIT, sigma and initial conditions stay those of the joint fit (a simulation of the
        curvature channel alone does not reproduce an assisted trial's data).

        Returns
        -------
        OEModel
        """
        if not self.extra_inputs:
            return self
        from dataclasses import replace

        P = self.order * (1 + len(self.outputs))
        cut = (lambda c: None if c is None else np.asarray(c)[:P, :P].copy())
        info = dict(self.info)
        info["curvature_channel_of"] = list(self.inputs)
        return replace(self, extra_inputs=(), extra_coeffs=None, cov=cut(self.cov), cov_naive=cut(self.cov_naive),
                       info=info)

    def all_coeffs(self) -> np.ndarray:
        """Basis coefficients of every input.

        Returns
        -------
        ndarray, shape (m, n r)
            The curvature's (:attr:`coeffs`) then the further inputs' (:attr:`extra_coeffs`).
        """
        if not self.extra_inputs:
            return np.asarray(self.coeffs, float)
        return np.hstack([np.asarray(self.coeffs, float), np.asarray(self.extra_coeffs, float)])

    def input_matrix(self, curvature: np.ndarray, inputs: dict | None = None) -> np.ndarray:
        """The model's inputs as one array.

        Parameters
        ----------
        curvature : ndarray, shape (N,)
            Road curvature [1/m].
        inputs : dict of str to ndarray, each shape (N,), optional
            The further inputs, by name (needed when the model has :attr:`extra_inputs`).

        Returns
        -------
        ndarray, shape (N,) or (N, r)

        Raises
        ------
        InputError
            Naming the missing input, or one of another length.
        """
        return stack_inputs(curvature, inputs, self.extra_inputs)

    def index(self, output: str) -> int:
        """Position of an output.

        Parameters
        ----------
        output : str
            One of :attr:`outputs`.

        Returns
        -------
        int

        Raises
        ------
        InputError
            Naming the known outputs if ``output`` is not one.
        """
        try:
            return self.outputs.index(output)
        except ValueError:
            raise InputError(f"output {output!r} is not in the model; it has {', '.join(self.outputs)}") from None

    def zpk(self, output: str) -> tuple[np.ndarray, np.ndarray, float]:
        """Zeros, poles and gain of one output.

        Parameters
        ----------
        output : str
            One of :attr:`outputs`.

        Returns
        -------
        zeros : ndarray of complex, shape (<= n - 1,)
            [1/s].
        poles : ndarray of complex, shape (n,)
            [1/s].
        gain : float
            Leading numerator coefficient (output units per 1/m, times s^(n - 1 - nz)).
        """
        b = np.trim_zeros(self.numerators[self.index(output)], "f")
        scale = np.max(np.abs(b)) if b.size else 0.0
        while b.size > 1 and abs(b[0]) < 1e-12 * scale:
            b = b[1:]
        zeros = np.sort_complex(np.roots(b)) if b.size > 1 else np.array([])
        gain = float(b[0]) if b.size else 0.0
        return zeros, self.poles, gain

    def zpk_string(self, output: str, digits: int = 4) -> str:
        """The transfer function as text, ``k (s + z1)... / ((s + p1)(s^2 + a s + b)...)``.

        Parameters
        ----------
        output : str
            One of :attr:`outputs`.
        digits : int, default 4
            Significant digits.

        Returns
        -------
        str
        """
        z, p, k = self.zpk(output)
        return f"{k:.{digits}g}{_factors(z, digits)}/{_factors(p, digits, paren=True)}"

    def dc_gain(self, output: str) -> float:
        """Steady-state gain of one output.

        Parameters
        ----------
        output : str
            One of :attr:`outputs`.

        Returns
        -------
        float
            Output SI units per 1/m of curvature.
        """
        den = self.denominator
        return float(self.numerators[self.index(output)][-1] / den[-1])

    def tf(self, output: str | None = None):
        """python-control transfer function of one output, or of all.

        Parameters
        ----------
        output : str, optional
            One of :attr:`outputs`; None for the single-input, m-output system.

        Returns
        -------
        control.TransferFunction
            Continuous time, input curvature [1/m].
        """
        import control

        den = self.denominator
        if output is not None:
            return control.tf(self.numerators[self.index(output)], den, inputs="curvature",
                              outputs=output, name=f"ff_{output}")
        nums = [[list(b)] for b in self.numerators]
        dens = [[list(den)] for _ in self.outputs]
        return control.tf(nums, dens, inputs=["curvature"], outputs=list(self.outputs), name="feedforward")

    def ss(self):
        """python-control state space in the (well-conditioned) parallel block realisation.

        Returns
        -------
        control.StateSpace
            Continuous time; 1 input (curvature [1/m]), n states, m outputs (:attr:`outputs`).
        """
        import control

        A, B, C, D = self.matrices()
        return control.ss(A, B.reshape(-1, 1), C, D.reshape(-1, 1), inputs=["curvature"],
                          outputs=list(self.outputs), name="feedforward")

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The arrays of :meth:`ss` without python-control (the assistance builds its generator
        from them at start-up).

        Returns
        -------
        A : ndarray, shape (n, n)
        B : ndarray, shape (n,)
            From the curvature [1/m].
        C : ndarray, shape (m, n)
            To the outputs (:attr:`outputs`, SI units).
        D : ndarray, shape (m,)
            Zero (strictly proper).
        """
        A, B = block_matrices(self.sections)
        return (np.asarray(A, float), np.asarray(B, float).ravel(), np.asarray(self.coeffs, float),
                np.zeros(len(self.outputs)))

    def simulate(self, curvature: np.ndarray, ic: np.ndarray | None = None,
                 bounds: np.ndarray | None = None, inputs: dict | None = None) -> np.ndarray:
        """Outputs on a curvature sequence sampled at :attr:`dt` (exact FOH).

        Parameters
        ----------
        curvature : ndarray, shape (N,)
            Road curvature [1/m].
        ic : ndarray, shape (m, n S), optional
            Free-response coefficients (default: from rest).
        bounds : ndarray of int, shape (S + 1,), optional
            Segment start indices then N; each segment restarts with its own initial state.
        inputs : dict of str to ndarray, each shape (N,), optional
            The further inputs (:attr:`extra_inputs`), needed when the model has some.

        Returns
        -------
        ndarray, shape (N, m)
            Outputs (SI units of each output).
        """
        u = self.input_matrix(curvature, inputs)
        F, H = seg_regressors(self.sections, u, self.dt, bounds)
        Y = F @ self.all_coeffs().T
        if ic is not None:
            Y = Y + H @ np.asarray(ic).T
        return Y

    def param_names(self) -> list[str]:
        """Names of the monomial parameters, in the order of :attr:`cov`.

        Returns
        -------
        list of str
            ``a1..an`` then ``<output>.b0..b(n-1)`` for each output (curvature), then
            ``<input>.<output>.b0..`` for each further input and output.
        """
        n = self.order
        names = [f"a{j}" for j in range(1, n + 1)]
        for o in self.outputs:
            names += [f"{o}.b{j}" for j in range(n)]
        for k in self.extra_inputs:
            for o in self.outputs:
                names += [f"{k}.{o}.b{j}" for j in range(n)]
        return names

    def bode(self, omega: np.ndarray, output: str, sd: float = 1.96):
        """Bode data of one output with confidence half-widths.

        Delta method on the sandwich covariance (zero half-widths when there is none).

        Parameters
        ----------
        omega : ndarray, shape (F,)
            Angular frequencies [rad/s].
        output : str
            One of :attr:`outputs`.
        sd : float, default 1.96
            Half-width in standard deviations.

        Returns
        -------
        mag_db : ndarray, shape (F,)
            Magnitude [dB].
        phase_deg : ndarray, shape (F,)
            Phase [deg].
        mag_hw : ndarray, shape (F,)
            Half-width of the magnitude [dB].
        phase_hw : ndarray, shape (F,)
            Half-width of the phase [deg].
        """
        n = self.order
        i = self.index(output)
        a = self.denominator
        b = self.numerators[i]
        s = 1j * np.asarray(omega, float)
        A = np.polyval(a, s)
        Bv = np.polyval(b, s)
        G = Bv / A
        mag = 20 * np.log10(np.abs(G))
        ph = np.degrees(np.unwrap(np.angle(G)))
        if self.cov is None:
            z = np.zeros_like(mag)
            return mag, ph, z, z
        idx = list(range(n)) + list(range(n + i * n, n + (i + 1) * n))
        C = self.cov[np.ix_(idx, idx)]
        # d ln G / d a_j = - s^(n-j) / A ; d ln G / d b_k = s^(n-1-k) / B
        D = np.empty((s.size, 2 * n), complex)
        for j in range(1, n + 1):
            D[:, j - 1] = -(s ** (n - j)) / A
        for k in range(n):
            D[:, n + k] = (s ** (n - 1 - k)) / Bv
        dr, di = D.real, D.imag
        var_ln = np.einsum("fi,ij,fj->f", dr, C, dr)
        var_ph = np.einsum("fi,ij,fj->f", di, C, di)
        mag_sd = sd * 20 / math.log(10) * np.sqrt(np.maximum(var_ln, 0))
        ph_sd = sd * np.degrees(np.sqrt(np.maximum(var_ph, 0)))
        return mag, ph, mag_sd, ph_sd

    def pole_sd(self) -> np.ndarray:
        """Standard deviations of the poles' real and imaginary parts.

        By the delta method on the sandwich covariance (zeros when there is none).

        Returns
        -------
        ndarray, shape (n, 2)
            ``[sd Re, sd Im]`` [1/s] of :attr:`poles`, same order.
        """
        n = self.order
        a = self.denominator
        p = self.poles
        if self.cov is None:
            return np.zeros((n, 2))
        # dp/da_j = -p^(n-j) / A'(p)
        dA = np.polyval(np.polyder(a), p)
        C = self.cov[:n, :n]
        out = np.empty((n, 2))
        for k, pk in enumerate(p):
            d = np.array([-(pk ** (n - j)) / dA[k] for j in range(1, n + 1)])
            out[k, 0] = math.sqrt(max(d.real @ C @ d.real, 0.0))
            out[k, 1] = math.sqrt(max(d.imag @ C @ d.imag, 0.0))
        return out

    def summary(self) -> dict:
        """JSON-ready summary.

        Returns
        -------
        dict
            ``order``, ``denominator``, ``poles``, ``outputs`` with ``numerator``, ``zeros``,
            ``gain``, ``dc_gain``, ``fit_percent``, ``zpk``.
        """
        outs = {}
        for o in self.outputs:
            z, p, k = self.zpk(o)
            outs[o] = {
                "numerator": [float(v) for v in self.numerators[self.index(o)]],
                "zeros": _cplx_list(z),
                "gain": k,
                "dc_gain": self.dc_gain(o),
                "fit_percent": self.fit.get(o),
                "fit_identification_percent": self.fit_identification.get(o),
                "sigma": self.sigma.get(o),
                "zpk": self.zpk_string(o),
            }
        doc = {
            "order": self.order,
            "denominator": [float(v) for v in self.denominator],
            "poles": _cplx_list(self.poles),
            "inputs": list(self.inputs),
            "outputs": outs,
            "sample_time": self.dt,
        }
        if self.extra_inputs:
            den = self.denominator
            doc["extra_inputs"] = {
                k: {o: {"numerator": [float(v) for v in nums[i]], "dc_gain": float(nums[i][-1] / den[-1])}
                    for i, o in enumerate(self.outputs)}
                for k, nums in ((k, self.input_numerators(k)) for k in self.extra_inputs)}
        return doc


def _cplx_list(z: np.ndarray) -> list:
    out = []
    for v in z:
        v = complex(v)
        out.append(v.real if abs(v.imag) < 1e-12 * max(1.0, abs(v)) else [v.real, v.imag])
    return out


def _factors(roots: np.ndarray, digits: int, paren: bool = False) -> str:
    parts = []
    done = set()
    roots = list(roots)
    for i, r in enumerate(roots):
        if i in done:
            continue
        if abs(r.imag) > 1e-9 * max(1.0, abs(r)):
            # pair with conjugate
            j = min((j for j in range(len(roots)) if j not in done and j != i),
                    key=lambda j: abs(roots[j] - np.conj(r)), default=None)
            if j is not None:
                done.add(j)
            parts.append(f"(s^2 + {-2 * r.real:.{digits}g}s + {abs(r) ** 2:.{digits}g})")
        else:
            c = -r.real
            parts.append(f"(s + {c:.{digits}g})" if c >= 0 else f"(s - {-c:.{digits}g})")
        done.add(i)
    if not parts:
        return "1" if paren else ""
    text = "".join(parts)
    return f"({text})" if paren and len(parts) > 1 else text


# ---------------------------------------------------------------------------------------------
# fit
# ---------------------------------------------------------------------------------------------

def _starts(n: int, dt: float, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Starting factor sets: a deterministic spread plus log-uniform random draws."""
    wmax = min(60.0, 0.3 / dt)
    starts = []
    # deterministic: natural frequencies spread geometrically from 0.7 to a few rad/s
    nq = n // 2 + n % 2
    ws = np.geomspace(0.7, min(8.0 * nq, wmax), nq) if nq > 1 else np.array([1.5])
    secs = [np.array([2 * 1.0 * w, w * w]) for w in ws[: n // 2]]
    if n % 2:
        secs.append(np.array([ws[-1]]))
    starts.append(sections_to_theta(secs))
    while len(starts) < count:
        th = []
        for _ in range(n // 2):
            w = math.exp(rng.uniform(math.log(0.2), math.log(wmax)))
            z2 = math.exp(rng.uniform(math.log(0.4), math.log(6.0)))
            th += [math.log(w), math.log(z2)]
        if n % 2:
            th.append(rng.uniform(math.log(0.1), math.log(wmax)))
        starts.append(np.array(th))
    return starts


def _bounds(n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Search box: natural frequencies / real poles in [1e-3, 2/dt] rad/s, 2 zeta in [0.02, 200]."""
    wlo, whi = math.log(1e-3), math.log(2.0 / dt)
    lo, hi = [], []
    for _ in range(n // 2):
        lo += [wlo, math.log(0.02)]
        hi += [whi, math.log(200.0)]
    if n % 2:
        lo.append(wlo)
        hi.append(whi)
    return np.array(lo), np.array(hi)


class _Problem:
    """Variable-projection residuals on the identification part."""

    def __init__(self, u: np.ndarray, Y: np.ndarray, dt: float, n: int, bounds: np.ndarray | None = None):
        self.u, self.Y, self.dt, self.n = u, Y, dt, n
        self.bounds = np.array([0, u.shape[0]]) if bounds is None else np.asarray(bounds, int)
        self.w = 1.0 / np.std(Y, axis=0)
        self.nfev = 0

    def regs(self, theta: np.ndarray) -> np.ndarray:
        F, H = seg_regressors(theta_to_sections(theta, self.n), self.u, self.dt, self.bounds)
        return np.hstack([F, H])

    def solve(self, theta: np.ndarray):
        secs = theta_to_sections(theta, self.n)
        F, H = seg_regressors(secs, self.u, self.dt, self.bounds)
        R = np.hstack([F, H])
        if not np.all(np.isfinite(R)):
            return secs, R, None, None
        scale = np.linalg.norm(R, axis=0)
        scale[scale == 0] = 1.0
        Rs = R / scale
        Q, Rr = np.linalg.qr(Rs)
        d = np.abs(np.diag(Rr))
        if d.min() < 1e-10 * d.max():
            # (nearly) coincident factors: fall back to the rank-revealing solve
            P, *_ = np.linalg.lstsq(Rs, self.Y, rcond=1e-10)
        else:
            P = scipy.linalg.solve_triangular(Rr, Q.T @ self.Y)
        P = P / scale[:, None]
        E = self.Y - R @ P
        return secs, R, P, E

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        self.nfev += 1
        _, _, _, E = self.solve(theta)
        if E is None:
            return np.full(self.Y.size, 1e6)
        return (E * self.w).ravel()


def identify(
    curvature: np.ndarray,
    outputs: dict[str, np.ndarray] | np.ndarray,
    dt: float,
    order: int = 2,
    split: float = 0.7,
    starts: int = 6,
    seed: int = 0,
    nw_lag: int | None = None,
    output_names: Sequence[str] | None = None,
    provenance: dict | None = None,
    progress: Callable[[str, float], None] | None = None,
    covariance: bool = True,
    segments: Sequence[int] | np.ndarray | None = None,
    inputs: dict[str, np.ndarray] | None = None,
) -> OEModel:
    """Identify the shared-denominator output-error model.

    Parameters
    ----------
    curvature : ndarray, shape (N,)
        Input: road curvature [1/m], uniformly sampled at ``dt``.
    outputs : dict of str to ndarray, each shape (N,), or ndarray, shape (N, m)
        Measured outputs (SI units); an array needs ``output_names``.
    dt : float
        Sample time [s], > 0.
    order : int, default 2
        Denominator order n, 1..6.
    split : float, default 0.7
        Fraction of the samples (from the start) used for identification, in (0, 1]; the rest
        is the validation part on which FIT is computed (identification data if 1).
    starts : int, default 6
        Number of starting points (one deterministic spread, the rest seeded random).
    seed : int, default 0
        Seed of the random starts.
    nw_lag : int, optional
        Newey-West lag [samples]; None chooses it from the residual autocorrelation.
    output_names : sequence of str, optional
        Names of the columns of an array ``outputs``.
    provenance : dict, optional
        Source path, sha256, time range, kept in the model.
    progress : callable, optional
        ``progress(stage, fraction)``.
    covariance : bool, default True
        Compute the sandwich covariance (needed for Bode confidence bounds).
    segments : sequence of int, shape (S + 1,), optional
        Start index of each segment then N (default one segment): the segments are fitted
        jointly, one model and one initial state per segment. The split is on the concatenated
        samples; a segment that starts in the validation part gets its initial state estimated
        on its own data with the model fixed (as MATLAB ``compare`` does).
    inputs : dict of str to ndarray, each shape (N,), optional
        Further measured inputs beside the curvature, sharing the denominator (a MISO model): the
        assistance torque [N m] of an assisted trial, which drives the driver-vehicle-road loop
        as the curvature does. The curvature channel is then the loop without them.

    Returns
    -------
    OEModel

    Raises
    ------
    IdentificationError
        Order out of range, too few samples, input not persistently exciting, non-finite data.
    """
    with single_thread_blas():
        return _identify(curvature, outputs, dt, order, split, starts, seed, nw_lag, output_names,
                         provenance, progress, covariance, segments, inputs)


def _identify(curvature, outputs, dt, order, split, starts, seed, nw_lag, output_names, provenance,
              progress, covariance, segments=None, inputs=None) -> OEModel:
    t0 = time.perf_counter()
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order not in ORDERS:
        raise IdentificationError(f"order must be an integer in 1..6, got {order!r}")
    n = int(order)
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise IdentificationError(f"dt must be a number, got {dt!r}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise IdentificationError(f"dt must be finite and > 0, got {dt!r}")
    if not (isinstance(split, (int, float)) and 0.0 < float(split) <= 1.0):
        raise IdentificationError(f"split must be in (0, 1], got {split!r}")
    u = np.asarray(curvature, float).ravel()
    if isinstance(outputs, dict):
        names = tuple(outputs)
        Y = np.column_stack([np.asarray(outputs[k], float).ravel() for k in names]) if names else np.zeros((u.size, 0))
    else:
        Y = np.asarray(outputs, float)
        if Y.ndim == 1:
            Y = Y[:, None]
        names = tuple(output_names) if output_names is not None else tuple(f"y{i}" for i in range(Y.shape[1]))
        if len(names) != Y.shape[1]:
            raise IdentificationError(f"output_names has {len(names)} names for {Y.shape[1]} output columns")
    if Y.shape[1] == 0:
        raise IdentificationError("no output to identify: give at least one of " + ", ".join(OUTPUT_NAMES))
    if Y.shape[0] != u.size:
        raise IdentificationError(f"curvature has {u.size} samples but the outputs have {Y.shape[0]}")
    extra = tuple(inputs or {})
    for k in extra:
        if k == "curvature" or k in names:
            raise IdentificationError(f"input {k!r} is also the curvature or an output")
    curv = u
    u = stack_inputs(curv, inputs, extra)
    X = {k: u[:, 1 + j] for j, k in enumerate(extra)}
    for name, col in [("curvature", curv)] + list(X.items()) + [(k, Y[:, i]) for i, k in enumerate(names)]:
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            raise IdentificationError(f"{name}: non-finite value {float(col[bad[0]])!r} at sample {int(bad[0])}")
    N = curv.size
    n_in = 1 + len(extra)
    n_id = int(round(N * float(split)))
    need = max(50, 20 * (3 * n))
    if n_id < need:
        raise IdentificationError(
            f"too few samples for order {n}: {n_id} identification samples (split {split}) of {N}, need >= {need}")
    bounds = check_bounds(segments, N)
    b_id = _clip_bounds(bounds, n_id)
    u_id, Y_id = u[:n_id], Y[:n_id]
    c_id = curv[:n_id]
    if np.ptp(c_id) <= 1e-9 * max(1.0, float(np.max(np.abs(c_id)))) or np.max(np.abs(c_id)) == 0:
        raise IdentificationError(
            f"curvature is not persistently exciting: constant {c_id[0]!r} 1/m over the identification part")
    for k in extra:
        if np.ptp(X[k][:n_id]) == 0:
            raise IdentificationError(f"input {k} is constant ({float(X[k][0]):g}) over the identification part: "
                                      f"it cannot be an input of the model (leave it out: --assist-torque auto "
                                      f"or ignore)")
    for i, k in enumerate(names):
        if np.std(Y_id[:, i]) == 0:
            raise IdentificationError(f"output {k} is constant ({Y_id[0, i]!r}) over the identification part")
    prob = _Problem(u_id, Y_id, dt, n, b_id)
    # excitation of order n: the forced regressors at a neutral start must be independent
    secs0 = theta_to_sections(_starts(n, dt, 1, np.random.default_rng(0))[0], n)
    F0, _ = seg_regressors(secs0, u_id, dt, b_id)
    sv = np.linalg.svd(F0 / np.linalg.norm(F0, axis=0), compute_uv=False)
    if sv[-1] < 1e-7 * sv[0]:
        what = "curvature is" if not extra else "the inputs (" + ", ".join(("curvature",) + extra) + ") are"
        raise IdentificationError(
            f"{what} not persistently exciting for order {n} (regressor condition {sv[0] / max(sv[-1], 1e-300):.3g}); "
            "use a lower order or richer data")

    rng = np.random.default_rng(seed)
    th_starts = _starts(n, dt, max(1, int(starts)), rng)
    # the starts run on a subsampled copy (at most 20 Hz), the best one is refined on all samples
    q = max(1, min(10, int(round(0.05 / dt))))
    n_coarse = min(n_id // q, 12000)          # at most 10 minutes at 20 Hz for the starts
    if q > 1 and n_coarse >= need:
        u_c, Y_c, b_c = _subsample(u_id, Y_id, b_id, q, n_coarse)
        coarse = _Problem(u_c, Y_c, dt * q, n, b_c)
    else:
        coarse = prob
    lo_c, hi_c = _bounds(n, dt * (q if coarse is not prob else 1))
    lo, hi = _bounds(n, dt)
    timing = {}
    tic = time.perf_counter()
    results = []
    for j, th in enumerate(th_starts):
        try:
            r = least_squares(coarse.residuals, np.clip(th, lo_c + 1e-9, hi_c - 1e-9), method="trf",
                              bounds=(lo_c, hi_c), max_nfev=15 * (n + 1), xtol=1e-8, ftol=1e-8, gtol=1e-8,
                              diff_step=1e-7)
            results.append((float(r.cost), r.x))
        except (ValueError, np.linalg.LinAlgError):
            pass
        if progress:
            progress("starts", (j + 1) / len(th_starts))
    if not results:
        raise IdentificationError("the optimisation failed from every start")
    results.sort(key=lambda c: c[0])
    theta = results[0][1]
    timing["starts_s"] = time.perf_counter() - tic

    def refine(pr: _Problem, th: np.ndarray, passes: int, lo_, hi_, tol: float) -> np.ndarray:
        """Re-estimate the output weights 1/sigma_i from the residuals and re-optimise."""
        for _ in range(passes):
            _, _, _, E_ = pr.solve(th)
            w_new = 1.0 / np.maximum(np.sqrt(np.mean(E_ ** 2, axis=0)), 1e-300)
            change = np.max(np.abs(w_new / pr.w - 1.0))
            pr.w = w_new
            r_ = least_squares(pr.residuals, np.clip(th, lo_ + 1e-9, hi_ - 1e-9), method="trf", bounds=(lo_, hi_),
                               max_nfev=30 * (n + 1), xtol=tol, ftol=tol, gtol=tol, diff_step=1e-7)
            th = r_.x
            if progress:
                progress("refine", 0.5 if pr is not prob else 0.75)
            if change < 0.01:
                break
        return th

    tic = time.perf_counter()
    if coarse is not prob:
        theta = refine(coarse, theta, 2, lo_c, hi_c, 1e-9)
    prob.w = coarse.w.copy()
    theta = refine(prob, theta, 3, lo, hi, 1e-10)
    timing["refine_s"] = time.perf_counter() - tic
    if progress:
        progress("refine", 1.0)
    secs, R, P, E = prob.solve(theta)
    coeffs = P[:n].T.copy()
    extra_coeffs = P[n:n * n_in].T.copy() if extra else None
    call = P[:n * n_in].T
    ic_id = P[n * n_in:].T.copy()
    sigma = np.sqrt(np.mean(E ** 2, axis=0))
    prob.w = 1.0 / sigma
    # the spread of the best costs over starts tells whether they agree
    costs = [c for c, _ in results]
    S, S_id = bounds.size - 1, b_id.size - 1
    ic = np.zeros((len(names), n * S))
    ic[:, :n * S_id] = ic_id
    model = OEModel(outputs=names, sections=secs, coeffs=coeffs, dt=dt, ic=ic,
                    sigma={k: float(sigma[i]) for i, k in enumerate(names)},
                    extra_inputs=extra, extra_coeffs=extra_coeffs, provenance=dict(provenance or {}))
    # FIT: simulate the whole record with the estimated initial states (segments that start in
    # the validation part: their initial state from their own data, the model fixed)
    Fa, Ha = seg_regressors(secs, u, dt, bounds)
    for k in range(S_id, S):
        a, e = bounds[k], bounds[k + 1]
        Hk = Ha[a:e, k * n:(k + 1) * n]
        Rk = Y[a:e] - Fa[a:e] @ call.T
        ic[:, k * n:(k + 1) * n] = np.linalg.lstsq(Hk, Rk, rcond=1e-10)[0].T
    model.ic = ic
    Yh = Fa @ call.T + Ha @ ic.T
    model.fit_identification = {k: fit_percent(Y_id[:, i], Yh[:n_id, i]) for i, k in enumerate(names)}
    if n_id < N:
        model.fit = {k: fit_percent(Y[n_id:, i], Yh[n_id:, i]) for i, k in enumerate(names)}
    else:
        model.fit = dict(model.fit_identification)
    model.info = {
        "samples": int(N), "identification_samples": int(n_id), "validation_samples": int(N - n_id),
        "split": float(split), "starts": len(th_starts), "start_costs": costs,
        "starts_within_1e-6": int(sum(c <= costs[0] * (1 + 1e-6) + 1e-300 for c in costs)),
        "nfev": prob.nfev, "nfev_coarse": coarse.nfev if coarse is not prob else 0, "subsample": q,
        "fit_on": "validation" if n_id < N else "identification",
        "segments": bounds.tolist(), "segments_validation_ic": int(S - S_id),
    }
    if covariance:
        tic = time.perf_counter()
        _covariance(model, prob, theta, R, P, E, nw_lag)
        timing["covariance_s"] = time.perf_counter() - tic
        if progress:
            progress("covariance", 1.0)
    model.info["timing"] = timing
    model.info["wall_s"] = time.perf_counter() - t0
    return model


def identify_dataset(ds, order: int = 2, split: float = 0.7, outputs: Sequence[str] | None = None,
                     **kw) -> OEModel:
    """:func:`identify` on a dataset (provenance kept).

    Parameters
    ----------
    ds : Dataset
        A :class:`services.identification.dataset.Dataset` (its segment bounds are used).
    order : int, default 2
        Denominator order, 1..6.
    split : float, default 0.7
        Identification fraction, in (0, 1].
    outputs : sequence of str, optional
        Outputs to fit (default: all of the dataset's).
    **kw
        Further :func:`identify` arguments (``inputs`` defaults to the dataset's further inputs,
        :attr:`Dataset.inputs <services.identification.dataset.Dataset.inputs>`; ``inputs={}``
        fits the curvature alone).

    Returns
    -------
    OEModel
    """
    names = [o for o in (outputs or ds.outputs) if o in ds.outputs]
    missing = [o for o in (outputs or []) if o not in ds.outputs]
    if missing:
        raise IdentificationError(f"{ds.source}: no column {', '.join(missing)} (has {', '.join(ds.outputs)})")
    kw.setdefault("inputs", dict(ds.inputs) or None)
    return identify(ds.curvature, {o: ds.outputs[o] for o in names}, ds.dt, order=order, split=split,
                    provenance=ds.provenance(), segments=ds.segment_bounds, **kw)


def choose_nw_lag(E: np.ndarray, threshold: float = 0.05) -> int:
    """Newey-West lag from the residuals' autocorrelation.

    Twice the largest lag at which an output's residual autocorrelation first falls below
    ``threshold`` (at least 1, at most N/4).

    Parameters
    ----------
    E : ndarray, shape (N, m)
        Residuals per output.
    threshold : float, default 0.05
        Autocorrelation level (dimensionless).

    Returns
    -------
    int
        Lag [samples].
    """
    N = E.shape[0]
    nfft = 1 << int(math.ceil(math.log2(2 * N)))
    lags = []
    for i in range(E.shape[1]):
        e = E[:, i] - E[:, i].mean()
        f = np.fft.rfft(e, nfft)
        acf = np.fft.irfft(f * np.conj(f), nfft)[:N]
        acf = acf / acf[0] if acf[0] > 0 else acf
        below = np.flatnonzero(np.abs(acf) < threshold)
        lags.append(int(below[0]) if below.size else N // 8)
    return int(min(max(1, 2 * max(lags)), N // 4))


def newey_west(G: np.ndarray, L: int) -> np.ndarray:
    """Bartlett-weighted long-run covariance of score rows.

    ``sum_l (1 - |l|/(L+1)) sum_t g_t g_(t-l)'``, computed exactly as ``(1/(L+1)) sum_k W_k W_k'``
    with ``W_k`` the zero-padded moving sums of ``L + 1`` rows (O(N P^2)).

    Parameters
    ----------
    G : ndarray, shape (N, P)
        Score rows.
    L : int
        Lag [samples], >= 0.

    Returns
    -------
    ndarray, shape (P, P)
    """
    N, P = G.shape
    C = np.zeros((N + 2 * L + 1, P))
    C[L + 1:N + L + 1] = G
    C = np.cumsum(C, axis=0)
    W = C[L + 1:] - C[:-L - 1]   # window sums of L+1 consecutive padded rows
    return (W.T @ W) / (L + 1)


def _covariance(model: OEModel, prob: _Problem, theta, R, P, E, nw_lag) -> None:
    n, m = model.order, len(model.outputs)
    N = prob.u.shape[0]
    w2 = prob.w ** 2
    # derivative of the regressors w.r.t. theta (central differences of the exact simulation)
    dR = []
    for j in range(n):
        h = 1e-5
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        dR.append((prob.regs(tp) - prob.regs(tm)) / (2 * h))
    pr = R.shape[1]      # n r numerator + n S initial-condition coefficients per output
    Pn = n + pr * m      # [theta, (coeffs_i, ic_i) for each output]
    r = 1 + len(model.extra_inputs)
    Hm_ = np.zeros((Pn, Pn))
    G = np.zeros((N, Pn))
    for i in range(m):
        Ji = np.empty((N, n + pr))
        for j in range(n):
            Ji[:, j] = dR[j] @ P[:, i]
        Ji[:, n:] = R
        idx = list(range(n)) + list(range(n + pr * i, n + pr * (i + 1)))
        Hm_[np.ix_(idx, idx)] += w2[i] * (Ji.T @ Ji)
        G[:, idx] += w2[i] * Ji * E[:, i:i + 1]
    L = choose_nw_lag(E) if nw_lag is None else int(nw_lag)
    S = newey_west(G, L)
    d = 1.0 / np.sqrt(np.maximum(np.diag(Hm_), 1e-300))
    Hs = Hm_ * d[:, None] * d[None, :]
    Hinv = np.linalg.pinv(Hs, rcond=1e-13) * d[:, None] * d[None, :]
    cov_phi = Hinv @ S @ Hinv
    # map phi -> monomial (a_1..a_n, b_i) by central differences (smooth polynomial map)
    def mono(phi: np.ndarray) -> np.ndarray:
        secs = theta_to_sections(phi[:n], n)
        parts = [denominator(secs)[1:]]
        for j in range(r):   # curvature's numerators, then each further input's (param_names' order)
            co = np.array([phi[n + pr * i + j * n: n + pr * i + (j + 1) * n] for i in range(m)])
            parts.append(numerators_from_coeffs(secs, co).ravel())
        return np.concatenate(parts)

    phi0 = np.concatenate([theta] + [P[:, i] for i in range(m)])
    Q = n + n * m * r
    T = np.zeros((Q, Pn))
    for j in range(Pn):
        h = 1e-6 * max(1.0, abs(phi0[j]))
        ep = phi0.copy()
        em = phi0.copy()
        ep[j] += h
        em[j] -= h
        T[:, j] = (mono(ep) - mono(em)) / (2 * h)
    model.cov = T @ cov_phi @ T.T
    model.cov_naive = T @ Hinv @ T.T
    model.info["nw_lag"] = L
