"""The design plant of the driver-model-based feedback (paper section 4, REFERENCE section 4).

Blocks, all continuous time:

* the Pade driver-vehicle-road model (:func:`services.driver.model.dvr_design_ss`), 9 states
  for the nominal driver, 10 for the integral ("adaptive") one;
* the trajectory generator, a linear model ``rho -> [Gamma_ref, x_ref]`` (7 outputs in the
  order :data:`.generator.OUTPUTS`), see :class:`.generator.LinearGenerator`; by default the exact
  driver-alone DVR model ("perfect identification limit");
* optionally preview: the exogenous curvature is the one ``preview`` seconds ahead; the
  feedforward generator reads it directly, the references ``x_ref`` come from a copy of the
  generator reading it delayed to ``ref_preview`` s ahead, and the vehicle reads it delayed by
  ``preview`` (Pade delays, order :data:`PREVIEW_PADE_ORDER`);
* optionally a low-pass curvature shaping filter (``rho_filter_hz``), so that the H2 criterion
  weighs the road as a low-frequency signal rather than white noise.

Interconnection (``u`` is the feedback torque, ``Gamma_a = alpha_ant Gamma_ref + u``)::

    w = [rho, F_w]          exogenous (curvature [1/m], side wind [N] times ``wind_scale``)
    z = Q_z [psi_L, y_CG, a, Gamma_a - alpha_comp Gamma_d, Gamma_d, Gamma_a]
    y = x_vr - x_ref        measured (6)
    u = K y

``a`` is the lateral acceleration ``v (beta' + r)`` [m/s^2]; its direct feedthrough from the
wind is left out of ``z`` so that ``T_zw`` is strictly proper (its H2 norm finite).
``Q_z`` is diagonal ``(c1..c5, 1)`` with ``c_da`` at row 5, column 6.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..driver.model import dvr_design_ss
from ..driver.params import NOMINAL, DriverParams
from ..errors import InputError
from ..tomlio import read_toml
from ..vehicle.params import LS2N, VehicleParams, check_speed
from .generator import LinearGenerator, exact_generator

#: Names of the performance outputs before weighting.
Z_NAMES = ("heading_error", "lateral_offset_cg", "lateral_acceleration", "sharing_error",
           "driver_torque", "assist_torque")
PREVIEW_PADE_ORDER = 3


class WeightsError(InputError):
    """Bad design weights (negative, non-finite, unknown key)."""


@dataclass(frozen=True)
class Weights:
    """Weights of the H2 criterion (paper eq. 4) and design-model options.

    Attributes
    ----------
    c1, c2, c3, c4, c5 : float, >= 0
        Weights on psi_L [1/rad], y_CG [1/m], a [s^2/m], Gamma_a - alpha_comp Gamma_d and
        Gamma_d [1/(N m)].
    c_da : float
        Coupling of Gamma_a into the Gamma_d row (negative rewards torques of the same sign).
    wind_scale : float, >= 0
        Intensity of the wind channel [N per unit of w]; the curvature channel has 1 [1/m].
    rho_filter_hz : float, >= 0
        Corner of a first-order low-pass shaping the curvature channel [Hz]; 0 = white curvature.
    c_int : float, >= 0
        Weight on the integrator state ``xi = int (y_L - y_L_ref) dt`` [1/(m s)]. ``c_int > 0``
        augments the plant with ``xi`` (measured by the controller, so ``K`` has a 7th entry,
        the integral gain ``k_I``) and adds ``c_int xi`` as a 7th row of ``z``; 0 = no integral
        action (the paper's 1x6 gain).
    """

    c1: float = 200.0
    c2: float = 20.0
    c3: float = 3.0
    c4: float = 10.0
    c5: float = 1.0
    c_da: float = -10.0
    wind_scale: float = 1.0
    rho_filter_hz: float = 0.0
    c_int: float = 0.0

    _SIGNED = ("c_da",)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise WeightsError(f"weight {f.name} must be a number, got {value!r}") from None
            if not math.isfinite(v):
                raise WeightsError(f"weight {f.name} must be finite, got {value!r}")
            if f.name not in self._SIGNED and v < 0:
                raise WeightsError(f"weight {f.name} must be >= 0, got {value!r}")
            object.__setattr__(self, f.name, v)

    def Qz(self) -> np.ndarray:
        """The (6, 6) weighting matrix of eq. 4."""
        Q = np.diag([self.c1, self.c2, self.c3, self.c4, self.c5, 1.0])
        Q[4, 5] = self.c_da
        return Q

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "weights") -> "Weights":
        known = {f.name for f in fields(cls)}
        for k in data:
            if k not in known:
                raise WeightsError(f"{source}: unknown weight {k!r}; known: {', '.join(sorted(known))}")
        return cls(**{k: data[k] for k in data})

    @classmethod
    def from_toml(cls, path: str | Path) -> "Weights":
        """Load from a TOML file: keys at top level or in a ``[weights]`` table."""
        p = Path(path)
        data = read_toml(p, "weights file", WeightsError)
        if "weights" in data:
            if not isinstance(data["weights"], dict):
                raise WeightsError(f"weights file {p}: [weights] must be a table")
            data = data["weights"]
        try:
            return cls.from_mapping(data, f"weights file {p}")
        except WeightsError as exc:
            msg = str(exc)
            raise WeightsError(msg if msg.startswith("weights file") else f"weights file {p}: {msg}") from None


PAPER_WEIGHTS = Weights()


@dataclass(frozen=True)
class DesignPlant:
    """Generalised plant for static output feedback ``u = K y``.

    ``x' = A x + B1 w + B2 u``, ``z = C1 x + D12 u``, ``y = C2 x`` (no feedthrough from ``w``).
    ``A_io, B_io, C_io`` is the loop seen from the assistance torque input (DVR only, and the
    integrator with integral action): ``S_input = 1 + K C_io (sI - A_io - B_io K C_io)^-1 B_io``.
    With integral action (``n_int = 1``) the last state is ``xi``, ``y`` and ``z`` have 7 rows.
    """

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    D12: np.ndarray
    C2: np.ndarray
    A_io: np.ndarray
    B_io: np.ndarray
    C_io: np.ndarray
    n_dvr: int
    states: tuple[str, ...]
    speed: float
    alpha_ant: float
    alpha_comp: float
    weights: Weights
    generator: LinearGenerator
    preview: float
    driver: DriverParams
    vehicle: VehicleParams
    ref_preview: float = 0.0
    n_int: int = 0

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def ny(self) -> int:
        """Measurements (the entries of K): 6, or 7 with the integrator."""
        return self.C2.shape[0]

    @property
    def nz(self) -> int:
        """Performance outputs: 6, or 7 with the integrator's weight."""
        return self.C1.shape[0]

    def base(self) -> tuple[np.ndarray, ...]:
        """``(A, B1, B2, C1, D12, C2)`` without the integrator (the plant itself without integral action)."""
        if not self.n_int:
            return self.A, self.B1, self.B2, self.C1, self.D12, self.C2
        k = self.n - self.n_int
        return (self.A[:k, :k], self.B1[:k], self.B2[:k], self.C1[:-1, :k], self.D12[:-1], self.C2[:-1, :k])

    def closed_loop(self, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A_cl, B_cl, C_cl)`` of ``T_zw`` under ``u = K y``."""
        K = np.asarray(K, dtype=float).reshape(1, -1)
        return self.A + self.B2 @ K @ self.C2, self.B1, self.C1 + self.D12 @ K @ self.C2

    def ss(self) -> "control.StateSpace":
        """The plant as a python-control system, inputs ``[rho, F_w, u]``, outputs ``[z (nz), y (ny)]``."""
        import control

        B = np.hstack([self.B1, self.B2])
        C = np.vstack([self.C1, self.C2])
        D = np.zeros((self.nz + self.ny, 3))
        D[:self.nz, 2:] = self.D12
        return control.ss(self.A, B, C, D, inputs=["rho", "F_w", "u"],
                          outputs=[f"z{i+1}" for i in range(self.nz)] + [f"y{i+1}" for i in range(self.ny)],
                          name="design_plant")


def _pade_ss(T: float, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    import control

    num, den = control.pade(T, order)
    sys = control.ss(control.tf(num, den))
    return np.asarray(sys.A), np.asarray(sys.B)[:, 0], np.asarray(sys.C)[0], float(np.asarray(sys.D)[0, 0])


class _Builder:
    """Assemble ``x' = A x + B1 w`` block by block; a *signal* is a pair ``(row over x, row over w)``."""

    def __init__(self, nw: int) -> None:
        self.nw = nw
        self.blocks: list[tuple[str, np.ndarray, np.ndarray, tuple]] = []  # name, A, B, driving signal
        self.n = 0

    def add(self, name: str, A: np.ndarray, B: np.ndarray, drive) -> int:
        """Add a block ``xb' = A xb + B drive`` (B (nb, k) for k driving signals); returns its offset."""
        off = self.n
        self.blocks.append((name, np.atleast_2d(A), np.atleast_2d(B.reshape(A.shape[0], -1)), drive))
        self.n += A.shape[0]
        return off

    def assemble(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        A = np.zeros((n, n))
        B1 = np.zeros((n, self.nw))
        off = 0
        for _, Ab, Bb, drive in self.blocks:
            nb = Ab.shape[0]
            A[off:off + nb, off:off + nb] += Ab
            for k, (sx, sw) in enumerate(drive):
                sxp = np.zeros(n)
                sxp[:sx.size] = sx
                A[off:off + nb, :] += np.outer(Bb[:, k], sxp)
                B1[off:off + nb, :] += np.outer(Bb[:, k], sw)
            off += nb
        return A, B1


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n)
    out[:x.size] = x
    return out


def design_plant(
    vp: VehicleParams = LS2N,
    dp: DriverParams = NOMINAL,
    speed: float = 18.0,
    generator: LinearGenerator | None = None,
    weights: Weights = PAPER_WEIGHTS,
    alpha_ant: float = 0.5,
    alpha_comp: float = 0.5,
    preview: float = 0.0,
    ref_preview: float | None = None,
) -> DesignPlant:
    """Assemble the design plant (see module doc).

    Parameters
    ----------
    vp, dp : vehicle and driver parameters (the driver of the DVR model).
    speed : [m/s].
    generator : trajectory generator; ``None`` uses :func:`exact_generator` of ``dp``.
    weights : :class:`Weights`.
    alpha_ant, alpha_comp : sharing levels in [0, 1].
    preview : [s] >= 0, how far ahead the feedforward generator reads the curvature.
    ref_preview : [s] in [0, preview], how far ahead the references ``x_ref`` are read
        (``None``: same as ``preview``, one generator); when different, a second copy of the
        generator produces ``x_ref``.

    Raises
    ------
    InputError
        if a level is out of range or the open-loop design model (K = 0) is unstable.
    """
    v = check_speed(speed)
    for nm, val in (("alpha_ant", alpha_ant), ("alpha_comp", alpha_comp)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and 0.0 <= val <= 1.0):
            raise InputError(f"{nm} must be in [0, 1], got {val!r}")
    if not (math.isfinite(preview) and 0.0 <= preview <= 3.0):
        raise InputError(f"preview must be in [0, 3] s, got {preview!r}")
    t_ref = preview if ref_preview is None else float(ref_preview)
    if not (math.isfinite(t_ref) and 0.0 <= t_ref <= preview + 1e-12):
        raise InputError(f"ref_preview must be in [0, preview = {preview}] s, got {ref_preview!r}")
    dvr_poles = np.linalg.eigvals(np.asarray(dvr_design_ss(vp, dp, v).A))
    if np.max(dvr_poles.real) >= 0:
        raise InputError(f"design model unstable: the driver-vehicle-road model alone (K = 0) has poles "
                         f"{np.round(dvr_poles[dvr_poles.real >= 0], 4).tolist()} in the right half-plane; "
                         "check the driver parameters (for instance K_i)")
    gen = generator if generator is not None else exact_generator(vp, dp, v)
    if not gen.is_stable():
        raise InputError(f"generator {gen.name}: unstable (poles {np.round(np.linalg.eigvals(gen.A), 4).tolist()})")
    dvr = dvr_design_ss(vp, dp, v)
    Ad, Bd, Cd, Dd = (np.asarray(M) for M in (dvr.A, dvr.B, dvr.C, dvr.D))
    outs = list(dvr.output_labels)
    nd, ng = Ad.shape[0], gen.order
    o = {nm: outs.index(nm) for nm in ("heading_error", "lateral_offset_cg", "lateral_acceleration", "driver_torque")}
    b_a, b_rho, b_w = Bd[:, 0], Bd[:, 1], Bd[:, 2]
    bld = _Builder(2)
    # block 0: the DVR (its couplings to the other blocks are added after assembly)
    i_d = bld.add("dvr", Ad, np.zeros((nd, 1)), [(np.zeros(0), np.zeros(2))])
    wrho = np.array([1.0, 0.0])
    src = (np.zeros(0), wrho)  # the curvature read ``preview`` ahead
    if weights.rho_filter_hz > 0:
        wc = 2 * math.pi * weights.rho_filter_hz
        i_f = bld.add("rho_filter", np.array([[-wc]]), np.array([wc]), [src])
        src = (np.eye(i_f + 1)[i_f], np.zeros(2))

    def delayed(sig, T: float, name: str):
        if T <= 1e-12:
            return sig
        Ap, Bp, Cp, Dp = _pade_ss(T, PREVIEW_PADE_ORDER)
        off = bld.add(name, Ap, Bp, [sig])
        sx = _pad(sig[0], off + Ap.shape[0]) * Dp
        sx[off:off + Ap.shape[0]] += Cp
        return (sx, sig[1] * Dp)

    i_gf = bld.add("gen", gen.A, gen.B, [src]) if ng else bld.n
    ref_sig = delayed(src, preview - t_ref, "ref_delay")
    if ref_sig is src:
        i_gr = i_gf
    else:
        i_gr = bld.add("gen_ref", gen.A, gen.B, [ref_sig]) if ng else bld.n
    veh_sig = delayed(ref_sig, t_ref, "veh_delay")
    A, B1 = bld.assemble()
    n = bld.n
    veh_x, veh_w = _pad(veh_sig[0], n), veh_sig[1]
    gam_ref_x = np.zeros(n)
    gam_ref_x[i_gf:i_gf + ng] = gen.C[0]
    A[i_d:i_d + nd, :] += alpha_ant * np.outer(b_a, gam_ref_x)
    A[i_d:i_d + nd, :] += np.outer(b_rho, veh_x)
    B1[i_d:i_d + nd, :] += np.outer(b_rho, veh_w)
    B1[i_d:i_d + nd, 1] += b_w * weights.wind_scale
    B2 = np.zeros((n, 1))
    B2[i_d:i_d + nd, 0] = b_a

    def dvr_row(name: str) -> np.ndarray:
        r = np.zeros(n)
        r[i_d:i_d + nd] = Cd[o[name]]
        return r

    psi, ycg, acc, gd = (dvr_row(nm) for nm in ("heading_error", "lateral_offset_cg", "lateral_acceleration", "driver_torque"))
    d_acc_a = float(Dd[o["lateral_acceleration"], 0])
    d_acc_rho = float(Dd[o["lateral_acceleration"], 1])
    acc = acc + d_acc_a * alpha_ant * gam_ref_x + d_acc_rho * veh_x
    ga_x = alpha_ant * gam_ref_x
    Zx = np.vstack([psi, ycg, acc, ga_x - alpha_comp * gd, gd, ga_x])
    Zu = np.array([[0.0], [0.0], [d_acc_a], [1.0], [0.0], [1.0]])
    Q = weights.Qz()
    C1 = Q @ Zx
    D12 = Q @ Zu
    C2 = np.zeros((6, n))
    C2[:, i_d:i_d + 6] = np.eye(6)
    C2[:, i_gr:i_gr + ng] = -gen.C[1:]
    states: list[str] = []
    for name, Ab, _, _ in bld.blocks:
        if name == "dvr":
            states += [f"dvr.{s}" for s in dvr.state_labels]
        else:
            states += [f"{name}.x{i}" for i in range(Ab.shape[0])]
    A_io = Ad.copy()
    B_io = b_a[:, None].copy()
    C_io = np.zeros((6, nd))
    C_io[:, :6] = np.eye(6)
    ev = np.linalg.eigvals(A)
    if np.max(ev.real) >= 0:
        raise InputError(f"design model unstable without feedback (spectral abscissa {np.max(ev.real):.4g}); "
                         "check the driver parameters and the generator")
    n_int = 0
    if weights.c_int > 0:
        dc = float(integral_dc_gain(Ad, b_a))
        if abs(dc) < 1e-6:
            raise InputError(
                f"weights.c_int = {weights.c_int:g}: integral action on y_L cannot be designed with this driver: "
                f"its steady y_L per N m of assistance torque is {dc:.2g} m (the driver's own integral action, "
                f"K_i = {dp.K_i:g}, removes any steady offset), so the integrator's pole at 0 is uncontrollable; "
                "use c_int = 0")
        A, B1, B2, C1, D12, C2, A_io, B_io, C_io = augment_integrator(A, B1, B2, C1, D12, C2, A_io, B_io, C_io,
                                                                      weights.c_int)
        states.append("int.xi")
        n_int = 1
    return DesignPlant(A=A, B1=B1, B2=B2, C1=C1, D12=D12, C2=C2, A_io=A_io, B_io=B_io, C_io=C_io,
                       n_dvr=nd, states=tuple(states), speed=v, alpha_ant=float(alpha_ant),
                       alpha_comp=float(alpha_comp), weights=weights, generator=gen,
                       preview=float(preview), driver=dp, vehicle=vp, ref_preview=float(t_ref), n_int=n_int)


#: index of ``y_L - y_L_ref`` in the measurements ``y = x_vr - x_ref``
Y_L_ROW = 3


def integral_dc_gain(A_dvr: np.ndarray, b_a: np.ndarray) -> float:
    """Steady ``y_L`` [m] per N m of constant assistance torque of the driver-alone loop
    ``(A_dvr, b_a)`` (``-e_yL A^-1 b``): the gain the integrator of the integral action acts
    through at DC (0 with a driver that has integral action itself: the pole at 0 is then
    uncontrollable). Nominal driver at 18 m/s: 0.40 m per N m (REFERENCE section 4)."""
    return float(-np.linalg.solve(A_dvr, b_a)[Y_L_ROW])


def augment_integrator(A, B1, B2, C1, D12, C2, A_io, B_io, C_io, c_int: float):
    """Append the integrator ``xi' = y_L - y_L_ref`` (the measurement row :data:`Y_L_ROW` of ``C2``)
    to a plant and its input loop: ``xi`` becomes a 7th measurement and ``c_int xi`` a 7th
    performance output. Shapes: ``A`` (n, n) -> (n+1, n+1), ``C2`` (6, n) -> (7, n+1), ``C1``
    (6, n) -> (7, n+1); ``A_io`` (m, m) -> (m+1, m+1), ``C_io`` (6, m) -> (7, m+1).

    Returns
    -------
    The nine augmented matrices, in the order given.
    """
    n = A.shape[0]
    A2 = np.zeros((n + 1, n + 1))
    A2[:n, :n] = A
    A2[n, :n] = C2[Y_L_ROW]
    B1a = np.vstack([B1, np.zeros((1, B1.shape[1]))])
    B2a = np.vstack([B2, np.zeros((1, B2.shape[1]))])
    e = np.zeros(n + 1)
    e[n] = 1.0
    C1a = np.vstack([np.hstack([C1, np.zeros((C1.shape[0], 1))]), c_int * e])
    D12a = np.vstack([D12, np.zeros((1, D12.shape[1]))])
    C2a = np.vstack([np.hstack([C2, np.zeros((C2.shape[0], 1))]), e])
    m = A_io.shape[0]
    Aio = np.zeros((m + 1, m + 1))
    Aio[:m, :m] = A_io
    Aio[m, :m] = C_io[Y_L_ROW]
    Bio = np.vstack([B_io, np.zeros((1, B_io.shape[1]))])
    f = np.zeros(m + 1)
    f[m] = 1.0
    Cio = np.vstack([np.hstack([C_io, np.zeros((C_io.shape[0], 1))]), f])
    return A2, B1a, B2a, C1a, D12a, C2a, Aio, Bio, Cio


def s_input_ss(plant: DesignPlant, K: np.ndarray) -> "control.StateSpace":
    """Input sensitivity ``S_input`` at the assistance torque for ``u = K y`` (SISO)."""
    import control

    K = np.asarray(K, dtype=float).reshape(1, plant.ny)
    A = plant.A_io + plant.B_io @ K @ plant.C_io
    return control.ss(A, plant.B_io, K @ plant.C_io, np.ones((1, 1)), name="S_input")


__all__ = ["Weights", "WeightsError", "PAPER_WEIGHTS", "DesignPlant", "design_plant", "s_input_ss", "Z_NAMES",
           "augment_integrator", "integral_dc_gain", "Y_L_ROW"]
