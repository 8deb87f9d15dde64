"""Synthesis benchmark for ``ecopilot bench`` (the benchmark engineer calls :func:`bench_design`)."""

from __future__ import annotations

import time

from ..driver.params import DriverParams
from .design_model import PAPER_WEIGHTS, Weights, design_plant
from .synthesis import synthesize


def bench_design(starts: int = 10, reference_starts: int = 50, seed: int = 0, driver: str = "integral",
                 weights: Weights | None = None, mm_min: float = 0.5) -> dict:
    """Time one synthesis with ``starts`` starts and compare its H2 cost with ``reference_starts``.

    The default case is the hard one: the integral driver with c4 = 30, c_da = -10, where the
    margin constraint is active (Mm_i = 0.5). Returns ``wall_s`` (the ``starts`` run),
    ``h2_norm``, ``h2_best_of_reference``, ``h2_gap_pct`` (relative excess over the best of
    the reference run, %, >= 0 up to rounding), ``input_modulus_margin``, ``reference_wall_s``.
    """
    dp = DriverParams(K_i=0.5) if driver == "integral" else DriverParams()
    w = weights if weights is not None else (Weights(c4=30.0, c_da=-10.0) if driver == "integral" else PAPER_WEIGHTS)
    plant = design_plant(dp=dp, weights=w)
    t0 = time.perf_counter()
    r = synthesize(plant, mm_min=mm_min, starts=starts, seed=seed, bounds=False)
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    ref = synthesize(plant, mm_min=mm_min, starts=reference_starts, seed=seed + 1, bounds=False)
    ref_wall = time.perf_counter() - t1
    best = min(ref.h2_norm, r.h2_norm)
    return {"starts": starts, "wall_s": wall, "h2_norm": r.h2_norm, "h2_best_of_reference": best,
            "reference_starts": reference_starts, "h2_gap_pct": 100.0 * (r.h2_norm - best) / best,
            "input_modulus_margin": r.input_modulus_margin, "accepted_starts": r.accepted_starts,
            "reference_wall_s": ref_wall, "driver": driver}


__all__ = ["bench_design"]
