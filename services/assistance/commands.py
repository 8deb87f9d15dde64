"""``ecopilot design``, ``ecopilot schedule`` and ``ecopilot compare`` (the assistance room's commands)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..driver.params import DriverParams
from ..errors import InputError
from ..jsonio import json_safe

if TYPE_CHECKING:
    from .design import DesignSpec
from ..vehicle.params import VehicleParams, vehicle_set

# the design machinery (python-control, slycot) is imported when a command runs, not at CLI start-up



def _vehicle(text: str) -> VehicleParams:
    return VehicleParams.from_toml(text) if text.endswith(".toml") else vehicle_set(text)


def _driver(args: argparse.Namespace) -> DriverParams:
    if args.driver == "nominal":
        return DriverParams()
    if args.driver == "integral":
        if not (math.isfinite(args.driver_ki) and args.driver_ki > 0):
            raise InputError(f"--driver-ki must be > 0 for the integral driver, got {args.driver_ki!r}")
        return DriverParams(K_i=args.driver_ki)
    raise InputError(f"--driver must be 'nominal' or 'integral', got {args.driver!r}")


def spec_from_args(args: argparse.Namespace) -> DesignSpec:
    """The design spec of the common design options (a ``--design`` file, then explicit options)."""
    from .design import DesignSpec
    from .design_model import Weights

    spec = DesignSpec.from_toml(args.design) if getattr(args, "design", None) else DesignSpec()
    ch: dict[str, Any] = {}
    if args.weights:
        ch["weights"] = Weights.from_toml(args.weights)
    for name in ("speed", "mm_min", "starts", "seed", "alpha_ant", "alpha_comp", "preview", "ref_preview",
                 "model_order", "zeta_min"):
        v = getattr(args, name, None)
        if v is not None:
            ch[name] = v
    if getattr(args, "runtime_preview", False):
        ch["preview_in_design"] = False
    if getattr(args, "consistent", False):
        ch["consistent"] = True
    if getattr(args, "generator", None):
        ch["generator"] = args.generator
    if getattr(args, "model", None):
        ch["generator"] = "model"
        ch["model"] = args.model
    for name in ("speed", "alpha_ant", "alpha_comp", "preview", "mm_min"):
        if name in ch and not math.isfinite(float(ch[name])):
            raise InputError(f"--{name.replace('_', '-')} must be finite, got {ch[name]!r}")
    return spec.replace(**ch) if ch else spec


def add_design_arguments(p: argparse.ArgumentParser, with_speed: bool = True) -> None:
    if with_speed:
        p.add_argument("--speed", type=float, default=None, help="design speed [m/s] (default 18)")
    p.add_argument("--mm-min", type=float, default=None, help="required input modulus margin (default 0.5)")
    p.add_argument("--zeta-min", type=float, default=None, help="damping-ratio floor of the closed-loop poles")
    p.add_argument("--model", default=None, help="identified feedforward model file (the generator)")
    p.add_argument("--generator", default=None, choices=["exact", "model", "steady_state"],
                   help="generator: exact DVR model (default), identified model, steady state")
    p.add_argument("--model-order", type=int, default=None,
                   help="order of the default identified generator (--generator model without --model)")
    p.add_argument("--consistent", action="store_true", help="consistent references (psi_L, y_L, delta_d_dot)")
    p.add_argument("--preview", type=float, default=None, help="generator curvature preview [s] (default 0)")
    p.add_argument("--ref-preview", type=float, default=None,
                   help="reference curvature preview [s] (default: same as --preview)")
    p.add_argument("--runtime-preview", action="store_true",
                   help="design K without preview, apply the previews only at run time")
    p.add_argument("--weights", default=None, help="weights TOML (c1..c5, c_da, wind_scale, rho_filter_hz)")
    p.add_argument("--design", default=None, help="design TOML ([design] keys and a [weights] table)")
    p.add_argument("--starts", type=int, default=None, help="synthesis starts (default 10)")
    p.add_argument("--seed", type=int, default=None, help="seed of the random starts (default 0)")
    p.add_argument("--alpha-ant", type=float, default=None, help="alpha_ant (default 0.5)")
    p.add_argument("--alpha-comp", type=float, default=None, help="alpha_comp (default 0.5)")
    p.add_argument("--driver", default="nominal", help="driver of the design model: nominal | integral")
    p.add_argument("--driver-ki", type=float, default=0.5, help="integral gain of --driver integral [1/s]")
    p.add_argument("--vehicle", default="ls2n", help="parameter set ls2n|scaner or a TOML file")


def _design(args: argparse.Namespace) -> int:
    from .design import run_design, save_gains

    spec = spec_from_args(args)
    dp = _driver(args)
    vp = _vehicle(args.vehicle)
    d = run_design(spec, vp, dp)
    r = d.result
    out = {**r.as_dict(), "spec": spec.as_dict(), "driver": args.driver, "driver_K_i": dp.K_i,
           "generator": d.plant.generator.name, "plant_states": d.plant.n}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(json_safe(out), indent=2) + "\n")
    if args.gains:
        Path(args.gains).parent.mkdir(parents=True, exist_ok=True)
        save_gains(d, args.gains)
    print(f"K = {[round(float(k), 4) for k in r.K]}  ||T_zw||_2 = {r.h2_norm:.6g}  Mm_i = {r.input_modulus_margin:.4f}"
          f"  stable = {r.closed_loop_stable}  starts = {r.starts} ({r.accepted_starts} accepted)  {r.wall_s:.2f} s")
    return 0


def _schedule(args: argparse.Namespace) -> int:
    from .schedule import build_schedule

    spec = spec_from_args(args)
    speeds = [float(x) for x in args.speeds.split(",")]
    levels = [float(x) for x in args.levels.split(",")]
    sch = build_schedule(spec, speeds, levels, _vehicle(args.vehicle), _driver(args))
    sch.save(args.json)
    print(f"schedule: {len(speeds)} speeds x {len(levels)} levels, min Mm_i {sch.margin.min():.4f}, "
          f"{sch.wall_s:.1f} s -> {args.json}")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from .compare import run_compare

    if args.matrix:
        from .compare import run_matrix_compare

        res = run_matrix_compare(args.matrix, args.json, plots=args.plots, table_path=args.table,
                                 schedules_dir=args.schedules)
        print(res["table_markdown"], end="")
        return 0

    res = run_compare(track=args.track, json_path=args.json, plots=args.plots, readme_table=args.table,
                      seed=args.seed, remnant=args.remnant, quick=args.quick)
    print(res["table_markdown"])
    if res.get("ablation_table_markdown"):
        print()
        print(res["ablation_table_markdown"])
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("design", help="H2/H-infinity static output feedback design of the shared controller")
    add_design_arguments(p)
    p.add_argument("--json", required=True, help="result JSON (K, h2_norm, input_modulus_margin, ...)")
    p.add_argument("--gains", default=None, help="also write a gains file for simulate --gains")
    p.set_defaults(func=_design)

    s = subparsers.add_parser("schedule", help="gain schedule over speed and sharing level (one JSON file)")
    add_design_arguments(s, with_speed=False)
    s.add_argument("--speeds", default="10,15,20,25,30", help="comma-separated speeds [m/s]")
    s.add_argument("--levels", default="0.25,0.5,0.75", help="comma-separated sharing levels (alpha_ant = alpha_comp)")
    s.add_argument("--json", required=True, help="schedule file to write")
    s.set_defaults(func=_schedule)

    c = subparsers.add_parser("compare", help="the paper's results side by side (table, Fig. 9/10, trade-off chart)")
    c.add_argument("--track", default=str(Path(__file__).resolve().parents[3] / "shared/data/tracks/livic_satory.csv"),
                   help="track CSV (default ../shared/data/tracks/livic_satory.csv)")
    c.add_argument("--json", required=True, help="table as JSON")
    c.add_argument("--plots", default=None, help="directory for the figures")
    c.add_argument("--table", default=None, help="also write the markdown table to this file")
    c.add_argument("--remnant", type=float, default=0.2, help="driver remnant [N m rms] (default 0.2)")
    c.add_argument("--seed", type=int, default=1, help="remnant seed (default 1)")
    c.add_argument("--quick", action="store_true", help="fewer sweep points (for tests)")
    c.add_argument("--matrix", default=None, help="matrix mode: a tuning spec TOML (its scenario matrix, rig cap); "
                                                  "driver alone against shared_tuned and tuned in every cell")
    c.add_argument("--schedules", default=None, help="matrix mode: directory of tuned_<driver>.json "
                                                     "(default the shipped ones)")
    c.set_defaults(func=_compare)
