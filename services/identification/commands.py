"""``ecopilot identify``: output-error identification of the feedforward from a CSV or MCAP file."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ..errors import InputError


class _Progress:
    """A one-line progress bar on stderr (plain stage lines when stderr is not a terminal)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.last = None

    def __call__(self, stage: str, frac: float) -> None:
        if not self.enabled:
            return
        if self.tty:
            n = int(round(30 * frac))
            sys.stderr.write(f"\r{stage:<11} [{'#' * n}{' ' * (30 - n)}] {100 * frac:5.1f} %")
            if frac >= 1.0:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif frac >= 1.0 and self.last != stage:
            print(f"identify: {stage} done", file=sys.stderr)
            self.last = stage


def _orders(text: str) -> list[int]:
    try:
        if "-" in text:
            a, b = text.split("-", 1)
            out = list(range(int(a), int(b) + 1))
        else:
            out = [int(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"--orders: expected a range like 1-6 or a list like 2,4,6, got {text!r}") from None
    bad = [n for n in out if not 1 <= n <= 6]
    if bad or not out:
        raise InputError(f"--orders: orders must be in 1..6, got {text!r}")
    return out


def run_identify(args: argparse.Namespace) -> int:
    from .dataset import read_dataset
    from .etfe import etfe
    from .modelfile import save_model
    from .oe import identify_dataset
    from .order import order_report

    t0 = time.perf_counter()
    prog = _Progress(not args.quiet)
    if not (0.0 < args.split <= 1.0):
        raise InputError(f"--split must be in (0, 1], got {args.split!r}")
    ds = read_dataset(args.input, resample=args.resample, progress=prog)
    outputs = args.outputs.split(",") if args.outputs else None
    model = identify_dataset(ds, order=args.order, split=args.split, outputs=outputs, starts=args.starts,
                             progress=prog)
    doc = model.summary()
    doc.update({
        "samples": ds.samples,
        "sample_time": ds.dt,
        "split": args.split,
        "fit_on": model.info.get("fit_on"),
        "pole_sd": model.pole_sd().tolist(),
        "nw_lag": model.info.get("nw_lag"),
        "provenance": ds.provenance(),
        "identification_wall_s": model.info.get("wall_s"),
    })
    if args.orders:
        rep = order_report(ds.curvature, {o: ds.outputs[o] for o in model.outputs}, ds.dt,
                           orders=_orders(args.orders), split=args.split, starts=args.starts, progress=prog)
        rep.pop("models")
        doc["order_report"] = rep
    if args.model:
        save_model(model, args.model)
        doc["model_file"] = str(args.model)
    if args.plots:
        from .plots import plot_bode, plot_etfe, plot_validation

        d = Path(args.plots)
        n_id = int(round(ds.samples * args.split))
        e = etfe(ds.curvature[:n_id], {o: ds.outputs[o][:n_id] for o in model.outputs}, ds.dt, gamma=args.gamma)
        doc["plots"] = [str(plot_validation(model, ds.t, ds.curvature, ds.outputs, d / "validation.png", args.split)),
                        str(plot_bode(model, d / "bode.png", etfe=e)),
                        str(plot_etfe(e, d / "etfe.png"))]
        prog("plots", 1.0)
    doc["wall_s"] = time.perf_counter() - t0
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        from .modelfile import _jsonable

        Path(args.json).write_text(json.dumps(_jsonable(doc), indent=1, allow_nan=False))
    if not args.quiet:
        print(f"{ds.source}: {ds.samples} samples at {ds.dt:g} s, order {model.order}, FIT on {doc['fit_on']} "
              f"data, {doc['wall_s']:.2f} s")
        for note in ds.notes:
            print(f"  note: {note}")
        for o in model.outputs:
            print(f"  {o:15s} FIT {model.fit[o]:6.1f} %   {model.zpk_string(o)}")
        if args.orders:
            for r in doc["order_report"]["orders"]:
                print(f"  order {r['order']}: mean FIT {r['mean_fit']:.1f} %  "
                      + " ".join(f"{k}={v:.1f}" for k, v in r["fit_percent"].items()))
            print(f"  recommended order {doc['order_report']['recommended']}: {doc['order_report']['reason']}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("identify", help="identify the feedforward (curvature -> torque and states) "
                              "from a CSV or MCAP file", description=__doc__)
    p.add_argument("input", help="data file (.csv with t, curvature, driver_torque, ... columns; or .mcap)")
    p.add_argument("--order", type=int, default=2, help="denominator order 1..6 (default 2)")
    p.add_argument("--json", help="write the results (JSON) here")
    p.add_argument("--model", help="write the versioned model file (JSON) here")
    p.add_argument("--plots", help="write validation.png, bode.png and etfe.png into this directory")
    p.add_argument("--split", type=float, default=0.7, help="identification fraction, the rest validates (0.7)")
    p.add_argument("--orders", help="also report FIT per order, e.g. 1-6, and a recommendation")
    p.add_argument("--outputs", help="comma-separated subset of outputs to identify")
    p.add_argument("--starts", type=int, default=6, help="optimisation starts (default 6)")
    p.add_argument("--gamma", type=int, default=30, help="ETFE Hamming lag window width (default 30)")
    p.add_argument("--resample", choices=("auto", "reject"), default="auto",
                   help="non-uniform sampling: resample linearly (auto, with a note) or reject")
    p.add_argument("--quiet", action="store_true", help="no progress or summary output")
    p.set_defaults(func=run_identify)
