"""Simulator speed: simulated seconds per wall second, against the sample-by-sample loop in the same run."""

from __future__ import annotations

import time
from pathlib import Path

from ..road.tracks import builtin_track, load_track
from ..simulation import Scenario, simulate

SHARED_LIVIC = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "tracks" / "livic_satory.csv"


def bench_track():
    """The LIVIC track from ../shared when present, else the built-in circuit."""
    if SHARED_LIVIC.is_file():
        return load_track(SHARED_LIVIC), str(SHARED_LIVIC)
    return builtin_track("circuit"), "builtin:circuit"


def _best_wall(sc: Scenario, repeats: int, force_steps: bool = False) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate(sc, force_steps=force_steps)
        best = min(best, time.perf_counter() - t0)
    return best


def bench_sim(quick: bool = False) -> dict:
    """Real-time factors at dt = 10 ms and 1 ms (driver alone, Pade, monolithic), the best of
    a few runs, and the same for the plain sample-by-sample loop as the in-run baseline."""
    track, source = bench_track()
    repeats = 3 if quick else 7
    out: dict = {"sim_track": source}
    for label, dt in (("dt10ms", 0.01), ("dt1ms", 0.001)):
        sc = Scenario(track=track, speed=18.0, dt=dt)
        simulated = sc.steps * dt
        fast = _best_wall(sc, repeats)
        step = _best_wall(sc, 1 if (quick or dt < 0.005) else 3, force_steps=True)
        out[f"sim_realtime_factor_{label}"] = simulated / fast
        out[f"sim_step_loop_realtime_factor_{label}"] = simulated / step
        out[f"sim_speedup_over_step_loop_{label}"] = step / fast
    return out
