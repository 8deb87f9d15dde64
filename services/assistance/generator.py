"""The trajectory generator: ``rho -> [Gamma_ref, x_ref]``, one implementation for every caller.

Paper section 3.1, REFERENCE sections 3-4. A :class:`LinearGenerator` is the continuous-time
model ``x_g' = A x_g + B rho``, ``y = C x_g + D rho`` with the 7 outputs :data:`OUTPUTS`
(``Gamma_ref`` [N m], then ``x_ref`` in the order of :data:`services.vehicle.model.STATES`).
It is built from

* an identified output-error model (:func:`from_oe`, :class:`services.identification.oe.OEModel`;
  :func:`default_model` identifies one from the virtual driver alone),
* the exact driver-alone DVR model (:func:`exact_generator`, the perfect-identification limit),
* the steady-state (Rajamani-style) map (:func:`steady_state_generator`, order 0),

optionally with geometrically consistent references (:func:`consistent_references`).

The same object is the design plant's generator block (:mod:`.design_model`), the simulator's
(vectorised :meth:`LinearGenerator.run`, via :meth:`.controller.SharedController.affine`) and the
assistance service's (:class:`GeneratorStepper`, stepwise). Both paths discretise with the exact
first-order hold (:func:`services.lti.c2d_foh`) and run the same modal recursion
(:func:`services.lti.first_order` over a sequence, the same arithmetic one sample at a time), so
they agree to rounding. :meth:`GeneratorStepper.swap_model` / :meth:`GeneratorStepper.blend_from`
replace the model while running without a bump: the value, slope and second derivative of every
output are matched and the mismatch decays as ``(d0 + c1 t + c2 t^2) exp(-t/T)``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..lti import c2d_foh, first_order
from ..vehicle.model import STATES

#: Outputs of every trajectory generator, in order: the driver torque, then the states.
OUTPUTS = ("driver_torque",) + STATES
#: Outputs :func:`consistent_references` derives (a model may lack them then).
DERIVED = ("heading_error", "lateral_offset", "steering_rate")
_BLEND_END = 40.0   # a blend is dropped after this many time constants (exp(-40) ~ 4e-18)


@dataclass(frozen=True)
class LinearGenerator:
    """A trajectory generator ``x_g' = A x_g + B rho``, ``[Gamma_ref, x_ref] = C x_g + D rho``.

    Parameters
    ----------
    A : (n, n) [1/s]; B : (n,); C : (7, n); D : (7,)
        Outputs in :data:`OUTPUTS` order (``Gamma_ref`` [N m], then ``x_ref`` in SI units) per
        unit of curvature [1/m]. ``n = 0`` is a static map ``y = D rho``.
    name : where it comes from; meta : provenance (kind, speed, fit...).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    name: str = "generator"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        n = A.shape[0]
        mats = {"A": A, "B": np.asarray(self.B, dtype=float).reshape(n),
                "C": np.asarray(self.C, dtype=float).reshape(7, n), "D": np.asarray(self.D, dtype=float).reshape(7)}
        for nm, M in mats.items():
            if not np.all(np.isfinite(M)):
                raise InputError(f"generator {self.name}: matrix {nm} has non-finite entries")
            object.__setattr__(self, nm, M)

    @property
    def order(self) -> int:
        return self.A.shape[0]

    def is_stable(self) -> bool:
        return self.order == 0 or bool(np.max(np.linalg.eigvals(self.A).real) < 0)

    def ss(self) -> "control.StateSpace":
        import control          # lazy: the assistance's step needs no python-control (3 s of imports)

        return control.ss(self.A, self.B[:, None], self.C, self.D[:, None], inputs=["curvature"],
                          outputs=list(OUTPUTS), name=self.name)

    def dc_gain(self) -> np.ndarray:
        """Static gains (7,) from curvature [1/m] to the outputs."""
        if self.order == 0:
            return self.D.copy()
        return self.D - self.C @ np.linalg.solve(self.A, self.B)

    def run(self, rho, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Run from rest on a sampled curvature ``rho`` (N,) [1/m] at ``dt`` [s] (first-order hold).

        Returns ``Gamma_ref`` (N,) [N m] and ``x_ref`` (N, 6); equal to :meth:`stepper` ``.step``
        on every sample to rounding.
        """
        return self.stepper(dt).run(rho)

    def stepper(self, dt: float) -> "GeneratorStepper":
        return GeneratorStepper(self, dt)


class GeneratorStepper:
    """A :class:`LinearGenerator` run at sample time ``dt`` [s], keeping its state.

    ``step(rho)`` takes the curvature at the current sample and returns ``(Gamma_ref, x_ref (6,))``
    at that sample; ``run(rho_seq)`` does the same over a sequence (vectorised) and continues from,
    and advances, the same state. The first sample after :meth:`reset` is at rest (state 0).

    The FOH recursion ``x[k+1] = Phi x[k] + G0 rho[k] + G1 rho[k+1]`` runs in the modal
    coordinates of ``Phi`` (one :func:`services.lti.first_order` per mode over a sequence); a
    ``Phi`` whose eigenvectors are ill-conditioned (cond >= 1e8) runs as a plain loop instead.
    """

    def __init__(self, gen: LinearGenerator, dt: float) -> None:
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"generator dt must be finite and > 0 [s], got {dt!r}")
        self.gen, self.dt = gen, dt
        n = gen.order
        self._modal = False
        self._V = np.eye(n)
        if n:
            Phi, G0, G1 = c2d_foh(gen.A, gen.B[:, None], dt)
            w, V = np.linalg.eig(Phi)
            if np.linalg.cond(V) < 1e8:
                Vi = np.linalg.inv(V)
                self._modal, self._V = True, V
                self._p, self._h0, self._h1, self._Cm = w, Vi @ G0[:, 0], Vi @ G1[:, 0], gen.C @ V
            else:
                self._p, self._h0, self._h1, self._Cm = Phi, G0[:, 0], G1[:, 0], gen.C
        else:
            self._p, self._h0, self._h1, self._Cm = np.zeros((0, 0)), np.zeros(0), np.zeros(0), gen.C
        self.reset()

    def reset(self) -> None:
        """Back to rest: the next sample is the first (state 0)."""
        self._z = np.zeros(self.gen.order, complex if self._modal else float)
        self._prev: float | None = None      # curvature of the last sample
        self._udot = 0.0                     # its rate from the last two samples [1/(m s)]
        self._blend = None                   # (d0, c1, c2, T) of a bumpless swap in progress
        self._kb = 0                         # samples since the swap

    # -- the recursion -----------------------------------------------------------------------
    def _advance(self, z, uprev: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (N, n) after each of ``u`` (N,), from ``z`` at the sample of ``uprev[0]``."""
        p, h0, h1 = self._p, self._h0, self._h1
        drive = uprev[:, None] * h0 + u[:, None] * h1
        if self._modal:
            Z = np.empty(drive.shape, complex)
            for i in range(p.size):
                Z[:, i] = first_order(p[i], drive[:, i], z[i])
            return Z
        Z = np.empty(drive.shape)
        for k in range(u.size):
            z = p @ z + drive[k]
            Z[k] = z
        return Z

    def _blend_offsets(self, count: int) -> np.ndarray | float:
        """Blend offsets (count, 7) of the next ``count`` samples (0.0 without a blend); advances them."""
        if self._blend is None:
            return 0.0
        d0, c1, c2, T = self._blend
        t = (self._kb + 1 + np.arange(count, dtype=float))[:, None] * self.dt
        self._kb += count
        if self._kb * self.dt > _BLEND_END * T:
            self._blend = None
        return (d0 + c1 * t + c2 * t * t) * np.exp(-t / T)

    def run(self, rho) -> tuple[np.ndarray, np.ndarray]:
        """``Gamma_ref`` (N,) [N m] and ``x_ref`` (N, 6) over curvature samples ``rho`` (N,) [1/m]."""
        u = np.asarray(rho, dtype=float).ravel()
        if u.size == 0:
            return np.zeros(0), np.zeros((0, 6))
        bad = np.flatnonzero(~np.isfinite(u))
        if bad.size:
            raise InputError(f"curvature[{int(bad[0])}] must be finite, got {float(u[bad[0]])!r}")
        first = self._prev is None
        if self.gen.order:
            if first:
                Z = self._z[None, :].copy()
                if u.size > 1:
                    Z = np.vstack([Z, self._advance(self._z, u[:-1], u[1:])])
            else:
                Z = self._advance(self._z, np.concatenate([[self._prev], u[:-1]]), u)
            self._z = Z[-1].copy()
            Y = (Z @ self._Cm.T).real + u[:, None] * self.gen.D
        else:
            Y = u[:, None] * self.gen.D
        prev = u[-2] if u.size > 1 else (u[-1] if first else self._prev)
        self._udot = (float(u[-1]) - float(prev)) / self.dt
        self._prev = float(u[-1])
        Y = Y + self._blend_offsets(u.size)
        return Y[:, 0], Y[:, 1:]

    def step(self, rho: float) -> tuple[float, np.ndarray]:
        """``(Gamma_ref [N m], x_ref (6,))`` at the current sample of curvature ``rho`` [1/m]."""
        rho = float(rho)
        if self._prev is None:
            self._udot = 0.0
        else:
            self._z = self._p * self._z + (self._h0 * self._prev + self._h1 * rho) if self._modal else \
                self._p @ self._z + (self._h0 * self._prev + self._h1 * rho)
            self._udot = (rho - self._prev) / self.dt
        self._prev = rho
        y = (self._Cm @ self._z).real + self.gen.D * rho
        if self._blend is not None:
            y = y + self._blend_offsets(1)[0]
        return float(y[0]), y[1:].copy()

    # -- bumpless swap -----------------------------------------------------------------------
    def derivatives(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Outputs (7,) at the last sample and their first and second time derivatives (7,)
        (the curvature rate from the last two samples, its own rate taken as 0; blend included)."""
        if self._prev is None:
            raise InputError("generator: no sample yet")
        g, u, ud = self.gen, self._prev, self._udot
        x = (self._V @ self._z).real if self._modal else self._z.real
        xd = g.A @ x + g.B * u
        y = g.C @ x + g.D * u
        yd = g.C @ xd + g.D * ud
        ydd = g.C @ (g.A @ xd + g.B * ud)
        if self._blend is not None:
            d0, c1, c2, T = self._blend
            t = self._kb * self.dt
            e = math.exp(-t / T)
            a0, a1, a2 = c1 - d0 / T, 2 * c2 - c1 / T, -c2 / T      # rate = (a0 + a1 t + a2 t^2) e
            y = y + (d0 + c1 * t + c2 * t * t) * e
            yd = yd + (a0 + a1 * t + a2 * t * t) * e
            ydd = ydd + ((a1 + 2 * a2 * t) - (a0 + a1 * t + a2 * t * t) / T) * e
        return y, yd, ydd

    def blend_from(self, old: "GeneratorStepper", blend_time: float) -> None:
        """Continue ``old``'s outputs bumplessly: at the current sample this stepper's outputs,
        slopes and second derivatives become ``old``'s, the difference decaying as
        ``(d0 + c1 t + c2 t^2) exp(-t/T)``, ``T = blend_time`` [s] (> 0).

        This stepper keeps its own state (e.g. warm-started on the same curvature); one that has no
        sample yet starts at rest at ``old``'s last curvature.
        """
        if not (isinstance(blend_time, (int, float)) and math.isfinite(blend_time) and blend_time > 0):
            raise InputError(f"blend_time must be a number > 0 [s], got {blend_time!r}")
        if old._prev is None:
            return
        if self._prev is None:
            self._prev, self._udot = old._prev, old._udot
        self._blend = None
        y_old, d_old, a_old = old.derivatives()
        y_new, d_new, a_new = self.derivatives()
        T = float(blend_time)
        d0, d1, d2 = y_old - y_new, d_old - d_new, a_old - a_new
        c1 = d1 + d0 / T
        c2 = 0.5 * (d2 + 2.0 * c1 / T - d0 / T ** 2)
        self._blend, self._kb = (d0, c1, c2, T), 0

    def swap_model(self, gen: LinearGenerator, blend_time: float = 0.5) -> None:
        """Replace the generator while running without a bump: the new state reproduces the
        current outputs as well as it can (least squares weighted by their magnitudes), then
        :meth:`blend_from` the old one removes the rest."""
        new = GeneratorStepper(gen, self.dt)
        if self._prev is not None:
            y_old = self.derivatives()[0]
            if gen.order:
                w = 1.0 / np.maximum(np.abs(y_old), 1e-6)
                x, *_ = np.linalg.lstsq(gen.C * w[:, None], (y_old - gen.D * self._prev) * w, rcond=None)
                new._z = np.linalg.solve(new._V, x).astype(new._z.dtype) if new._modal else x
            new._prev = self._prev
            new._udot = self._udot
            new.blend_from(self, blend_time)
        elif not (isinstance(blend_time, (int, float)) and math.isfinite(blend_time) and blend_time > 0):
            raise InputError(f"blend_time must be a number > 0 [s], got {blend_time!r}")
        self.__dict__.update(new.__dict__)


# ------------------------------------------------------------------------------- constructors

def exact_generator(vp=None, dp=None, speed: float = 18.0) -> LinearGenerator:
    """The driver-alone Pade DVR model as generator (perfect identification limit).

    ``vp`` :class:`~services.vehicle.params.VehicleParams` (default LS2N), ``dp``
    :class:`~services.driver.params.DriverParams` (default NOMINAL), ``speed`` [m/s].
    """
    from ..driver.model import dvr_design_matrices
    from ..driver.params import NOMINAL
    from ..vehicle.params import LS2N

    dp = NOMINAL if dp is None else dp
    m, B, D = dvr_design_matrices(LS2N if vp is None else vp, dp, speed)
    outs = list(m.outputs)
    rows = [outs.index(nm) for nm in OUTPUTS]
    return LinearGenerator(A=np.asarray(m.A, float), B=B[:, 1], C=np.asarray(m.C, float)[rows], D=D[rows, 1],
                           name=f"exact_dvr_{'integral' if dp.integral else 'nominal'}",
                           meta={"kind": "exact", "speed": float(speed), "driver_K_i": dp.K_i})


def steady_state_generator(vp=None, speed: float = 18.0) -> LinearGenerator:
    """Classical steady-state (Rajamani-style) references: a static map of the curvature.

    For a steady turn ``r = v rho`` of the bicycle model, ``beta`` and ``delta_d`` solve
    ``beta' = r' = 0``; the column torque holding ``delta_d`` equals the self-aligning torque
    ``Gamma_s``; ``psi_L = -beta``, ``y_L = -l_s beta`` (``y_CG = 0``), ``delta_d_dot = 0``.
    Order 0: ``Gamma_ref = D[0] rho``, ``x_ref = D[1:] rho``. ``speed`` [m/s].
    """
    from ..vehicle.model import vehicle_road_matrices
    from ..vehicle.params import LS2N

    vp = LS2N if vp is None else vp
    m = vehicle_road_matrices(vp, speed)
    A, v = m.A, float(speed)
    M = np.array([[A[0, 0], A[0, 4]], [A[1, 0], A[1, 4]]])     # unknowns beta, delta_d for rho = 1, r = v
    beta, delta = np.linalg.solve(M, -np.array([A[0, 1] * v, A[1, 1] * v]))
    x = np.array([beta, v, -beta, -vp.l_s * beta, delta, 0.0])
    return LinearGenerator(A=np.zeros((0, 0)), B=np.zeros(0), C=np.zeros((7, 0)),
                           D=np.concatenate([[float(m.C_gs @ x)], x]),
                           name="steady_state", meta={"kind": "steady_state", "speed": v})


def consistent_references(gen: LinearGenerator, l_s: float) -> LinearGenerator:
    """Make the references geometrically consistent (REFERENCE section 4).

    ``psi_L_ref = -beta_ref``, ``y_L_ref = -l_s beta_ref`` (``l_s`` [m]; so ``y_CG_ref = 0``) and
    ``delta_d_dot_ref`` the exact derivative of ``delta_d_ref`` (its feedthrough from the
    curvature is kept in ``D``; the design plant uses the strictly proper part).
    """
    ib, ip, iy, idd, idr = (OUTPUTS.index(o) for o in ("slip_angle",) + DERIVED[:2] + ("steering_angle",
                                                                                         "steering_rate"))
    C, D = gen.C.copy(), gen.D.copy()
    C[ip], D[ip] = -gen.C[ib], -gen.D[ib]
    C[iy], D[iy] = -l_s * gen.C[ib], -l_s * gen.D[ib]
    C[idr], D[idr] = gen.C[idd] @ gen.A, gen.C[idd] @ gen.B
    return LinearGenerator(A=gen.A, B=gen.B, C=C, D=D, name=gen.name + "+consistent",
                           meta={**gen.meta, "consistent": True})


def from_oe(model, consistent: bool = False, source: str = "model") -> LinearGenerator:
    """An identified :class:`~services.identification.oe.OEModel` as a generator.

    Outputs are matched by name; a model without the :data:`DERIVED` outputs needs
    ``consistent`` (they are then derived by :func:`consistent_references`, which the caller applies).
    ``source`` names the model in errors and in the generator's name.
    """
    A, B, Cm, Dm = model.matrices()
    names = list(model.outputs)
    C, D = np.zeros((7, A.shape[0])), np.zeros(7)
    for i, nm in enumerate(OUTPUTS):
        if nm in names:
            C[i], D[i] = Cm[names.index(nm)], Dm[names.index(nm)]
        elif not (consistent and nm in DERIVED):
            raise InputError(f"model {source}: output {nm!r} missing (has {names}); "
                             "use consistent references or a model with all 7 outputs")
    fit = getattr(model, "fit", {}) or {}
    return LinearGenerator(A=A, B=B, C=C, D=D, name=f"identified:{source}",
                           meta={"kind": "model", "source": source, "order": int(A.shape[0]),
                                 "fit": {k: float(v) for k, v in fit.items()}})


# ------------------------------------------------------------- default identified model

_DEFAULT_VERSION = 1   # bump when the identification changes, to invalidate caches


def _cache_dir(cache_dir: str | Path | None, kind: str = "feedforward") -> Path:
    """``cache_dir``, else ``$ECOPILOT_CACHE/<kind>``, else ``~/.cache/ecopilot/<kind>`` when
    writable, else ``<tmp>/ecopilot-<kind>``."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("ECOPILOT_CACHE")
    if env:
        return Path(env) / kind
    home = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ecopilot" / kind
    try:
        home.mkdir(parents=True, exist_ok=True)
        if os.access(home, os.W_OK):
            return home
    except OSError:
        pass
    return Path(tempfile.gettempdir()) / f"ecopilot-{kind}"


def default_model(speed: float = 18.0, vehicle=None, driver=None, order: int = 2, track: str = "circuit",
                  dt: float = 0.01, remnant_rms: float = 0.0, seed: int = 0, split: float = 0.7,
                  laps: int = 1, cache: bool = True, cache_dir: str | Path | None = None):
    """Feedforward model identified from the virtual driver alone (no assistance) on a track.

    The driver-vehicle-road loop (``services.simulation``, Pade delay) drives ``track`` at
    ``speed`` [m/s] for ``laps`` laps at ``dt`` [s]; the 7 outputs of :data:`OUTPUTS` are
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
    sc = Scenario(track=tr, speed=float(speed), dt=float(dt), duration=laps * tr.length / float(speed),
                  vehicle=vehicle, driver=driver, remnant_rms=float(remnant_rms), seed=int(seed))
    sig = simulate(sc).signals
    t = sig["t"]
    m = identify(sig["curvature"], {o: sig[o] for o in OUTPUTS}, float(dt), order=order, split=split,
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


__all__ = ["OUTPUTS", "DERIVED", "LinearGenerator", "GeneratorStepper", "exact_generator", "steady_state_generator",
           "consistent_references", "from_oe", "default_model"]
