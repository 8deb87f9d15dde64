"""Adapters from the rooms' own benchmark functions to the keys of ``ecopilot bench``."""

from __future__ import annotations


def bench_ident(quick: bool = False) -> dict:
    """Identification on the synthetic known system of issue 3 (600 s at 100 Hz, 7 outputs, AR(2)
    noise at 15 dB SNR), with SIPPY's OE on the same data in the same run (``--quick``: SIPPY on
    the first minute only, since it takes minutes on 600 s)."""
    from ..identification.bench import bench_identification

    out: dict = {}
    r = bench_identification(10.0, seed=0, sippy=not quick)
    out["ident_wall_s_600s_100hz"] = r["wall_s"]
    out["ident_pole_error_pct"] = r["pole_error_percent"]
    out["ident_zero_error_pct"] = r.get("zero_error_percent")
    s = r.get("sippy")
    if quick:
        short = bench_identification(1.0, seed=0, sippy=True)
        s = short.get("sippy")
        out["sippy_data_minutes"] = 1.0
        out["ident_wall_s_60s_100hz"] = short["wall_s"]
        out["ident_pole_error_pct_60s"] = short["pole_error_percent"]
    else:
        out["sippy_data_minutes"] = 10.0
    if s and "wall_s" in s:
        out["sippy_wall_s"] = s["wall_s"]
        out["sippy_pole_error_pct"] = s.get("pole_error_percent")
        base_wall = out["ident_wall_s_60s_100hz"] if quick else out["ident_wall_s_600s_100hz"]
        base_err = out["ident_pole_error_pct_60s"] if quick else out["ident_pole_error_pct"]
        out["sippy_time_ratio"] = s["wall_s"] / base_wall
        if s.get("pole_error_percent") is not None:
            out["sippy_error_ratio"] = s["pole_error_percent"] / max(base_err, 1e-12)
    elif s is not None:
        out["sippy_note"] = str(s.get("error") or s)
    return out


def bench_synthesis(quick: bool = False) -> dict:
    """H2/H-infinity synthesis with 10 starts, its H2 gap to the best of 50 starts, and Mm_i."""
    from ..assistance.bench import bench_design

    r = bench_design(starts=10, reference_starts=20 if quick else 50)
    return {
        "design_wall_s_10_starts": r["wall_s"],
        "design_h2_gap_pct": r["h2_gap_pct"],
        "design_mm_i": r["input_modulus_margin"],
        "design_reference_starts": 20 if quick else 50,
        "design_reference_wall_s": r.get("reference_wall_s"),
    }
