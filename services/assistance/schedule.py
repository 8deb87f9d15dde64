"""Gain schedules over speed and sharing level, in one JSON file, interpolated at run time.

A schedule is a grid of designs: speeds ``v_i`` (default 10..30 m/s) times sharing levels
``a_j`` (``alpha_ant = alpha_comp = a_j``), every node a verified synthesis from the same base
:class:`DesignSpec` (neighbouring nodes seed each other, so the gains vary smoothly). At run
time :meth:`Schedule.gains` interpolates ``K`` bilinearly (clamped to the grid, or refused
outside it with ``extrapolate=False``); :meth:`Schedule.check` re-verifies an interpolated gain
on the design plant of that point (stability and input modulus margin).

File: ``{"kind": "ecopilot.assistance.schedule", "version": 1, "speeds": [...], "levels": [...],
"K": [[[6 numbers] per level] per speed], "h2_norm": ..., "input_modulus_margin": ..., "spec": {...},
"driver": {...}}``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..driver.params import NOMINAL, DriverParams
from ..errors import InputError
from ..jsonio import load_versioned
from ..vehicle.params import LS2N, VehicleParams
from .design import DesignSpec, build_generator, plant_previews
from .design_model import design_plant

SCHEDULE_KIND = "ecopilot.assistance.schedule"
SCHEDULE_VERSION = 1
DEFAULT_SPEEDS = (10.0, 15.0, 20.0, 25.0, 30.0)
DEFAULT_LEVELS = (0.25, 0.5, 0.75)


@dataclass(frozen=True)
class Schedule:
    """Gains ``K[i, j]`` (6,) at ``speeds[i]`` [m/s] and ``levels[j]``; see module doc."""

    speeds: np.ndarray
    levels: np.ndarray
    K: np.ndarray            # (ns, nl, 6)
    h2_norm: np.ndarray      # (ns, nl)
    margin: np.ndarray       # (ns, nl)
    spec: DesignSpec
    driver: DriverParams = NOMINAL
    wall_s: float = 0.0

    def _locate(self, grid: np.ndarray, x: float, name: str, extrapolate: bool) -> tuple[int, float]:
        if not math.isfinite(x):
            raise InputError(f"schedule: {name} must be finite, got {x!r}")
        if x < grid[0] - 1e-12 or x > grid[-1] + 1e-12:
            if not extrapolate:
                raise InputError(f"schedule: {name} {x:g} outside the scheduled range [{grid[0]:g}, {grid[-1]:g}]")
            x = min(max(x, grid[0]), grid[-1])
        if grid.size == 1:
            return 0, 0.0
        i = int(np.clip(np.searchsorted(grid, x) - 1, 0, grid.size - 2))
        t = (x - grid[i]) / (grid[i + 1] - grid[i])
        return i, float(min(max(t, 0.0), 1.0))

    def gains(self, speed: float, level: float, extrapolate: bool = True) -> np.ndarray:
        """Bilinear interpolation of ``K`` at ``speed`` [m/s] and sharing ``level``."""
        i, u = self._locate(self.speeds, float(speed), "speed", extrapolate)
        j, w = self._locate(self.levels, float(level), "level", extrapolate)
        i1 = min(i + 1, self.speeds.size - 1)
        j1 = min(j + 1, self.levels.size - 1)
        K = ((1 - u) * (1 - w) * self.K[i, j] + u * (1 - w) * self.K[i1, j]
             + (1 - u) * w * self.K[i, j1] + u * w * self.K[i1, j1])
        return K

    def spec_at(self, speed: float, level: float) -> DesignSpec:
        return self.spec.replace(speed=float(speed), alpha_ant=float(level), alpha_comp=float(level))

    def check(self, speed: float, level: float, vp: VehicleParams = LS2N) -> dict:
        """Verify the interpolated gain on the design plant at ``(speed, level)``."""
        from .synthesis import verify

        spec = self.spec_at(speed, level)
        gen = build_generator(spec, vp, self.driver)
        plant = design_plant(vp, self.driver, spec.speed, gen, spec.weights, spec.alpha_ant, spec.alpha_comp,
                             *plant_previews(spec))
        ver = verify(plant, self.gains(speed, level))
        return {"stable": ver.stable, "input_modulus_margin": ver.input_modulus_margin, "h2_norm": ver.h2_norm}

    def as_dict(self) -> dict:
        return {
            "kind": SCHEDULE_KIND, "version": SCHEDULE_VERSION,
            "speeds": self.speeds.tolist(), "levels": self.levels.tolist(),
            "K": self.K.tolist(), "h2_norm": self.h2_norm.tolist(),
            "input_modulus_margin": self.margin.tolist(),
            "spec": self.spec.as_dict(), "driver": dataclasses.asdict(self.driver), "wall_s": self.wall_s,
        }

    def save(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(self.as_dict(), indent=1) + "\n")


def build_schedule(spec: DesignSpec = DesignSpec(), speeds=DEFAULT_SPEEDS, levels=DEFAULT_LEVELS,
                   vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL, starts: int | None = None) -> Schedule:
    """Design every grid node (see module doc); raises if a node cannot meet the margin."""
    from .synthesis import synthesize

    sp = np.asarray(sorted(float(v) for v in speeds))
    lv = np.asarray(sorted(float(a) for a in levels))
    if sp.size == 0 or lv.size == 0:
        raise InputError("schedule: speeds and levels must not be empty")
    if np.any(np.diff(sp) <= 0) or np.any(np.diff(lv) <= 0):
        raise InputError("schedule: speeds and levels must be distinct")
    if np.any(lv < 0) or np.any(lv > 1):
        raise InputError(f"schedule: levels must be in [0, 1], got {lv.tolist()}")
    t0 = time.perf_counter()
    K = np.zeros((sp.size, lv.size, 7 if spec.weights.c_int > 0 else 6))
    H = np.zeros((sp.size, lv.size))
    M = np.zeros((sp.size, lv.size))
    n_st = spec.starts if starts is None else starts
    for i, v in enumerate(sp):
        for j, a in enumerate(lv):
            s = spec.replace(speed=float(v), alpha_ant=float(a), alpha_comp=float(a))
            gen = build_generator(s, vp, dp)
            plant = design_plant(vp, dp, s.speed, gen, s.weights, s.alpha_ant, s.alpha_comp,
                                 *plant_previews(s))
            seeds = [K[i, j - 1]] if j > 0 else ([K[i - 1, j]] if i > 0 else [])
            r = synthesize(plant, mm_min=s.mm_min, starts=n_st, seed=s.seed, bounds=False, extra_starts=seeds,
                           zeta_min=s.zeta_min)
            K[i, j], H[i, j], M[i, j] = r.K, r.h2_norm, r.input_modulus_margin
    return Schedule(speeds=sp, levels=lv, K=K, h2_norm=H, margin=M, spec=spec, driver=dp,
                    wall_s=time.perf_counter() - t0)


def load_schedule(path: str | Path) -> Schedule:
    """Read a schedule file (kind, version and shapes checked)."""
    p = Path(path)
    d = load_versioned(p, SCHEDULE_KIND, SCHEDULE_VERSION, "schedule file")
    try:
        sp = np.asarray(d["speeds"], float)
        lv = np.asarray(d["levels"], float)
        K = np.asarray(d["K"], float)
        H = np.asarray(d.get("h2_norm", np.zeros(K.shape[:2])), float)
        M = np.asarray(d.get("input_modulus_margin", np.zeros(K.shape[:2])), float)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"schedule file {p}: bad field ({exc})") from None
    spec = DesignSpec.from_mapping(d.get("spec", {}), f"schedule file {p}")
    ny = 7 if spec.weights.c_int > 0 else 6
    if K.shape != (sp.size, lv.size, ny) or not np.all(np.isfinite(K)):
        raise InputError(f"schedule file {p}: K must have shape ({sp.size}, {lv.size}, {ny}), got {K.shape}")
    dp = DriverParams.from_mapping(d["driver"]) if "driver" in d else NOMINAL
    return Schedule(speeds=sp, levels=lv, K=K, h2_norm=H, margin=M, spec=spec, driver=dp,
                    wall_s=float(d.get("wall_s", 0.0)))


__all__ = ["Schedule", "build_schedule", "load_schedule", "SCHEDULE_KIND", "SCHEDULE_VERSION"]


# ----------------------------------------------------------------------------- tuned schedules

TUNED_KIND = "ecopilot.assistance.tuned_schedule"
TUNED_VERSION = 1
#: the shipped schedules of the ``tuned`` law, written by ``ecopilot tune`` (docs/results/tuning)
SHIPPED = Path(__file__).resolve().parent / "schedules"


@dataclass(frozen=True)
class TunedSchedule:
    """A gain schedule over speed from ``ecopilot tune``: one tuned design per speed node.

    Every node ``i`` holds its own :class:`DesignSpec` (weights, damping floor, preview, sharing
    level ``alpha_ant = alpha_comp``) and the verified gain ``K[i]`` (6,). Between nodes the
    gain, the sharing level and the previews are interpolated linearly in speed (clamped outside
    ``[speeds[0], speeds[-1]]``); the generator is the exact DVR model rebuilt at the run speed.

    File: ``{"kind": "ecopilot.assistance.tuned_schedule", "version": 1, "driver": {...},
    "nodes": [{"speed": v, "K": [6], "spec": {...}, "input_modulus_margin": m,
    "min_damping_ratio": z}, ...], "source": {...}}``.
    """

    speeds: np.ndarray         # (n,) [m/s], increasing
    K: np.ndarray              # (n, 6), or (n, 7) with integral action (k_I last; 0 at a node without)
    specs: tuple               # n DesignSpec
    driver: DriverParams = NOMINAL
    source: dict = dataclasses.field(default_factory=dict)

    def _weights(self, speed: float) -> tuple[int, int, float]:
        v = float(speed)
        if not math.isfinite(v) or v <= 0:
            raise InputError(f"tuned schedule: speed must be finite and > 0, got {speed!r}")
        sp = self.speeds
        if sp.size == 1 or v <= sp[0]:
            return 0, 0, 0.0
        if v >= sp[-1]:
            return sp.size - 1, sp.size - 1, 0.0
        i = int(np.searchsorted(sp, v) - 1)
        return i, i + 1, float((v - sp[i]) / (sp[i + 1] - sp[i]))

    def gains(self, speed: float) -> np.ndarray:
        """``K`` (6,) or (7,) interpolated linearly at ``speed`` [m/s] (with integral action, the
        integral gain last; the plant of :meth:`check` then carries the integrator)."""
        i, j, t = self._weights(speed)
        K = (1 - t) * self.K[i] + t * self.K[j]
        if K.size == 7 and K[6] == 0.0:
            K = K[:6]      # no integral action at this speed
        return K

    def spec_at(self, speed: float) -> DesignSpec:
        """The run-time spec at ``speed``: the nearer node's spec with speed, level and previews interpolated."""
        i, j, t = self._weights(speed)
        a, b = self.specs[i], self.specs[j]
        base = a if t <= 0.5 else b
        lin = lambda x, y: (1 - t) * float(x) + t * float(y)  # noqa: E731
        if self.K.shape[1] == 7 and self.gains(speed).size == 7 and base.weights.c_int <= 0:
            # the plant that verifies an interpolated integral gain carries the integrator
            other = b if base is a else a
            base = base.replace(weights=dataclasses.replace(base.weights, c_int=other.weights.c_int))
        rp_a = a.preview if a.ref_preview is None else a.ref_preview
        rp_b = b.preview if b.ref_preview is None else b.ref_preview
        return base.replace(speed=float(speed), alpha_ant=lin(a.alpha_ant, b.alpha_ant),
                            alpha_comp=lin(a.alpha_comp, b.alpha_comp), preview=lin(a.preview, b.preview),
                            ref_preview=lin(rp_a, rp_b))

    def check(self, speed: float, vp: VehicleParams = LS2N) -> dict:
        """Re-verify the interpolated gain on the design plant at ``speed``: stability, ``Mm_i``,
        smallest closed-loop damping ratio of the K-dependent poles."""
        from .synthesis import min_damping, verify

        spec = self.spec_at(speed)
        gen = build_generator(spec, vp, self.driver)
        plant = design_plant(vp, self.driver, spec.speed, gen, spec.weights, spec.alpha_ant, spec.alpha_comp,
                             *plant_previews(spec))
        K = self.gains(speed)
        ver = verify(plant, K)
        return {"speed": float(speed), "stable": ver.stable, "input_modulus_margin": ver.input_modulus_margin,
                "min_damping_ratio": min_damping(plant, K) if ver.stable else 0.0,
                "alpha_ant": spec.alpha_ant, "preview": spec.preview, "K": [float(k) for k in K]}

    def as_dict(self) -> dict:
        return {"kind": TUNED_KIND, "version": TUNED_VERSION, "driver": dataclasses.asdict(self.driver),
                "nodes": [{"speed": float(v), "K": [float(k) for k in K], "spec": s.as_dict()}
                          for v, K, s in zip(self.speeds, self.K, self.specs)],
                "source": self.source}

    def save(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(self.as_dict(), indent=1) + "\n")


def load_tuned_schedule(path: str | Path) -> TunedSchedule:
    """Read a tuned schedule file (kind, version, node shapes checked)."""
    p = Path(path)
    d = load_versioned(p, TUNED_KIND, TUNED_VERSION, "tuned schedule file")
    nodes = d.get("nodes")
    if not isinstance(nodes, list) or not nodes:
        raise InputError(f"tuned schedule file {p}: nodes must be a non-empty list")
    try:
        sp = np.asarray([float(n["speed"]) for n in nodes])
        K = np.asarray([n["K"] for n in nodes], float)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"tuned schedule file {p}: bad node ({exc})") from None
    specs = tuple(DesignSpec.from_mapping(n.get("spec", {}), f"tuned schedule file {p}") for n in nodes)
    if K.ndim != 2 or K.shape[0] != sp.size or K.shape[1] not in (6, 7) or not np.all(np.isfinite(K)) \
            or np.any(np.diff(sp) <= 0):
        raise InputError(f"tuned schedule file {p}: nodes need increasing speeds and 6 finite gains each "
                         "(7 with integral action, the integral gain last)")
    if K.shape[1] == 6 and any(s.weights.c_int > 0 for s in specs):
        raise InputError(f"tuned schedule file {p}: a node has weights.c_int > 0 (integral action) but 6 gains")
    dp = DriverParams.from_mapping(d["driver"]) if "driver" in d else NOMINAL
    return TunedSchedule(speeds=sp, K=K, specs=specs, driver=dp, source=d.get("source", {}))


def shipped_schedule(driver: DriverParams = NOMINAL) -> TunedSchedule:
    """The shipped schedule for the virtual driver ``driver`` (integral action or not)."""
    name = "tuned_integral.json" if driver.integral else "tuned_nominal.json"
    path = SHIPPED / name
    if not path.exists():
        raise InputError(f"tuned: shipped schedule {path} is missing; run `ecopilot tune` (docs/results/tuning)")
    return load_tuned_schedule(path)


def tuned_law(options, speed=None, vehicle=None, driver=None, torque_cap=None, torque_slew=None, dt=None):
    """The ``tuned`` law: ``shared`` with the shipped schedule of the simulated driver,
    interpolated at ``speed`` [m/s] (the schedule sets the sharing level and previews;
    ``options.gains``, a :class:`services.laws.TunedOptions`, naming a tuned schedule file
    overrides the shipped one)."""
    from .controller import SharedController

    vp, dp = vehicle or LS2N, driver or NOMINAL
    sch = load_tuned_schedule(options.gains) if options.gains else shipped_schedule(dp)
    speed = float(speed or 18.0)
    spec = sch.spec_at(speed)
    gen = build_generator(spec, vp, dp)
    return SharedController(sch.gains(speed), gen, spec.alpha_ant, preview=spec.preview,
                            ref_preview=spec.ref_preview, cap=float(torque_cap or 10.0),
                            slew=float(torque_slew or 100.0), name="tuned")


__all__ += ["TunedSchedule", "load_tuned_schedule", "shipped_schedule", "tuned_law", "TUNED_KIND", "SHIPPED"]
