"""``ecopilot simulate``: one in-process closed-loop run, indicators to JSON, signals to CSV."""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..jsonio import json_safe

# numpy, scipy and python-control are imported when a command runs, not when the CLI starts.


def _vehicle(text: str):
    from ..vehicle.params import VehicleParams, vehicle_set

    if text.endswith(".toml"):
        return VehicleParams.from_toml(text)
    return vehicle_set(text)


def _driver(args: argparse.Namespace):
    from ..driver.params import DriverParams

    base = DriverParams.from_toml(args.driver_params) if args.driver_params else DriverParams()
    changes: dict[str, Any] = {}
    if args.driver == "integral":
        changes["K_i"] = args.driver_ki
    elif args.driver != "nominal":
        raise InputError(f"driver must be 'nominal' or 'integral', got {args.driver!r}")
    if args.preview_time is not None:
        changes["preview_time"] = args.preview_time
    return base.replace(**changes) if changes else base


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The scenario options shared by ``simulate`` and the commands that run scenarios."""
    p.add_argument("--track", default="circuit", help="built-in track (straight, bend, circuit) or a CSV path")
    p.add_argument("--speed", type=float, default=18.0, help="longitudinal speed [m/s] (default 18)")
    p.add_argument("--dt", type=float, default=0.01, help="sample time [s] (default 0.01)")
    p.add_argument("--duration", type=float, default=None, help="simulated time [s] (default: the track once)")
    p.add_argument("--vehicle", default="ls2n", help="parameter set ls2n|scaner or a TOML file")
    p.add_argument("--driver", default="nominal", help="nominal | integral (adaptive driver)")
    p.add_argument("--driver-ki", type=float, default=0.5, help="integral gain of --driver integral [1/s]")
    p.add_argument("--driver-params", default=None, help="TOML file of driver parameters")
    p.add_argument("--preview-time", type=float, default=None, help="time ahead read for theta_far [s]")
    p.add_argument("--delay", default="pade", help="driver delay: pade | exact")
    p.add_argument("--scheme", default="monolithic", help="monolithic | cosim (as the distributed services)")
    p.add_argument("--assist", default="none", help="assistance law (none, shared, feedforward, feedback, ...)")
    p.add_argument("--alpha-ant", type=float, default=None,
                   help="law option alpha_ant, feedforward sharing level (default 0.5 for the laws that have it)")
    p.add_argument("--alpha-comp", type=float, default=None,
                   help="law option alpha_comp, design sharing level (default 0.5 for the laws that have it)")
    p.add_argument("--gains", default=None, help="law option gains: a gain file (a design or a schedule JSON)")
    p.add_argument("--model", default=None, help="law option model: feedforward model JSON (identified)")
    p.add_argument("--law-option", action="append", default=[], metavar="KEY=VALUE",
                   help="any other law option (services/laws.py), repeatable; an unknown key is an error")
    p.add_argument("--torque-cap", type=float, default=10.0, help="assistance torque bound [N m]")
    p.add_argument("--torque-slew", type=float, default=100.0, help="assistance torque rate bound [N m/s]")
    p.add_argument("--wind", type=float, default=0.0, help="constant side wind [N]")
    p.add_argument("--wind-start", type=float, default=0.0, help="wind starts at [s]")
    p.add_argument("--wind-end", type=float, default=math.inf, help="wind stops at [s]")
    p.add_argument("--remnant", type=float, default=0.0, help="driver remnant [N m rms] (1 Hz low-passed)")
    p.add_argument("--remnant-cutoff", type=float, default=1.0, help="remnant low-pass cut-off [Hz]")
    p.add_argument("--seed", type=int, default=0, help="remnant seed")


def law_options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The law options of the command line: ``--alpha-ant``, ``--alpha-comp`` (0.5 when not given
    and the law ``--assist`` has them), ``--gains``, ``--model`` and every ``--law-option KEY=VALUE``
    (a number if it reads as one). Checked against the law's record (:func:`services.laws.parse_law_options`)."""
    import dataclasses

    from ..laws import LAW_OPTIONS, check_law

    fields = {f.name for f in dataclasses.fields(LAW_OPTIONS[check_law(args.assist, "--assist")])}
    opts: dict[str, Any] = {k: 0.5 for k in ("alpha_ant", "alpha_comp") if k in fields}
    for text in args.law_option:
        key, eq, value = text.partition("=")
        if not eq or not key.strip():
            raise InputError(f"--law-option {text!r} must be KEY=VALUE")
        try:
            opts[key.strip()] = float(value)
        except ValueError:
            opts[key.strip()] = value
    opts.update({k: getattr(args, k) for k in ("alpha_ant", "alpha_comp", "gains", "model")
                 if getattr(args, k) is not None})
    return opts


def scenario_from_args(args: argparse.Namespace):
    """Build (and validate) a :class:`Scenario` from the options of :func:`add_scenario_arguments`."""
    import numpy as np

    from ..road.tracks import get_track
    from .core import Scenario
    from ..assistance.laws import make_law

    track = get_track(args.track)
    vehicle = _vehicle(args.vehicle)
    driver = _driver(args)
    if args.wind and not (math.isfinite(args.wind)):
        raise InputError(f"--wind must be finite, got {args.wind!r}")
    wind: Any = args.wind
    if args.wind and (args.wind_start > 0 or math.isfinite(args.wind_end)):
        w, a, b = float(args.wind), float(args.wind_start), float(args.wind_end)
        wind = lambda t: np.where((t >= a) & (t < b), w, 0.0)  # noqa: E731
    law = make_law(args.assist, f"--assist {args.assist} options", **law_options_from_args(args), speed=args.speed,
                   vehicle=vehicle, driver=driver, dt=args.dt)
    sc = Scenario(track=track, speed=args.speed, dt=args.dt, duration=args.duration, vehicle=vehicle,
                  driver=driver, assist=law, delay=args.delay, scheme=args.scheme,
                  torque_cap=args.torque_cap, torque_slew=args.torque_slew, wind=wind,
                  remnant_rms=args.remnant, remnant_cutoff_hz=args.remnant_cutoff, seed=args.seed)
    sc.validate()
    return sc



def write_csv(path: str | Path, signals: dict) -> None:
    """One column per signal, units in the header (``name [unit]``)."""
    import numpy as np

    from .signals import SIGNAL_UNITS

    names = list(signals)
    header = ",".join(f"{n} [{SIGNAL_UNITS.get(n, '1')}]" for n in names)
    data = np.column_stack([signals[n] for n in names])
    np.savetxt(path, data, delimiter=",", header=header, comments="", fmt="%.10g")


def _run(args: argparse.Namespace) -> int:
    from .core import simulate

    t0 = time.perf_counter()
    sc = scenario_from_args(args)
    result = simulate(sc)
    ind = result.indicators()
    out = {
        **ind,
        "sim_duration_s": float(result.steps * sc.dt),
        "steps": result.steps,
        "wall_s": result.wall_s,
        "realtime_factor": result.steps * sc.dt / result.wall_s if result.wall_s > 0 else None,
        "linear_fraction": result.linear_fraction,
        "track": sc.track.summary(),
        "scenario": {"speed": sc.speed, "dt": sc.dt, "assist": args.assist, **law_options_from_args(args),
                     "delay": sc.delay, "scheme": sc.scheme,
                     "driver": args.driver, "remnant_rms": sc.remnant_rms, "seed": sc.seed,
                     "torque_cap": sc.torque_cap, "torque_slew": sc.torque_slew},
        "notes": [] if args.assist != "none" else ["P_c is undefined (null) without assistance torque"],
    }
    out = json_safe(out)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    if args.csv:
        Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
        write_csv(args.csv, result.signals)
    keys = ("lateral_error_max_m", "lateral_error_mean_m", "lateral_error_std_m", "T_co", "T_res", "T_cont",
            "T_cont_deadband", "P_m", "P_c", "driver_torque_peak_Nm", "assist_torque_peak_Nm")
    print(f"{sc.track.name}: {result.steps} steps of {sc.dt} s at {sc.speed} m/s, assist {args.assist}, "
          f"{result.wall_s:.3f} s wall ({out['realtime_factor']:.0f}x real time)")
    for k in keys:
        v = out.get(k)
        print(f"  {k:32s} {'n/a' if v is None else f'{v:.4f}'}")
    if args.json:
        print(f"wrote {args.json} ({time.perf_counter() - t0:.2f} s)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run the in-process closed loop on a track",
                       description="Run vehicle + driver + assistance in-process; print and save the indicators.")
    add_scenario_arguments(p)
    p.add_argument("--json", default=None, help="write the indicators as JSON here")
    p.add_argument("--csv", default=None, help="write every signal as CSV here (units in the header)")
    p.set_defaults(func=_run)
    p.epilog = ("laws: none, shared, shared_tuned, feedforward, feedback, rajamani, tuned "
                "(services/assistance/laws.py; options typed in services/laws.py); an unknown name or option "
                "lists the valid ones")
