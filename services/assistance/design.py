"""One design, end to end: a :class:`DesignSpec` -> generator -> design plant -> synthesis -> gains file.

A design is described by a :class:`DesignSpec` (weights, sharing levels, generator, preview,
margin, starts, seed), readable from a TOML file (``[design]`` keys and a ``[weights]``
table). The result is written as a *gains file* (JSON, ``kind = "ecopilot.assistance.gains"``,
``version = 1``) holding ``K`` and everything needed to rebuild the same trajectory generator
at run time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from ..driver.params import NOMINAL, DriverParams
from ..errors import InputError
from ..tomlio import read_toml
from ..jsonio import load_versioned
from ..vehicle.params import LS2N, VehicleParams
from ..vehicle.model import STATES
from .design_model import PAPER_WEIGHTS, DesignPlant, Weights, design_plant
from .generator import (LinearGenerator, consistent_references, default_model, exact_generator, from_oe,
                        steady_state_generator)
if TYPE_CHECKING:
    from .synthesis import SynthesisResult

GAINS_KIND = "ecopilot.assistance.gains"
GAINS_VERSION = 1
GENERATOR_KINDS = ("exact", "model", "steady_state")


@dataclass(frozen=True)
class DesignSpec:
    """Everything that defines one feedback design (besides vehicle and driver parameters).

    Attributes
    ----------
    speed : [m/s]; alpha_ant, alpha_comp : sharing levels in [0, 1].
    weights : :class:`Weights` (paper's by default).
    generator : ``"exact"`` (the driver-alone DVR model, perfect identification), ``"model"``
        (an identified feedforward model file, ``model``) or ``"steady_state"``.
    model : path of the identified model file (``generator = "model"``), or ``None``
        (the default model identified from the virtual driver at start-up).
    model_order, model_track : order and identification track of the default identified model.
    consistent : make ``psi_L_ref, y_L_ref, delta_d_dot_ref`` consistent with ``beta_ref``/``delta_d_ref``.
    preview : [s] curvature preview of the feedforward generator.
    ref_preview : [s] curvature preview of the references (``None``: same as ``preview``).
    preview_in_design : model the preview inside the H2 plant (Pade delays); ``False`` designs K
        without preview and applies the previews only at run time.
    mm_min, starts, seed : synthesis options; zeta_min an optional damping-ratio floor of the
        closed-loop poles (0 = none).
    """

    speed: float = 18.0
    alpha_ant: float = 0.5
    alpha_comp: float = 0.5
    weights: Weights = PAPER_WEIGHTS
    generator: str = "exact"
    model: str | None = None
    model_order: int = 2
    model_track: str = "circuit"
    consistent: bool = False
    preview: float = 0.0
    ref_preview: float | None = None
    preview_in_design: bool = True
    mm_min: float = 0.5
    zeta_min: float = 0.0
    starts: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        if self.generator not in GENERATOR_KINDS:
            raise InputError(f"design generator must be one of {', '.join(GENERATOR_KINDS)}, got {self.generator!r}")
        if self.generator != "model" and self.model is not None:
            object.__setattr__(self, "generator", "model")
        if not (isinstance(self.model_order, int) and 1 <= self.model_order <= 6):
            raise InputError(f"design model_order must be an integer in 1..6, got {self.model_order!r}")

    def replace(self, **kw: Any) -> "DesignSpec":
        return dataclasses.replace(self, **kw)

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["weights"] = self.weights.as_dict()
        return d

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "design") -> "DesignSpec":
        data = dict(data)
        known = {f.name for f in dataclasses.fields(cls)}
        w = data.pop("weights", {})
        if not isinstance(w, Mapping):
            raise InputError(f"{source}: weights must be a table")
        for k in data:
            if k not in known:
                raise InputError(f"{source}: unknown design key {k!r}; known: {', '.join(sorted(known))}")
        return cls(**data, weights=Weights.from_mapping(w, source))

    @classmethod
    def from_toml(cls, path: str | Path) -> "DesignSpec":
        p = Path(path)
        data = read_toml(p, "design file")
        d = dict(data.get("design", {}))
        if "weights" in data:
            d["weights"] = data["weights"]
        return cls.from_mapping(d, f"design file {p}")


def plant_previews(spec: DesignSpec) -> tuple[float, float | None]:
    """``(preview, ref_preview)`` of the design plant of ``spec``."""
    return (spec.preview, spec.ref_preview) if spec.preview_in_design else (0.0, None)


def build_generator(spec: DesignSpec, vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL) -> LinearGenerator:
    """The trajectory generator a spec asks for (consistent references applied if asked).

    ``generator = "model"``: the model file ``spec.model`` (``services.identification.modelfile``,
    kind and version checked there), or with no file :func:`.generator.default_model` identified
    from the virtual driver ``dp`` alone on ``spec.model_track`` at ``spec.model_order``.
    """
    if spec.generator == "exact":
        gen = exact_generator(vp, dp, spec.speed)
    elif spec.generator == "steady_state":
        gen = steady_state_generator(vp, spec.speed)
    elif spec.model is not None:
        from ..identification.modelfile import load_model

        gen = from_oe(load_model(spec.model), spec.consistent, str(spec.model))
    else:
        gen = from_oe(default_model(speed=spec.speed, vehicle=vp, driver=dp, order=spec.model_order,
                                    track=spec.model_track),
                      spec.consistent, f"default(order={spec.model_order}, track={spec.model_track})")
    if spec.consistent and spec.generator != "steady_state":
        gen = consistent_references(gen, vp.l_s)
    return gen


@dataclass
class Design:
    """A finished design: the spec, the plant, the synthesis result."""

    spec: DesignSpec
    plant: DesignPlant
    result: SynthesisResult
    vehicle: VehicleParams = LS2N
    driver: DriverParams = NOMINAL

    @property
    def K(self) -> np.ndarray:
        return self.result.K

    def gains_dict(self) -> dict:
        r = self.result
        return {
            "kind": GAINS_KIND, "version": GAINS_VERSION,
            "K": [float(k) for k in r.K],
            "state_order": list(STATES),
            "h2_norm": r.h2_norm, "input_modulus_margin": r.input_modulus_margin,
            "closed_loop_stable": r.closed_loop_stable,
            "spec": self.spec.as_dict(),
            "driver": dataclasses.asdict(self.driver),
        }


def run_design(spec: DesignSpec, vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL,
               bounds: bool = True) -> Design:
    """Build the generator and plant of ``spec`` and synthesise the gain."""
    from .synthesis import synthesize   # python-control and slycot: imported when a design is made

    gen = build_generator(spec, vp, dp)
    plant = design_plant(vp, dp, spec.speed, gen, spec.weights, spec.alpha_ant, spec.alpha_comp,
                         *plant_previews(spec))
    res = synthesize(plant, mm_min=spec.mm_min, starts=spec.starts, seed=spec.seed, bounds=bounds,
                     zeta_min=spec.zeta_min)
    return Design(spec=spec, plant=plant, result=res, vehicle=vp, driver=dp)


@lru_cache(maxsize=64)
def _cached(spec: DesignSpec, vp: VehicleParams, dp: DriverParams) -> Design:
    return run_design(spec, vp, dp, bounds=False)


def cached_design(spec: DesignSpec, vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL) -> Design:
    """:func:`run_design` memoised in-process (same spec and parameters -> same object)."""
    return _cached(spec, vp, dp)


#: bump when a change of the design changes its gain (the sources below are hashed as well)
_DESIGN_CACHE_VERSION = 1
#: the sources a designed gain depends on (with the default identified model it is made from)
_DESIGN_SOURCES = ("assistance/design.py", "assistance/design_model.py", "assistance/synthesis.py",
                   "assistance/generator.py", "lti.py", "laws.py", "vehicle", "driver", "road",
                   "simulation", "identification/oe.py")


@lru_cache(maxsize=1)
def _sources_digest() -> str:
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for name in _DESIGN_SOURCES:
        p = root / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def design_gain(spec: DesignSpec, vp: VehicleParams = LS2N, dp: DriverParams = NOMINAL,
                cache_dir: str | Path | None = None) -> np.ndarray:
    """The gain ``K`` of :func:`cached_design`, kept on disk between processes.

    A process that starts the assistance needs only ``K``: the synthesis (about a second, and
    python-control's 3 s of imports) runs once per spec, parameters and code, and is cached as
    ``design-<key>.json`` under ``$ECOPILOT_CACHE/designs`` (or ``~/.cache/ecopilot/designs``, or
    the temp dir). The key is a SHA-256 of the spec, the vehicle and driver parameters, the model
    file's bytes (when the spec names one) and the sources of the design (a code change makes a
    new design). An unreadable or mismatching cache file is designed again and rewritten.

    Returns
    -------
    ndarray, shape (6,) or (7,)
        As :attr:`Design.K`.
    """
    from .generator import _cache_dir

    doc = {"v": _DESIGN_CACHE_VERSION, "spec": spec.as_dict(), "vehicle": dataclasses.asdict(vp),
           "driver": dataclasses.asdict(dp), "code": _sources_digest()}
    if spec.model:
        try:
            doc["model_sha256"] = hashlib.sha256(Path(spec.model).read_bytes()).hexdigest()
        except OSError:
            return cached_design(spec, vp, dp).K          # the design names the unreadable file
    key = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()
    path = _cache_dir(cache_dir, "designs") / f"design-{key[:24]}.json"
    try:
        got = json.loads(path.read_text())
        K = np.asarray(got["K"], float)
        if got.get("key") == key and K.ndim == 1 and K.size in (6, 7) and np.all(np.isfinite(K)):
            return K
    except (OSError, ValueError, KeyError, TypeError):
        pass
    d = cached_design(spec, vp, dp)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"kind": "ecopilot.assistance.design-cache", "key": key,
                                   "K": [float(k) for k in d.K], "h2_norm": d.result.h2_norm,
                                   "input_modulus_margin": d.result.input_modulus_margin,
                                   "spec": spec.as_dict()}, default=str))
        os.replace(tmp, path)                             # atomic: a concurrent reader sees all or nothing
    except OSError:
        pass                                              # no cache: designed again next time
    return d.K


def save_gains(design: Design, path: str | Path) -> None:
    Path(path).write_text(json.dumps(design.gains_dict(), indent=2) + "\n")


@dataclass(frozen=True)
class GainsFile:
    """A loaded gains file: ``K`` (6,), or (7,) with integral action, and the spec that rebuilds its generator."""

    K: np.ndarray
    spec: DesignSpec
    data: dict = field(default_factory=dict)


def load_gains(path: str | Path) -> GainsFile:
    """Read a gains file written by ``ecopilot design --gains`` (kind and version checked)."""
    p = Path(path)
    data = load_versioned(p, GAINS_KIND, GAINS_VERSION, "gains file")
    K = np.asarray(data.get("K"), dtype=float).ravel() if data.get("K") is not None else np.zeros(0)
    spec = DesignSpec.from_mapping(data.get("spec", {}), f"gains file {p}")
    n = 7 if spec.weights.c_int > 0 else 6
    if K.size != n or not np.all(np.isfinite(K)):
        raise InputError(f"gains file {p}: K must be {n} finite numbers"
                         + (" (the integral gain last: weights.c_int > 0)" if n == 7 else "")
                         + f", got {data.get('K')!r}")
    return GainsFile(K=K, spec=spec, data=data)


__all__ = ["DesignSpec", "Design", "GainsFile", "build_generator", "run_design", "cached_design", "design_gain",
           "save_gains", "load_gains", "GAINS_KIND", "GAINS_VERSION"]
