"""Automatic tuning of the shared controller over a declared scenario matrix (``ecopilot tune``).

A *tuning spec* (TOML) declares:

``[matrix]``   the scenario matrix: ``search_tracks`` and ``heldout_tracks`` (``livic``, ``scaner``
               from ``../shared/data/tracks``, ``circuit`` built in, or CSV paths), the ``speeds`` of
               the schedule nodes (searched), ``heldout_speeds`` (never searched: the schedule is
               interpolated there), ``drivers`` (``nominal``, ``integral``), remnant ``seeds`` used in
               the search and ``report_seeds``, ``remnant`` [N m rms], the rig's ``torque_cap`` [N m]
               and ``torque_slew`` [N m/s];
``[space]``    bounds of the searched design levers, each ``[lo, hi]`` (``c2``, ``c4``, ``c_da``,
               ``preview`` [s], ``zeta_min``, ``level`` = ``alpha_ant = alpha_comp``, ``rho_filter_hz``,
               ``c_int`` [1/(m s)] the H2 weight of the designed integral action on ``y_L - y_L_ref``,
               log-scaled when its lower bound is > 0, 0 = none; not searched for a driver with
               which it cannot be designed, see :func:`integral_designable`);
``[goal]``     the constraints of every cell (``max_ratio_lt``, ``mean_ratio_le``, ``P_m`` range,
               ``T_cont_le``, ``P_c_ge``, ``mm_min``, ``zeta_floor``);
``[search]``   ``trials`` per node, ``batch``, ``jobs`` (processes), ``seed``, ``starts`` (synthesis
               starts per trial).

Objective, per schedule node ``(driver, speed)``: the mean over the node's search cells (search
tracks x search seeds) of the normalised constraint violations (:func:`violations`), plus a small
tie-breaker ``0.1 * mean(mean|y_CG| / mean|y_CG| alone)``; a design whose synthesis fails scores
:data:`FAILED`. The margin (``Mm_i >= mm_min``) and the damping floor (``zeta_min >= zeta_floor``)
are hard constraints of the synthesis itself.

Optimiser: optuna's TPE sampler (a maintained library; sequential model-based search that copes
with a noisy, non-smooth objective of 7 mixed-scale parameters at a budget of tens of trials,
where differential evolution needs hundreds), one study per node in its own SQLite file (so a
run that is stopped resumes where it was: finished trials are kept, only the missing ones run),
nodes in parallel over ``jobs`` processes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ..errors import InputError
from ..tomlio import read_toml

REPO = Path(__file__).resolve().parents[2]
TRACK_ALIASES = {"livic": "livic_satory.csv", "scaner": "scaner_test_track.csv"}
FAILED = 1e3
RESULT_KIND = "ecopilot.tuning.result"


def shared_tracks_dir() -> Path:
    """``../shared/data/tracks`` next to the repository (or next to its parent, for a worktree;
    ``ECOPILOT_SHARED`` overrides)."""
    if os.environ.get("ECOPILOT_SHARED"):
        return Path(os.environ["ECOPILOT_SHARED"]) / "data" / "tracks"
    for base in (REPO.parent / "shared", REPO.parent.parent / "shared"):   # a clone, or a worktree of one
        if (base / "data" / "tracks").is_dir():
            return base / "data" / "tracks"
    return REPO.parent / "shared" / "data" / "tracks"


def track_path(name: str) -> str:
    """A matrix track name -> what :func:`services.road.tracks.get_track` takes."""
    if name in TRACK_ALIASES:
        p = shared_tracks_dir() / TRACK_ALIASES[name]
        if not p.exists():
            raise InputError(f"tune: track {name!r} needs {p} (../shared is absent)")
        return str(p)
    return name


@dataclass(frozen=True)
class Matrix:
    search_tracks: tuple[str, ...] = ("livic", "circuit")
    heldout_tracks: tuple[str, ...] = ("scaner",)
    speeds: tuple[float, ...] = (12.0, 18.0, 24.0, 30.0)
    heldout_speeds: tuple[float, ...] = (15.0, 21.0, 27.0)
    drivers: tuple[str, ...] = ("nominal", "integral")
    seeds: tuple[int, ...] = (1,)
    report_seeds: tuple[int, ...] = (1, 2)
    remnant: float = 0.2
    torque_cap: float = 3.0
    torque_slew: float = 60.0
    dt: float = 0.01


@dataclass(frozen=True)
class Space:
    c2: tuple[float, float] = (10.0, 200.0)
    c4: tuple[float, float] = (3.0, 60.0)
    c_da: tuple[float, float] = (-15.0, 0.0)
    preview: tuple[float, float] = (0.0, 1.0)
    zeta_min: tuple[float, float] = (0.3, 0.4)
    level: tuple[float, float] = (0.2, 0.8)
    rho_filter_hz: tuple[float, float] = (0.1, 1.0)
    c_int: tuple[float, float] = (0.0, 0.0)

    LOG = ("c2", "c4", "rho_filter_hz")
    #: searched on a log scale when its lower bound is > 0 (linear from 0)
    LOG_IF_POSITIVE = ("c_int",)


@dataclass(frozen=True)
class Goal:
    max_ratio_lt: float = 1.0
    mean_ratio_le: float = 1.0
    P_m_min: float = 0.15
    P_m_max: float = 0.35
    T_cont_le: float = 0.11
    P_c_ge: float = 0.57
    mm_min: float = 0.5
    zeta_floor: float = 0.3


@dataclass(frozen=True)
class Search:
    trials: int = 24
    batch: int = 4
    jobs: int = 2
    seed: int = 0
    starts: int = 4
    select: str = "lane_first"
    grid_step: float = 2.0


@dataclass(frozen=True)
class TuneSpec:
    matrix: Matrix = field(default_factory=Matrix)
    space: Space = field(default_factory=Space)
    goal: Goal = field(default_factory=Goal)
    search: Search = field(default_factory=Search)

    def as_dict(self) -> dict:
        return {k: dataclasses.asdict(getattr(self, k)) for k in ("matrix", "space", "goal", "search")}

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "tune spec") -> "TuneSpec":
        tables = {"matrix": Matrix, "space": Space, "goal": Goal, "search": Search}
        for k in data:
            if k not in tables:
                raise InputError(f"{source}: unknown table [{k}]; known: {', '.join(tables)}")
        parts = {}
        for name, klass in tables.items():
            t = data.get(name, {})
            if not isinstance(t, Mapping):
                raise InputError(f"{source}: [{name}] must be a table")
            known = {f.name: f for f in dataclasses.fields(klass)}
            kw = {}
            for k, v in t.items():
                if k not in known:
                    raise InputError(f"{source}: unknown key {k!r} in [{name}]; known: {', '.join(sorted(known))}")
                default = getattr(klass(), k)
                kw[k] = _coerce(v, default, f"{source}: [{name}] {k}")
            parts[name] = klass(**kw)
        spec = cls(**parts)
        spec.validate(source)
        return spec

    @classmethod
    def from_toml(cls, path: str | Path) -> "TuneSpec":
        p = Path(path)
        return cls.from_mapping(read_toml(p, "tune spec"), f"tune spec {p}")

    def validate(self, source: str = "tune spec") -> None:
        m, s = self.matrix, self.search
        for d in m.drivers:
            if d not in ("nominal", "integral"):
                raise InputError(f"{source}: [matrix] drivers: unknown driver {d!r} (nominal, integral)")
        if not m.speeds or any(not (0 < v <= 40) for v in m.speeds + m.heldout_speeds):
            raise InputError(f"{source}: [matrix] speeds must be non-empty, in (0, 40] m/s; got {list(m.speeds)}")
        if list(m.speeds) != sorted(set(m.speeds)):
            raise InputError(f"{source}: [matrix] speeds must be increasing and distinct, got {list(m.speeds)}")
        if set(m.heldout_speeds) & set(m.speeds):
            raise InputError(f"{source}: [matrix] heldout_speeds {list(m.heldout_speeds)} overlap the searched speeds")
        if set(m.heldout_tracks) & set(m.search_tracks):
            raise InputError(f"{source}: [matrix] heldout_tracks overlap search_tracks")
        if not m.search_tracks or not m.seeds:
            raise InputError(f"{source}: [matrix] search_tracks and seeds must not be empty")
        if not (m.torque_cap > 0 and m.torque_slew > 0 and m.remnant >= 0):
            raise InputError(f"{source}: [matrix] torque_cap, torque_slew must be > 0 and remnant >= 0")
        for f in dataclasses.fields(Space):
            rng = getattr(self.space, f.name)
            if len(rng) != 2:
                raise InputError(f"{source}: [space] {f.name} = {list(rng)} must be [lo, hi]")
            lo, hi = rng
            if not (lo <= hi) or (f.name in Space.LOG and lo <= 0):
                raise InputError(f"{source}: [space] {f.name} = [{lo}, {hi}] is not a valid range")
        lo, hi = self.space.c_int
        if lo < 0:
            raise InputError(f"{source}: [space] c_int = [{lo}, {hi}]: the weight of the integral action must be "
                             ">= 0 [1/(m s)] (0 = no integral action)")
        if self.space.zeta_min[0] < self.goal.zeta_floor:
            raise InputError(f"{source}: [space] zeta_min lower bound {self.space.zeta_min[0]} is below "
                             f"[goal] zeta_floor {self.goal.zeta_floor}")
        if not (0 <= self.space.level[0] and self.space.level[1] <= 1):
            raise InputError(f"{source}: [space] level must be within [0, 1]")
        if s.select not in ("lane_first", "objective"):
            raise InputError(f"{source}: [search] select must be 'lane_first' or 'objective', got {s.select!r}")
        if not (s.grid_step >= 0):
            raise InputError(f"{source}: [search] grid_step must be >= 0 m/s (0 = the searched nodes only)")
        if s.trials < 1 or s.batch < 1 or s.jobs < 1 or s.starts < 1:
            raise InputError(f"{source}: [search] trials, batch, jobs and starts must be >= 1")


def _coerce(v: Any, default: Any, where: str) -> Any:
    try:
        if isinstance(default, tuple):
            if not isinstance(v, (list, tuple)):
                raise TypeError
            kind = type(default[0]) if default else float
            out = tuple(kind(x) if kind is not str else str(x) for x in v)
            if kind is float and not all(math.isfinite(x) for x in out):
                raise ValueError
            return out
        if isinstance(default, bool):
            return bool(v)
        if isinstance(default, int):
            if isinstance(v, bool) or int(v) != v:
                raise ValueError
            return int(v)
        if isinstance(default, float):
            x = float(v)
            if not math.isfinite(x):
                raise ValueError
            return x
        return v
    except (TypeError, ValueError):
        raise InputError(f"{where}: bad value {v!r} (expected like {default!r})") from None


# ----------------------------------------------------------------------------- evaluation

def driver_params(name: str):
    from ..driver.params import INTEGRAL, NOMINAL

    return INTEGRAL if name == "integral" else NOMINAL


@lru_cache(maxsize=8)
def _track(name: str):
    from ..road.tracks import get_track

    return get_track(track_path(name))


def run_cell(law, driver: str, track: str, speed: float, seed: int, m: Matrix) -> dict:
    """Indicators of one cell (``law`` an AssistanceLaw or None for the driver alone)."""
    from ..simulation import Scenario, simulate
    from ..laws import NoAssist

    sc = Scenario(track=_track(track), speed=float(speed), dt=m.dt, driver=driver_params(driver),
                  assist=law if law is not None else NoAssist(), remnant_rms=m.remnant, seed=int(seed),
                  torque_cap=m.torque_cap, torque_slew=m.torque_slew)
    r = simulate(sc)
    ind = r.indicators()
    keys = ("lateral_error_max_m", "lateral_error_mean_m", "T_cont", "P_m", "P_c", "driver_torque_peak_Nm",
            "assist_torque_peak_Nm")
    out = {k: (float(ind[k]) if ind.get(k) is not None else math.nan) for k in keys}
    gd = np.abs(np.asarray(r["driver_torque"], float))
    out["driver_torque_rms_Nm"] = float(np.sqrt(np.mean(gd ** 2)))
    if law is None:
        # the P_m an assistance could reach at the cap if it took over min(|Gd|, cap) of the driver
        # alone's torque at every sample, with the same sign (services.tuning.bounds.pm_ceiling)
        from .bounds import pm_ceiling

        out["P_m_cap_estimate"] = pm_ceiling(gd, m.torque_cap)
    return out


_ALONE: dict = {}


def alone(driver: str, track: str, speed: float, seed: int, m: Matrix) -> dict:
    key = (driver, track, float(speed), int(seed), m.remnant, m.dt)
    if key not in _ALONE:
        _ALONE[key] = run_cell(None, driver, track, speed, seed, m)
    return _ALONE[key]


def violations(cell: dict, ref: dict, goal: Goal, mm: float = 1.0, zeta: float = 1.0) -> dict[str, float]:
    """Normalised violation of each goal constraint in one cell (0 = met; 1 = off by one unit:
    10 % of the driver alone's error, 0.05 of P_m, 0.02 of T_cont, 0.1 of P_c, 0.05 of Mm_i or damping)."""
    mx = cell["lateral_error_max_m"] / ref["lateral_error_max_m"]
    mn = cell["lateral_error_mean_m"] / ref["lateral_error_mean_m"]
    pm, tc, pc = cell["P_m"], cell["T_cont"], cell["P_c"]
    pc = -1.0 if not math.isfinite(pc) else pc
    v = {
        "max": max(0.0, mx - goal.max_ratio_lt + 0.005) / 0.1,
        "mean": max(0.0, mn - goal.mean_ratio_le) / 0.1,
        "P_m_low": max(0.0, goal.P_m_min - pm) / 0.05,
        "P_m_high": max(0.0, pm - goal.P_m_max) / 0.05,
        "T_cont": max(0.0, tc - goal.T_cont_le) / 0.02,
        "P_c": max(0.0, goal.P_c_ge - pc) / 0.1,
        "Mm_i": max(0.0, goal.mm_min - mm) / 0.05,
        "damping": max(0.0, goal.zeta_floor - zeta) / 0.05,
    }
    return v


def binding(v: dict[str, float]) -> list[str]:
    """Names of the violated constraints, worst first."""
    return [k for k, x in sorted(v.items(), key=lambda kv: -kv[1]) if x > 0]


def integral_designable(driver: str) -> bool:
    """Whether integral action on ``y_L`` can be designed with this virtual driver: not with the
    integral one, whose own integrator makes the steady ``y_L`` per N m of assistance 0
    (:func:`services.assistance.design_model.integral_dc_gain`)."""
    from ..assistance.design_model import integral_dc_gain
    from ..driver.model import dvr_design_ss
    from ..vehicle.params import LS2N

    d = dvr_design_ss(LS2N, driver_params(driver), 18.0)
    return abs(integral_dc_gain(np.asarray(d.A), np.asarray(d.B)[:, 0])) > 1e-6


def design_spec(params: Mapping[str, float], speed: float, starts: int, goal: Goal):
    """The :class:`DesignSpec` of one trial's parameters at ``speed`` (``c_int`` absent = 0)."""
    from ..assistance.design import DesignSpec
    from ..assistance.design_model import Weights

    w = Weights(c1=200.0, c2=float(params["c2"]), c3=3.0, c4=float(params["c4"]), c5=1.0,
                c_da=float(params["c_da"]), rho_filter_hz=float(params["rho_filter_hz"]),
                c_int=float(params.get("c_int", 0.0)))
    lv = float(params["level"])
    return DesignSpec(speed=float(speed), alpha_ant=lv, alpha_comp=lv, weights=w, generator="exact",
                      preview=float(params["preview"]), ref_preview=None, preview_in_design=False,
                      mm_min=goal.mm_min, zeta_min=float(params["zeta_min"]), starts=int(starts), seed=0)


def law_of(spec, driver: str, K=None):
    """A shared controller for ``spec`` (synthesised unless ``K`` is given) and its Mm_i, min damping."""
    from ..assistance.controller import SharedController
    from ..assistance.design import build_generator, run_design
    from ..assistance.synthesis import min_damping

    dp = driver_params(driver)
    if K is None:
        d = run_design(spec, dp=dp, bounds=False)
        K, mm, zeta = d.K, d.result.input_modulus_margin, d.result.min_damping_ratio
    else:
        mm = zeta = math.nan
    gen = build_generator(spec, dp=dp)
    law = SharedController(K, gen, spec.alpha_ant, preview=spec.preview, ref_preview=spec.ref_preview,
                           name="tuned")
    return law, np.asarray(K, float), mm, zeta


def evaluate_node(params: Mapping[str, float], driver: str, speed: float, spec: TuneSpec) -> dict:
    """Objective of one trial at one schedule node; returns ``{"objective", "cells", ...}``."""
    from ..errors import EcopilotError

    m, g = spec.matrix, spec.goal
    ds = design_spec(params, speed, spec.search.starts, g)
    try:
        law, K, mm, zeta = law_of(ds, driver)
    except (EcopilotError, np.linalg.LinAlgError, ValueError) as exc:
        return {"objective": FAILED, "failed": f"{type(exc).__name__}: {exc}"[:300], "cells": []}
    cells, score, ratios = [], 0.0, []
    for tr in m.search_tracks:
        for seed in m.seeds:
            ref = alone(driver, tr, speed, seed, m)
            c = run_cell(law, driver, tr, speed, seed, m)
            v = violations(c, ref, g, mm, zeta)
            score += sum(v.values())
            ratios.append(c["lateral_error_mean_m"] / ref["lateral_error_mean_m"])
            cells.append({"track": tr, "seed": seed, **c, "mean_ratio": ratios[-1],
                          "max_ratio": c["lateral_error_max_m"] / ref["lateral_error_max_m"],
                          "binding": binding(v)})
    n = len(cells)
    obj = score / n + 0.1 * float(np.mean(ratios))
    return {"objective": float(obj), "K": K.tolist(), "input_modulus_margin": mm, "min_damping_ratio": zeta,
            "cells": cells}


# ----------------------------------------------------------------------------- search

def suggest(trial, space: Space, driver: str | None = None) -> dict[str, float]:
    """One trial's parameters; ``c_int`` is 0 (not searched) for a driver with which integral
    action cannot be designed (:func:`integral_designable`)."""
    out = {}
    for f in dataclasses.fields(Space):
        lo, hi = getattr(space, f.name)
        if f.name == "c_int" and driver is not None and hi > 0 and not integral_designable(driver):
            out[f.name] = 0.0
            continue
        log = f.name in Space.LOG or (f.name in Space.LOG_IF_POSITIVE and lo > 0)
        out[f.name] = lo if lo == hi else trial.suggest_float(f.name, lo, hi, log=log)
    return out


def study_key(spec: "TuneSpec") -> str:
    """8 hex digits of what a trial's value depends on (``[matrix]``, ``[space]``, ``[goal]``): a
    study is resumed only under the same key, so a changed search space (a new lever, say) never
    resumes the trials of another one (the trial count and the jobs may change)."""
    import hashlib

    d = {k: dataclasses.asdict(getattr(spec, k)) for k in ("matrix", "space", "goal")}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


def _study(storage_dir: Path, driver: str, speed: float, seed: int, key: str = ""):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    db = storage_dir / (f"{driver}_{speed:g}_{key}.db" if key else f"{driver}_{speed:g}.db")
    name = f"{driver}@{speed:g}"
    url = f"sqlite:///{db}"
    # the sampler's seed moves on with the trials already stored, so that a resumed (or batched)
    # study does not draw its random start-up points again
    n_done = 0
    if db.exists():
        try:
            n_done = len(optuna.load_study(study_name=name, storage=url).trials)
        except KeyError:
            n_done = 0
    sampler = optuna.samplers.TPESampler(seed=seed + int(round(speed * 10)) + (1000 if driver == "integral" else 0)
                                         + 7919 * n_done, n_startup_trials=6)
    return optuna.create_study(study_name=name, storage=url, direction="minimize", sampler=sampler,
                               load_if_exists=True)


def _completed(study) -> int:
    import optuna

    return sum(1 for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE)


def _run_batch(job: tuple) -> tuple[str, float, int, float]:
    """Worker: run ``n`` more trials of one node's study (in its own process)."""
    storage_dir, driver, speed, n, spec_dict = job
    spec = TuneSpec.from_mapping(spec_dict)
    study = _study(Path(storage_dir), driver, speed, spec.search.seed, study_key(spec))
    t0 = time.perf_counter()
    todo = max(0, min(n, spec.search.trials - _completed(study)))

    def objective(trial):
        p = suggest(trial, spec.space, driver)
        r = evaluate_node(p, driver, speed, spec)
        trial.set_user_attr("result", json.loads(json.dumps(r, default=float)))
        return r["objective"]

    if todo:
        study.optimize(objective, n_trials=todo)
    return driver, speed, todo, time.perf_counter() - t0


def search(spec: TuneSpec, storage_dir: str | Path, echo: Callable[[str], None] = print) -> dict:
    """Run (or resume) every node's study; returns ``{(driver, speed): study}``."""
    from concurrent.futures import ProcessPoolExecutor

    for tr in spec.matrix.search_tracks + spec.matrix.heldout_tracks:
        track_path(tr)   # fail before the search, not in its trials
    storage = Path(storage_dir)
    storage.mkdir(parents=True, exist_ok=True)
    m, s = spec.matrix, spec.search
    nodes = [(d, v) for d in m.drivers for v in m.speeds]
    key = study_key(spec)
    done = {n: _completed(_study(storage, *n, s.seed, key)) for n in nodes}
    total = s.trials * len(nodes)
    already = sum(min(x, s.trials) for x in done.values())
    if already:
        echo(f"tune: resuming, {already}/{total} trials already in {storage}")
    t0 = time.perf_counter()
    ran = 0
    jobs = []
    for r in range(0, s.trials, s.batch):
        for n in nodes:
            need = min(s.batch, s.trials - max(done[n], r))
            if need > 0:
                jobs.append((str(storage), n[0], n[1], need, spec.as_dict()))
    if jobs:
        with ProcessPoolExecutor(max_workers=s.jobs) as ex:
            for drv, v, k, _w in ex.map(_run_batch, jobs):
                ran += k
                el = time.perf_counter() - t0
                left = total - already - ran
                eta = el / ran * left if ran else math.nan
                echo(f"tune: {already + ran}/{total} trials ({drv} @ {v:g} m/s +{k}), "
                     f"{el:.0f} s elapsed, ETA {eta:.0f} s")
    return {n: _study(storage, *n, s.seed, key) for n in nodes}


def lane_ok(trial) -> bool:
    """Max |y_CG| below and mean |y_CG| at most the driver alone's in every search cell of a trial."""
    cells = (trial.user_attrs.get("result") or {}).get("cells") or []
    return bool(cells) and all(c["max_ratio"] < 1.0 and c["mean_ratio"] <= 1.0 for c in cells)


def best_trial(study, select: str = "objective"):
    """The chosen trial: lowest objective; with ``select = "lane_first"`` the lowest objective among
    the trials that keep the lane no worse than the driver alone in every search cell (if any),
    because a lab will not field an assistance that makes lane keeping worse."""
    import optuna

    ok = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and t.value is not None]
    if not ok:
        raise InputError(f"tune: study {study.study_name} has no completed trial")
    if select == "lane_first" and any(lane_ok(t) for t in ok):
        ok = [t for t in ok if lane_ok(t)]
    return min(ok, key=lambda t: t.value)


def front(study) -> list[dict]:
    """Trade-off of one node: every finished trial's worst mean ratio, worst max ratio, mean P_m,
    worst T_cont and P_c over its search cells, and the Pareto set on (mean ratio, -P_m)."""
    import optuna

    pts = []
    for t in study.trials:
        if t.state != optuna.trial.TrialState.COMPLETE:
            continue
        cells = (t.user_attrs.get("result") or {}).get("cells") or []
        if not cells:
            continue
        pts.append({"trial": t.number, "objective": t.value,
                    "mean_ratio": max(c["mean_ratio"] for c in cells),
                    "max_ratio": max(c["max_ratio"] for c in cells),
                    "P_m": float(np.mean([c["P_m"] for c in cells])),
                    "T_cont": max(c["T_cont"] for c in cells),
                    "P_c": min(c["P_c"] for c in cells), "params": dict(t.params)})
    for p in pts:
        p["pareto"] = not any(q["mean_ratio"] <= p["mean_ratio"] and q["P_m"] >= p["P_m"] and
                              (q["mean_ratio"] < p["mean_ratio"] or q["P_m"] > p["P_m"]) for q in pts)
    return pts


# ----------------------------------------------------------------------------- schedule + report

def _interp_params(pa: Mapping[str, float], pb: Mapping[str, float], t: float) -> dict:
    """Design parameters between two nodes: geometric for the log-scaled ones, linear otherwise."""
    out = {}
    for k in pa:
        a, b = float(pa[k]), float(pb.get(k, 0.0))
        log = k in Space.LOG or k in Space.LOG_IF_POSITIVE
        out[k] = a ** (1 - t) * b ** t if (log and a > 0 and b > 0) else (1 - t) * a + t * b
    return out


def build_schedules(spec: TuneSpec, studies: dict, echo: Callable[[str], None] = print) -> dict:
    """Per driver, a :class:`TunedSchedule`. The searched nodes take their chosen trial's design
    (:func:`best_trial` with ``[search] select``) and gain. With ``grid_step > 0`` the schedule also
    gets designed (not searched) nodes every ``grid_step`` m/s in between: their design parameters
    are interpolated between the two searched neighbours and their gain synthesised at that speed
    (margin and damping floor enforced by the synthesis; the neighbour's gain as an extra start), so
    that the run-time interpolation of K spans designs close to each other."""
    from ..assistance.design import build_generator, plant_previews
    from ..assistance.design_model import design_plant
    from ..assistance.schedule import TunedSchedule
    from ..assistance.synthesis import synthesize

    m, se = spec.matrix, spec.search
    out = {}
    for drv in m.drivers:
        dp = driver_params(drv)
        chosen = {}
        for v in m.speeds:
            bt = best_trial(studies[(drv, v)], se.select)
            res = bt.user_attrs.get("result") or {}
            if res.get("K") is None:
                raise InputError(f"tune: chosen trial of {drv} @ {v:g} m/s has no gain ({res.get('failed')})")
            chosen[v] = ({**_fixed(spec.space), **bt.params}, res["K"], bt.number)
        grid: list[tuple[float, dict, list | None, str]] = []
        for a, b in zip(m.speeds[:-1], m.speeds[1:]):
            grid.append((a, chosen[a][0], chosen[a][1], f"searched (trial {chosen[a][2]})"))
            if se.grid_step > 0:
                n = int(math.floor((b - a) / se.grid_step + 1e-9))
                for k in range(1, n + (0 if abs(a + n * se.grid_step - b) < 1e-9 else 1)):
                    v = a + k * se.grid_step
                    if v < b - 1e-9:
                        grid.append((v, _interp_params(chosen[a][0], chosen[b][0], (v - a) / (b - a)), None,
                                     f"designed (parameters between {a:g} and {b:g} m/s)"))
        last = m.speeds[-1]
        grid.append((last, chosen[last][0], chosen[last][1], f"searched (trial {chosen[last][2]})"))
        specs, Ks, notes = [], [], []
        for v, params, K, note in grid:
            ds = design_spec(params, v, se.starts, spec.goal)
            if K is None:
                gen = build_generator(ds, dp=dp)
                plant = design_plant(ds_vp(), dp, ds.speed, gen, ds.weights, ds.alpha_ant, ds.alpha_comp,
                                     *plant_previews(ds))
                r = synthesize(plant, mm_min=ds.mm_min, starts=ds.starts, seed=ds.seed, bounds=False,
                               extra_starts=[np.asarray(Ks[-1])], zeta_min=ds.zeta_min)
                K = r.K.tolist()
            specs.append(ds)
            Ks.append(K)
            notes.append(note)
        echo(f"tune: {drv} schedule, {len(grid)} nodes ({', '.join(f'{g[0]:g}' for g in grid)} m/s)")
        out[drv] = TunedSchedule(speeds=np.asarray([g[0] for g in grid], float), K=np.asarray(Ks, float),
                                 specs=tuple(specs), driver=dp,
                                 source={"command": "ecopilot tune", "spec": spec.as_dict(), "nodes": notes})
    return out


def ds_vp():
    from ..vehicle.params import LS2N

    return LS2N


def _fixed(space: Space) -> dict:
    return {f.name: getattr(space, f.name)[0] for f in dataclasses.fields(Space)
            if getattr(space, f.name)[0] == getattr(space, f.name)[1]}


def matrix_cells(spec: TuneSpec) -> list[dict]:
    m = spec.matrix
    cells = []
    for drv in m.drivers:
        for tr in m.search_tracks + m.heldout_tracks:
            for v in sorted(m.speeds + m.heldout_speeds):
                held = tr in m.heldout_tracks or v in m.heldout_speeds
                cells.append({"driver": drv, "track": tr, "speed": float(v), "heldout": held})
    return cells


def verify_matrix(spec: TuneSpec, laws: Mapping[str, Callable], verify: Callable | None = None,
                  echo: Callable[[str], None] = print) -> list[dict]:
    """Every matrix cell (report seeds), the driver alone against each law of ``laws``
    (``name -> factory(driver, speed) -> (law, Mm_i, zeta)``), with the goal's verdict per cell."""
    m, g = spec.matrix, spec.goal
    rows = []
    cells = matrix_cells(spec)
    t0 = time.perf_counter()
    for i, cell in enumerate(cells):
        drv, tr, v = cell["driver"], cell["track"], cell["speed"]
        refs = [alone(drv, tr, v, s, m) for s in m.report_seeds]
        row = {**cell, "alone": _avg(refs), "bounds": cell_bounds(refs, drv, v, spec), "laws": {}}
        for name, factory in laws.items():
            law, mm, zeta = factory(drv, v)
            runs = [run_cell(law, drv, tr, v, s, m) for s in m.report_seeds]
            per_seed = [violations(c, r, g, mm, zeta) for c, r in zip(runs, refs)]
            worst = {k: max(p[k] for p in per_seed) for k in per_seed[0]}
            avg = _avg(runs)
            row["laws"][name] = {**avg, "input_modulus_margin": mm, "min_damping_ratio": zeta,
                                 "max_improvement": 1 - avg["lateral_error_max_m"] / row["alone"]["lateral_error_max_m"],
                                 "mean_improvement": 1 - avg["lateral_error_mean_m"] / row["alone"]["lateral_error_mean_m"],
                                 "meets_goal": not binding(worst), "binding": binding(worst),
                                 "per_seed": runs}
        rows.append(row)
        if (i + 1) % 6 == 0 or i + 1 == len(cells):
            el = time.perf_counter() - t0
            echo(f"tune: verified {i + 1}/{len(cells)} cells, {el:.0f} s, ETA {el / (i + 1) * (len(cells) - i - 1):.0f} s")
    return rows


def cell_bounds(refs: list[dict], driver: str, speed: float, spec: TuneSpec) -> dict:
    """The cell's bounds (:mod:`services.tuning.bounds`) from its driver-alone runs ``refs`` (one per
    report seed): ``P_m_ceiling`` at the cap (the smallest over the seeds, since the goal holds
    per seed; ``None`` = inf, the cap covers every sample) and per seed, whether it is below the
    goal's ``P_m_min`` (``cap_binds``), and the steady ``y_CG`` per N m of steady assistance."""
    from .bounds import steady_ycg_per_assist

    per_seed = [float(r["P_m_cap_estimate"]) for r in refs]
    ceiling = min(per_seed)
    return {"P_m_ceiling": ceiling, "P_m_ceiling_per_seed": per_seed,
            "cap_binds": bool(ceiling < spec.goal.P_m_min),
            "steady_ycg_per_Nm": steady_ycg_per_assist(driver, speed)}


def _avg(runs: list[dict]) -> dict:
    return {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}


def schedule_law_factory(schedules: Mapping[str, Any]):
    """``(driver, speed) -> (law, Mm_i, zeta)`` for the tuned schedules (re-verified per cell)."""
    from ..assistance.controller import SharedController
    from ..assistance.design import build_generator

    cache: dict = {}

    def make(drv: str, v: float):
        if (drv, v) not in cache:
            sch = schedules[drv]
            chk = sch.check(v)
            s = sch.spec_at(v)
            gen = build_generator(s, dp=driver_params(drv))
            law = SharedController(sch.gains(v), gen, s.alpha_ant, preview=s.preview, ref_preview=s.ref_preview,
                                   name="tuned")
            cache[(drv, v)] = (law, chk["input_modulus_margin"] if chk["stable"] else 0.0,
                               chk["min_damping_ratio"])
        return cache[(drv, v)]

    return make


def preset_law_factory():
    """The previous law ``shared_tuned`` (hand-tuned preset at 18 m/s, re-designed at each speed)."""
    from ..assistance.design import DesignSpec, build_generator, cached_design
    from ..assistance.controller import SharedController

    presets = REPO / "services" / "assistance" / "presets"
    cache: dict = {}

    def make(drv: str, v: float):
        if (drv, v) not in cache:
            dp = driver_params(drv)
            s = DesignSpec.from_toml(presets / ("integral_tuned.toml" if dp.integral else "nominal_tuned.toml"))
            s = s.replace(speed=float(v))
            d = cached_design(s, dp=dp)
            law = SharedController(d.K, build_generator(s, dp=dp), s.alpha_ant, preview=s.preview,
                                   ref_preview=s.ref_preview, name="shared_tuned")
            cache[(drv, v)] = (law, d.result.input_modulus_margin, d.result.min_damping_ratio)
        return cache[(drv, v)]

    return make


def run_tune(spec: TuneSpec, out: str | Path, storage: str | Path | None = None, schedules_dir: str | Path | None = None,
             before: bool = True, echo: Callable[[str], None] = print, command: str = "ecopilot tune") -> dict:
    """Search, build the schedules, verify the whole matrix; writes ``out`` (JSON, with the ``command``
    that made it and the UTC time it finished) and the schedule files."""
    from ..jsonio import json_safe
    from .bounds import front_bounds

    out = Path(out)
    storage = Path(storage) if storage else out.with_suffix(".studies")
    t0 = time.perf_counter()
    studies = search(spec, storage, echo)
    t_search = time.perf_counter() - t0
    schedules = build_schedules(spec, studies, echo)
    sdir = Path(schedules_dir) if schedules_dir else out.parent
    paths = {}
    for drv, sch in schedules.items():
        p = sdir / f"tuned_{drv}.json"
        sch.save(p)
        paths[drv] = str(p)
    checks = {drv: [sch.check(v) for v in sorted(spec.matrix.speeds + spec.matrix.heldout_speeds)]
              for drv, sch in schedules.items()}
    laws = {"tuned": schedule_law_factory(schedules)}
    if before:
        laws = {"shared_tuned (before)": preset_law_factory(), **laws}
    rows = verify_matrix(spec, laws, echo=echo)
    nodes = {}
    for (drv, v), st in studies.items():
        bt = best_trial(st, spec.search.select)
        nodes[f"{drv}@{v:g}"] = {"driver": drv, "speed": v, "best_trial": bt.number, "lane_ok": lane_ok(bt), "objective": bt.value,
                                 "params": dict(bt.params), "result": bt.user_attrs.get("result"),
                                 "front": front(st)}
        nodes[f"{drv}@{v:g}"]["bounds"] = front_bounds(nodes[f"{drv}@{v:g}"]["front"], dataclasses.asdict(spec.goal))
    import datetime as _dt

    result = {"kind": RESULT_KIND, "version": 1, "command": command,
              "generated_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
              "spec": spec.as_dict(), "optimiser": "optuna TPE (SQLite, per node)",
              "integral_action": integral_notes(spec, schedules),
              "search_wall_s": t_search, "wall_s": time.perf_counter() - t0, "schedules": paths,
              "schedule_checks": checks, "nodes": nodes, "cells": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(result), indent=1) + "\n")
    echo(f"tune: wrote {out} and {', '.join(paths.values())} ({result['wall_s']:.0f} s)")
    return result


def refresh_result(result: Mapping[str, Any], echo: Callable[[str], None] = print,
                   command: str = "ecopilot tune --report") -> dict:
    """Re-verify a result's whole matrix from its spec and its shipped schedules, without searching.

    The search's nodes and fronts are kept; the cells (driver alone, every law of the result, the
    per-cell bounds of :func:`cell_bounds`) and the schedule checks are recomputed, every node gets
    :func:`services.tuning.bounds.front_bounds`, and ``refresh`` records the command, the time and
    the largest change of any cell figure against the result it started from (0 when the code that
    simulates has not changed since the search)."""
    from ..assistance.schedule import load_tuned_schedule
    from .bounds import front_bounds

    try:
        spec = TuneSpec.from_mapping(result["spec"], "result spec")
        paths = dict(result["schedules"])
        old_cells = list(result["cells"])
    except (KeyError, TypeError) as exc:
        raise InputError(f"--report: not a tuning result (missing {exc})") from None
    schedules = {}
    for drv, path in paths.items():
        p = Path(path) if Path(path).is_absolute() else REPO / path
        sch = load_tuned_schedule(p)
        if sch.source.get("spec") != json.loads(json.dumps(spec.as_dict())):
            raise InputError(f"--report: schedule {path} was not written by this result's spec "
                             "(re-run `ecopilot tune` rather than refresh)")
        schedules[drv] = sch
    t0 = time.perf_counter()
    laws_before = list(old_cells[0]["laws"]) if old_cells else ["tuned"]
    laws: dict[str, Callable] = {}
    for name in laws_before:
        if name == "tuned":
            laws[name] = schedule_law_factory(schedules)
        elif name.startswith("shared_tuned"):
            laws[name] = preset_law_factory()
        else:
            raise InputError(f"--report: cannot re-verify law {name!r} of the result")
    rows = verify_matrix(spec, laws, echo=echo)
    change = 0.0
    keys = ("lateral_error_max_m", "lateral_error_mean_m", "T_cont", "P_m", "P_c")
    for new, old in zip(rows, old_cells):
        if (new["driver"], new["track"], new["speed"]) != (old["driver"], old["track"], old["speed"]):
            change = math.inf
            continue
        pairs = [(new["alone"], old["alone"])] + [(new["laws"][n], old["laws"][n]) for n in laws]
        for a, b in pairs:
            for k in keys:
                x, y = a.get(k), b.get(k)
                if x is not None and y is not None and math.isfinite(x) and math.isfinite(y):
                    change = max(change, abs(x - y))
    out = dict(result)
    out["cells"] = rows
    out["schedule_checks"] = {drv: [sch.check(v) for v in sorted(spec.matrix.speeds + spec.matrix.heldout_speeds)]
                              for drv, sch in schedules.items()}
    out["nodes"] = {k: {**n, "bounds": front_bounds(n.get("front", []), dataclasses.asdict(spec.goal))}
                    for k, n in result.get("nodes", {}).items()}
    import datetime as _dt

    out["refresh"] = {"command": command,
                      "generated_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                      "wall_s": time.perf_counter() - t0, "max_abs_change": change,
                      "note": "cells re-verified from the spec and the shipped schedules, no search; "
                              "max_abs_change = the largest change of a cell's max/mean |y_CG|, T_cont, P_m "
                              "or P_c against the result refreshed"}
    return out


def integral_notes(spec: TuneSpec, schedules: Mapping[str, Any]) -> dict[str, str]:
    """Per driver, what the schedule's integral action is (designed and its gains, or why not)."""
    lo, hi = spec.space.c_int
    out = {}
    for drv, sch in schedules.items():
        if hi <= 0:
            out[drv] = "none: [space] c_int = [0, 0]"
        elif not integral_designable(drv):
            out[drv] = ("not designable: this driver's own integral action makes the steady y_L per N m of "
                        "assistance 0, so an integrator on y_L - y_L_ref is uncontrollable at DC (c_int = 0)")
        else:
            K = np.asarray(sch.K, float)
            kI = K[:, 6] if K.shape[1] == 7 else np.zeros(K.shape[0])
            out[drv] = (f"designed: c_int searched in [{lo:g}, {hi:g}] 1/(m s), k_I {kI.min():.3g} to {kI.max():.3g} "
                        f"N m/(m s) over the schedule nodes")
    return out


def plot_fronts(result: Mapping[str, Any], outdir: str | Path) -> str:
    """The trade-off chart of every schedule node: each trial's worst mean |y_CG| ratio over the
    node's search cells against its P_m (marker: worst max ratio < 1 or not; colour: worst
    T_cont), the goal's box shaded, the Pareto set joined, the chosen trial circled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nodes = result["nodes"]
    g = result["spec"]["goal"]
    drivers = list(dict.fromkeys(n["driver"] for n in nodes.values()))
    speeds = sorted({n["speed"] for n in nodes.values()})
    fig, axes = plt.subplots(len(drivers), len(speeds), figsize=(3.3 * len(speeds), 3.0 * len(drivers)),
                             squeeze=False, sharey=True)
    for i, d in enumerate(drivers):
        for j, v in enumerate(speeds):
            ax = axes[i, j]
            n = nodes.get(f"{d}@{v:g}")
            if not n:
                continue
            pts = n["front"]
            ax.axhspan(0, g["mean_ratio_le"], xmin=0, xmax=1, color="0.92")
            ax.axvspan(g["P_m_min"], g["P_m_max"], color="#d8f0d8", alpha=0.6)
            for p in pts:
                ax.scatter(p["P_m"], p["mean_ratio"], c=[[min(p["T_cont"] / 0.22, 1.0), 0.2, 0.2]],
                           marker="o" if p["max_ratio"] < g["max_ratio_lt"] else "x", s=14)
            par = sorted((p for p in pts if p["pareto"]), key=lambda p: p["P_m"])
            ax.plot([p["P_m"] for p in par], [p["mean_ratio"] for p in par], "k-", lw=0.8)
            best = next((p for p in pts if p["trial"] == n["best_trial"]), None)
            if best:
                ax.scatter(best["P_m"], best["mean_ratio"], s=90, facecolors="none", edgecolors="b")
            ax.set_title(f"{d} @ {v:g} m/s", fontsize=8)
            ax.set_xlabel("P_m (mean over search cells)", fontsize=7)
            if j == 0:
                ax.set_ylabel("worst mean|y_CG| / driver alone", fontsize=7)
            ax.tick_params(labelsize=7)
    fig.suptitle("tuning fronts (green: P_m goal, grey: mean goal; o max below alone, x not; red = high T_cont; "
                 "circle = chosen)", fontsize=8)
    fig.tight_layout()
    out = Path(outdir) / "tuning_fronts.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return str(out)


def table(result: Mapping[str, Any]) -> str:
    """Markdown table of a result JSON's cells: driver alone, then each law (before/after)."""
    laws = list(result["cells"][0]["laws"]) if result.get("cells") else []
    head = "| driver | track | v m/s | held out | alone max / mean | P_m ceiling at cap | " + " | ".join(
        f"{n}: max / mean / T_cont / P_m / P_c / Mm_i / goal" for n in laws) + " |"
    lines = [head, "|" + "---|" * (6 + len(laws))]
    for r in result["cells"]:
        a = r["alone"]
        parts = [r["driver"], r["track"], f"{r['speed']:g}", "yes" if r["heldout"] else "",
                 f"{a['lateral_error_max_m']:.3f} / {a['lateral_error_mean_m']:.3f}", _ceiling_text(r)]
        for n in laws:
            x = r["laws"][n]
            verdict = "met" if x["meets_goal"] else "no: " + ", ".join(x["binding"])
            parts.append(f"{x['lateral_error_max_m']:.3f} / {x['lateral_error_mean_m']:.3f} / {x['T_cont']:.3f} / "
                         f"{x['P_m']:.3f} / {x['P_c']:.2f} / {x['input_modulus_margin']:.3f} / {verdict}")
        lines.append("| " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n" + "\n" + summary(result)


def _ceiling_text(cell: Mapping[str, Any]) -> str:
    """The table's "P_m ceiling at cap" entry: the smallest over the report seeds, "inf" when the
    cap covers every sample, marked "(cap binds)" when below the goal's P_m_min; "n/a" for a
    result written before the bounds existed (``ecopilot tune --report R --refresh`` adds them)."""
    b = cell.get("bounds")
    if not b:
        return "n/a"
    c = b.get("P_m_ceiling")
    return ("inf" if c is None or not math.isfinite(c) else f"{c:.3f}") + (" (cap binds)" if b.get("cap_binds") else "")


def summary(result: Mapping[str, Any]) -> str:
    """Per law and driver: cells meeting the whole goal, cells with max below and mean at most the
    driver alone's, and how often each constraint binds (search and held-out cells apart)."""
    from collections import Counter

    cells = result.get("cells") or []
    laws = list(cells[0]["laws"]) if cells else []
    out = [f"- integral action, {drv}: {note}" for drv, note in (result.get("integral_action") or {}).items()]
    p_min = (result.get("spec") or {}).get("goal", {}).get("P_m_min")
    for drv in dict.fromkeys(c["driver"] for c in cells):
        sub = [c for c in cells if c["driver"] == drv and c.get("bounds")]
        if not sub:
            continue
        capped = [c for c in sub if c["bounds"]["cap_binds"]]
        speeds = sorted({c["speed"] for c in capped})
        gains = sorted({(c["speed"], 0.0 if abs(c["bounds"]["steady_ycg_per_Nm"]) < 1e-9 else
                         c["bounds"]["steady_ycg_per_Nm"]) for c in sub})
        out.append(f"- {drv}: P_m ceiling at the cap below P_m_min = {p_min:g} in {len(capped)}/{len(sub)} cells"
                   + (f" (speeds {', '.join(f'{v:g}' for v in speeds)} m/s)" if speeds else "")
                   + f"; steady y_CG per N m of steady assistance {gains[0][1]:.3f} to {gains[-1][1]:.3f} m "
                     f"({gains[0][0]:g} to {gains[-1][0]:g} m/s)")
    for law in laws:
        for drv in dict.fromkeys(c["driver"] for c in cells):
            for held in (False, True):
                sub = [c for c in cells if c["driver"] == drv and c["heldout"] == held]
                if not sub:
                    continue
                x = [c["laws"][law] for c in sub]
                met = sum(1 for r in x if r["meets_goal"])
                lane = sum(1 for r, c in zip(x, sub) if r["lateral_error_max_m"] < c["alone"]["lateral_error_max_m"]
                           and r["lateral_error_mean_m"] <= c["alone"]["lateral_error_mean_m"])
                cnt = Counter(b for r in x for b in r["binding"])
                out.append(f"- {law}, {drv}, {'held-out' if held else 'search'} cells: goal met in {met}/{len(sub)}; "
                           f"max and mean both no worse than the driver alone in {lane}/{len(sub)}; binding: "
                           + (", ".join(f"{k} {n}" for k, n in cnt.most_common()) or "none"))
    return "\n".join(out) + "\n"


__all__ = ["TuneSpec", "Matrix", "Space", "Goal", "Search", "violations", "binding", "evaluate_node", "search",
           "build_schedules", "verify_matrix", "run_tune", "refresh_result", "cell_bounds", "table", "matrix_cells", "track_path"]
