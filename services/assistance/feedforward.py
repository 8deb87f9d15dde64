"""Trajectory generator: the identified feedforward model run on (previewed) curvature.

Paper section 3.1, REFERENCE sections 3-4. The identified continuous-time model
``curvature -> [Gamma_d, beta, r, psi_L, y_L, delta_d, delta_d_dot]`` (shared denominator,
:class:`services.identification.oe.OEModel`) is discretised with an exact first-order hold
at the generator's sample time and run sample by sample. It yields

* ``gamma_ref`` [N m]: the driver-like torque; ``gamma_a_ref = alpha_ant * gamma_ref`` is the
  feedforward assistance torque;
* ``x_ref`` (6,): ``[beta, r, psi_L, y_L, delta_d, delta_d_dot]`` in rad, rad/s, rad, m, rad, rad/s
  (order of :data:`services.vehicle.model.STATES`).

API (for the assistance laws and the assistance service)
-------------------------------------------------------
``gen = TrajectoryGenerator(model, dt, alpha_ant=0.5, consistent=False, l_s=5.0, start="steady")``

``gen.step(curvature) -> Reference``
    one sample: pass the curvature at the current sample (at the vehicle, or the previewed
    curvature if the caller wants a preview); returns the reference at that sample and keeps
    the state.
``gen.run(curvature_seq) -> ReferenceSeq``
    the same as calling ``step`` on every element (both run one lfilter recursion with its
    state carried, so they agree to rounding, ~1e-15 relative), vectorised; it continues from,
    and advances, the generator's state. ``ReferenceSeq.parts()`` names the arrays as the
    simulator's ``AffineLaw.parts`` expects (``feedforward_torque``, ``ref_<state>``).
``gen.current()``
    the 7 references at the last sample (``ALL_OUTPUTS`` order), or None before the first.
``gen.reset(curvature=None)``
    back to the initial state (rest, or the steady state of ``curvature`` if ``start="steady"``).
``gen.swap_model(new_model, blend_time=0.5)``
    bumpless transfer: the new model's state is chosen to reproduce the current reference as
    well as it can, and the remaining mismatch (value, slope and second derivative of every
    reference) is blended out with ``(d0 + c1 t + c2 t^2) exp(-t/T)``, ``T = blend_time`` [s].
``consistent=True``
    ``delta_d_dot_ref`` is the exact derivative of ``delta_d_ref`` (``C_delta (A x + B rho)``),
    ``psi_L_ref = -beta_ref`` and ``y_L_ref = -l_s beta_ref`` (so ``y_CG_ref = 0``);
    the model then needs only ``driver_torque, slip_angle, yaw_rate, steering_angle``.

``default_model(speed, vehicle, driver, order, ...) -> OEModel``
    identified at start-up from the virtual driver alone on a built-in track (cached on disk).

``previewed_curvature(track, s, speed, preview_time)`` is a helper for a previewed input.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from scipy.signal import lfilter

from ..identification.oe import OEModel, block_matrices
from ..lti import c2d_foh

#: Names of the reference states, in the order of ``x_ref``.
STATE_NAMES = ("slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle", "steering_rate")
TORQUE = "driver_torque"
ALL_OUTPUTS = (TORQUE,) + STATE_NAMES
#: Outputs the consistent mode needs (the others are derived).
CONSISTENT_OUTPUTS = (TORQUE, "slip_angle", "yaw_rate", "steering_angle")

_I_BETA, _I_PSI, _I_Y, _I_DELTA, _I_DDOT = 1, 3, 4, 5, 6   # indices in ALL_OUTPUTS


@dataclass(frozen=True)
class Reference:
    """One sample of the reference: ``gamma_ref``, ``gamma_a_ref`` [N m], ``x_ref`` (6,)."""

    gamma_ref: float
    gamma_a_ref: float
    x_ref: np.ndarray


@dataclass(frozen=True)
class ReferenceSeq:
    """A run of references: ``gamma_ref``, ``gamma_a_ref`` (N,) [N m], ``x_ref`` (N, 6)."""

    gamma_ref: np.ndarray
    gamma_a_ref: np.ndarray
    x_ref: np.ndarray

    def parts(self) -> dict[str, np.ndarray]:
        """Named (N,) arrays: ``feedforward_torque`` (= gamma_a_ref), ``ref_driver_torque`` and
        ``ref_<state>`` for each state (the convention of :class:`services.laws.AffineLaw`)."""
        out = {"feedforward_torque": self.gamma_a_ref, "ref_driver_torque": self.gamma_ref}
        for j, name in enumerate(STATE_NAMES):
            out[f"ref_{name}"] = self.x_ref[:, j]
        return out


class _Discrete:
    """Exact FOH discretisation of an :class:`OEModel` at ``dt`` in its block realisation."""

    def __init__(self, model: OEModel, dt: float, consistent: bool):
        self.model = model
        need = CONSISTENT_OUTPUTS if consistent else ALL_OUTPUTS
        missing = [o for o in need if o not in model.outputs]
        if missing:
            raise InputError(f"feedforward model lacks output(s) {', '.join(missing)} "
                             f"(has {', '.join(model.outputs)}); "
                             + ("" if consistent else "use consistent=True to derive heading_error, lateral_offset, steering_rate"))
        self.A, self.B = block_matrices(model.sections)
        n = self.A.shape[0]
        C = np.zeros((len(ALL_OUTPUTS), n))
        for j, o in enumerate(ALL_OUTPUTS):
            if o in model.outputs:
                C[j] = model.coeffs[model.index(o)]
        self.C = C
        self.n = n
        self.blocks = []   # (slice, Phi, G0, G1)
        self.Phi = np.zeros((n, n))
        self.G0 = np.zeros(n)
        self.G1 = np.zeros(n)
        i = 0
        for s in model.sections:
            b = len(s)
            sl = slice(i, i + b)
            Phi, G0, G1 = c2d_foh(self.A[sl, sl], self.B[sl][:, None], dt)
            G0, G1 = G0[:, 0], G1[:, 0]
            self.blocks.append((sl, Phi, G0, G1))
            self.Phi[sl, sl] = Phi
            self.G0[sl] = G0
            self.G1[sl] = G1
            i += b

    def steady(self, rho: float) -> np.ndarray:
        return -np.linalg.solve(self.A, self.B) * rho

    # The recursion x[k+1] = Phi x[k] + G0 u[k] + G1 u[k+1] is run per block in the form
    # xi = x - G1 u, xi[k+1] = Phi xi[k] + Gin u[k], through lfilter on the block's characteristic
    # polynomial with its filter state carried between calls: a long call and sample-by-sample
    # calls do the same arithmetic, so run() and step() agree to rounding of the output products.
    def seg_start(self, x0: np.ndarray, u0: float):
        """Start a segment at state ``x0`` with curvature ``u0``: returns (x, filter states)."""
        states = []
        X = np.empty(self.n)
        for sl, Phi, G0, G1 in self.blocks:
            b = Phi.shape[0]
            den = _den(Phi)
            xi0 = x0[sl] - G1 * u0
            w, zi = lfilter([1.0], den, xi0[:, None], axis=1, zi=np.zeros((b, den.size - 1)))
            w1 = np.zeros((b, 1))
            X[sl] = _combine(Phi, w, w1)[:, 0] + G1 * u0
            states.append((zi, w[:, -1].copy()))
        return X, states

    def advance(self, states, u_prev: float, u: np.ndarray):
        """States (N, n) at the samples of ``u`` (N,), continuing from ``states``; new states."""
        N = u.size
        X = np.empty((N, self.n))
        prev = np.concatenate([[u_prev], u[:-1]])
        new = []
        for (sl, Phi, G0, G1), (zi, wlast) in zip(self.blocks, states):
            den = _den(Phi)
            Gin = Phi @ G1 + G0
            ut = Gin[:, None] * prev[None, :]
            w, zf = lfilter([1.0], den, ut, axis=1, zi=zi)
            w1 = np.concatenate([wlast[:, None], w[:, :-1]], axis=1)
            X[:, sl] = (_combine(Phi, w, w1) + G1[:, None] * u[None, :]).T
            new.append((zf, w[:, -1].copy()))
        return X, new


def _den(Phi: np.ndarray) -> np.ndarray:
    if Phi.shape[0] == 1:
        return np.array([1.0, -Phi[0, 0]])
    return np.array([1.0, -(Phi[0, 0] + Phi[1, 1]), Phi[0, 0] * Phi[1, 1] - Phi[0, 1] * Phi[1, 0]])


def _combine(Phi: np.ndarray, w: np.ndarray, w1: np.ndarray) -> np.ndarray:
    """Block states from the filtered channels ``w`` (b, N) and their one-sample delays ``w1``."""
    if Phi.shape[0] == 1:
        return w.copy()
    out = np.empty_like(w)
    out[0] = w[0] - Phi[1, 1] * w1[0] + Phi[0, 1] * w1[1]
    out[1] = Phi[1, 0] * w1[0] + w[1] - Phi[0, 0] * w1[1]
    return out


class TrajectoryGenerator:
    """Reference generator (see the module docstring for the API).

    Parameters
    ----------
    model : identified model with outputs among :data:`ALL_OUTPUTS`.
    dt : generator sample time [s] (> 0).
    alpha_ant : anticipation sharing level applied to the torque, ``gamma_a_ref = alpha_ant gamma_ref``.
    consistent : derive ``delta_d_dot``, ``psi_L``, ``y_L`` references (REFERENCE section 4).
    l_s : look-ahead distance [m] for ``y_L_ref = -l_s beta_ref`` in the consistent mode.
    start : ``"steady"`` (first sample starts at the steady state of its curvature) or ``"rest"``.
    """

    def __init__(self, model: OEModel, dt: float, alpha_ant: float = 0.5, consistent: bool = False,
                 l_s: float = 5.0, start: str = "steady"):
        try:
            dt = float(dt)
            alpha_ant = float(alpha_ant)
            l_s = float(l_s)
        except (TypeError, ValueError):
            raise InputError(f"dt, alpha_ant and l_s must be numbers, got {dt!r}, {alpha_ant!r}, {l_s!r}") from None
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"dt must be finite and > 0, got {dt!r}")
        if not math.isfinite(alpha_ant):
            raise InputError(f"alpha_ant must be finite, got {alpha_ant!r}")
        if start not in ("steady", "rest"):
            raise InputError(f"start must be 'steady' or 'rest', got {start!r}")
        self.dt = dt
        self.alpha_ant = alpha_ant
        self.consistent = bool(consistent)
        self.l_s = l_s
        self.start = start
        self._d = _Discrete(model, dt, self.consistent)
        self.reset()

    @property
    def model(self) -> OEModel:
        return self._d.model

    def reset(self, curvature: float | None = None) -> None:
        """Forget the state; the next sample starts from rest or the steady state."""
        self._x = None          # state at the last sample
        self._u = None          # curvature at the last sample
        self._fs = None         # per-block filter states of the recursion
        self._udot = 0.0
        self._blend = None      # (d0, c1, c2, T, k) bumpless blend in progress
        if curvature is not None:
            self._u = float(curvature)
            self._x, self._fs = self._d.seg_start(self._initial(self._u), self._u)

    def _initial(self, rho: float) -> np.ndarray:
        return self._d.steady(rho) if self.start == "steady" else np.zeros(self._d.n)

    # -- outputs ---------------------------------------------------------------------------
    def _outputs(self, X: np.ndarray, u: np.ndarray, kb: np.ndarray | None) -> np.ndarray:
        """(N, 7) outputs in ALL_OUTPUTS order from states (N, n) and curvature (N,)."""
        d = self._d
        Y = X @ d.C.T
        dot = None
        if self.consistent:
            dot = (X @ d.A.T + np.outer(u, d.B)) @ d.C[_I_DELTA]
        if self._blend is not None and kb is not None:
            d0, c1, c2, T, _ = self._blend
            t = kb * self.dt
            Y = Y + _blend_value(d0, c1, c2, T, t)
            if self.consistent:
                dot = dot + _blend_rate(d0, c1, c2, T, t)[:, _I_DELTA]
        if self.consistent:
            Y[:, _I_DDOT] = dot
            Y[:, _I_PSI] = -Y[:, _I_BETA]
            Y[:, _I_Y] = -self.l_s * Y[:, _I_BETA]
        return Y

    def _pack(self, Y: np.ndarray) -> ReferenceSeq:
        g = Y[:, 0].copy()
        return ReferenceSeq(gamma_ref=g, gamma_a_ref=self.alpha_ant * g, x_ref=Y[:, 1:].copy())

    # -- stepping --------------------------------------------------------------------------
    def step(self, curvature: float) -> Reference:
        """Reference at the current sample, given the curvature [1/m] at this sample."""
        rho = float(curvature)
        if not math.isfinite(rho):
            raise InputError(f"curvature must be finite, got {curvature!r}")
        d = self._d
        if self._x is None:
            x, self._fs = d.seg_start(self._initial(rho), rho)
            self._udot = 0.0
        else:
            X, self._fs = d.advance(self._fs, self._u, np.array([rho]))
            x = X[0]
            self._udot = (rho - self._u) / self.dt
        self._x, self._u = x, rho
        kb = None
        if self._blend is not None:
            self._blend = self._blend[:4] + (self._blend[4] + 1,)
            kb = np.array([float(self._blend[4])])
        Y = self._outputs(x[None, :], np.array([rho]), kb)[0]
        return Reference(gamma_ref=float(Y[0]), gamma_a_ref=float(self.alpha_ant * Y[0]), x_ref=Y[1:].copy())

    def run(self, curvature_seq) -> ReferenceSeq:
        """References for a curvature sequence (N,) [1/m]; same as ``step`` on each sample."""
        u = np.asarray(curvature_seq, float).ravel()
        if u.size == 0:
            return ReferenceSeq(np.zeros(0), np.zeros(0), np.zeros((0, 6)))
        bad = np.flatnonzero(~np.isfinite(u))
        if bad.size:
            raise InputError(f"curvature[{int(bad[0])}] must be finite, got {float(u[bad[0]])!r}")
        d = self._d
        if self._x is None:
            x0, fs = d.seg_start(self._initial(float(u[0])), float(u[0]))
            if u.size > 1:
                Xr, fs = d.advance(fs, float(u[0]), u[1:])
                X = np.vstack([x0[None, :], Xr])
            else:
                X = x0[None, :]
        else:
            X, fs = d.advance(self._fs, self._u, u)
        self._fs = fs
        kb = None
        if self._blend is not None:
            k0 = self._blend[4]
            kb = (k0 + 1 + np.arange(u.size)).astype(float)
            self._blend = self._blend[:4] + (k0 + u.size,)
        Y = self._outputs(X, u, kb)
        prev = u[-2] if u.size > 1 else (self._u if self._x is not None else u[-1])
        self._udot = (float(u[-1]) - float(prev)) / self.dt
        self._x, self._u = X[-1].copy(), float(u[-1])
        return self._pack(Y)

    def current(self) -> np.ndarray | None:
        """Outputs (7,) at the last sample in :data:`ALL_OUTPUTS` order, or None before the first."""
        if self._x is None:
            return None
        kb = None if self._blend is None else np.array([float(self._blend[4])])
        return self._outputs(self._x[None, :], np.array([self._u]), kb)[0]

    # -- bumpless model swap ---------------------------------------------------------------
    def swap_model(self, model: OEModel, blend_time: float = 0.5) -> None:
        """Replace the model while running without a jump in the reference."""
        if not (isinstance(blend_time, (int, float)) and blend_time > 0 and math.isfinite(blend_time)):
            raise InputError(f"blend_time must be a number > 0 [s], got {blend_time!r}")
        new = _Discrete(model, self.dt, self.consistent)
        y_old = self.current()
        if y_old is None:
            self._d = new
            return
        dot_old, acc_old = self._dot_now(), self._acc_now()
        u = self._u
        # weights: the new model's residual scales (else the old outputs' magnitudes)
        scale = np.array([model.sigma.get(o, 0.0) if o in model.outputs else 0.0 for o in ALL_OUTPUTS])
        scale = np.where(scale > 0, scale, np.maximum(np.abs(y_old), 1e-6))
        rows = [0, 1, 2, _I_DELTA] if self.consistent else list(range(len(ALL_OUTPUTS)))
        Wc = new.C[rows] / scale[rows, None]
        x_new, *_ = np.linalg.lstsq(Wc, y_old[rows] / scale[rows], rcond=None)
        old_d, old_blend = self._d, self._blend
        self._d, self._blend = new, None
        self._x, self._fs = new.seg_start(x_new, u)
        y_new = self.current()
        dot_new, acc_new = self._dot_now(), self._acc_now()
        d0 = y_old - y_new
        d1 = dot_old - dot_new          # match the slope and curvature of every reference too
        d2 = acc_old - acc_new
        if self.consistent:
            d0[[_I_PSI, _I_Y, _I_DDOT]] = 0.0
            d1[[_I_PSI, _I_Y, _I_DDOT]] = 0.0
            d2[[_I_PSI, _I_Y, _I_DDOT]] = 0.0
        T = float(blend_time)
        c1 = d1 + d0 / T
        c2 = 0.5 * (d2 + 2.0 * c1 / T - d0 / T ** 2)
        self._blend = (d0, c1, c2, T, 0)
        del old_d, old_blend, u

    def _dot_now(self) -> np.ndarray:
        """Time derivatives (7,) of the raw model outputs at the last sample (incl. blend)."""
        d = self._d
        dot = d.C @ (d.A @ self._x + d.B * self._u)
        if self._blend is not None:
            d0, c1, c2, T, k = self._blend
            dot = dot + _blend_rate(d0, c1, c2, T, np.array([k * self.dt]))[0]
        return dot

    def _acc_now(self) -> np.ndarray:
        """Second derivatives (7,) of the raw outputs at the last sample (curvature rate from the
        last two samples; incl. blend)."""
        d = self._d
        xdot = d.A @ self._x + d.B * self._u
        acc = d.C @ (d.A @ xdot + d.B * getattr(self, "_udot", 0.0))
        if self._blend is not None:
            d0, c1, c2, T, k = self._blend
            acc = acc + _blend_acc(d0, c1, c2, T, k * self.dt)
        return acc


def _blend_value(d0, c1, c2, T, t):
    """(N, 7) offsets ``(d0 + c1 t + c2 t^2) exp(-t/T)``."""
    e = np.exp(-t / T)[:, None]
    t = t[:, None]
    return (d0 + c1 * t + c2 * t * t) * e


def _blend_rate(d0, c1, c2, T, t):
    e = np.exp(-t / T)[:, None]
    t = t[:, None]
    return ((c1 - d0 / T) + (2 * c2 - c1 / T) * t - (c2 / T) * t * t) * e


def _blend_acc(d0, c1, c2, T, t: float):
    e = math.exp(-t / T)
    a0, a1, a2 = (c1 - d0 / T), (2 * c2 - c1 / T), -(c2 / T)
    return ((a1 + 2 * a2 * t) - (a0 + a1 * t + a2 * t * t) / T) * e

def previewed_curvature(track, s: np.ndarray, speed: float, preview_time: float = 0.0) -> np.ndarray:
    """Curvature [1/m] at ``speed * preview_time`` [m] ahead of the path distances ``s`` (N,)."""
    return np.asarray(track.curvature_at(np.asarray(s, float) + float(speed) * float(preview_time)), float)


# -------------------------------------------------------------------------------------------
# default model identified from the virtual driver
# -------------------------------------------------------------------------------------------

_DEFAULT_VERSION = 1   # bump when the identification changes, to invalidate caches


def _cache_dir(cache_dir: str | Path | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("ECOPILOT_CACHE")
    if env:
        return Path(env) / "feedforward"
    home = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ecopilot" / "feedforward"
    try:
        home.mkdir(parents=True, exist_ok=True)
        if os.access(home, os.W_OK):
            return home
    except OSError:
        pass
    return Path(tempfile.gettempdir()) / "ecopilot-feedforward"


def default_model(speed: float = 18.0, vehicle=None, driver=None, order: int = 2, track: str = "circuit",
                  dt: float = 0.01, remnant_rms: float = 0.0, seed: int = 0, split: float = 0.7,
                  laps: int = 1, cache: bool = True, cache_dir: str | Path | None = None) -> OEModel:
    """Feedforward model identified from the virtual driver alone (no assistance) on a track.

    The driver-vehicle-road loop (``services.simulation``, Pade delay) drives ``track`` at
    ``speed`` [m/s] for ``laps`` laps at ``dt`` [s]; the 7 outputs of :data:`ALL_OUTPUTS` are
    identified with :func:`services.identification.oe.identify` at ``order`` (1..6), first
    ``split`` for identification, the rest for the FIT. The result is cached as a model file
    under ``~/.cache/ecopilot/feedforward`` (or ``$ECOPILOT_CACHE``, or the temp dir), keyed by a
    SHA-256 of every input (parameters, track curvature, settings, code version).

    Returns
    -------
    OEModel (``provenance["source"]`` says how it was made; ``info["cache"]`` hit or miss).
    """
    from ..driver.params import NOMINAL
    from ..identification.modelfile import ModelFileError, load_model, save_model
    from ..identification.oe import identify
    from ..road.tracks import get_track
    from ..simulation import Scenario, simulate
    from ..vehicle.params import LS2N

    vehicle = LS2N if vehicle is None else vehicle
    driver = NOMINAL if driver is None else driver
    tr = get_track(track)
    laps = int(laps)
    if laps < 1:
        raise InputError(f"laps must be >= 1, got {laps!r}")
    key_doc = {
        "v": _DEFAULT_VERSION, "speed": float(speed), "vehicle": dataclasses.asdict(vehicle),
        "driver": dataclasses.asdict(driver), "order": int(order), "dt": float(dt),
        "remnant_rms": float(remnant_rms), "seed": int(seed), "split": float(split), "laps": laps,
        "track": tr.name, "track_sha": hashlib.sha256(np.ascontiguousarray(tr.curvature, float).tobytes()
                                                      + np.ascontiguousarray(tr.s, float).tobytes()).hexdigest(),
    }
    key = hashlib.sha256(json.dumps(key_doc, sort_keys=True, default=str).encode()).hexdigest()
    path = _cache_dir(cache_dir) / f"ff-{key[:24]}.json"
    if cache and path.exists():
        try:
            m = load_model(path)
            m.info["cache"] = f"hit {path}"
            return m
        except ModelFileError:
            pass
    duration = laps * tr.length / float(speed)
    sc = Scenario(track=tr, speed=float(speed), dt=float(dt), duration=duration, vehicle=vehicle, driver=driver,
                  remnant_rms=float(remnant_rms), seed=int(seed))
    sig = simulate(sc).signals
    t = sig["t"]
    m = identify(sig["curvature"], {o: sig[o] for o in ALL_OUTPUTS}, float(dt), order=order, split=split,
                 provenance={"source": f"simulation:{tr.name} driver-alone at {float(speed)} m/s",
                             "sha256": key, "t_start": float(t[0]), "t_end": float(t[-1]),
                             "settings": key_doc | {"vehicle": None, "driver": None}})
    if cache:
        try:
            save_model(m, path)
            m.info["cache"] = f"miss, saved {path}"
        except OSError as exc:
            m.info["cache"] = f"miss, not saved ({exc})"
    return m
