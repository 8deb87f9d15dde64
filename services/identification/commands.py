"""``ecopilot identify``: output-error identification of the feedforward from a CSV or MCAP file."""

from __future__ import annotations

import argparse
import json
import math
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


def _events(text: str | None) -> tuple[str, ...]:
    from .recording import OPENING_KINDS, POINT_KINDS

    if not text:
        return ()
    kinds = tuple(k.strip().upper() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in OPENING_KINDS + POINT_KINDS]
    if bad:
        raise InputError(f"--keep-events: unknown safety event kind(s) {', '.join(bad)}; known: "
                         f"{', '.join(OPENING_KINDS + POINT_KINDS)}")
    return kinds


def _number(name: str, v, lo: float = 0.0, strict: bool = False):
    import math

    if v is None:
        return None
    if not math.isfinite(v) or (v <= lo if strict else v < lo):
        raise InputError(f"{name}: must be a finite number {'>' if strict else '>='} {lo:g}, got {v!r}")
    return v


def run_identify(args: argparse.Namespace) -> int:
    from .recording import read_dataset
    from .modelfile import save_model
    from .oe import identify_dataset
    from .order import order_report
    from .dataset import assist_mode
    from .quality import data_gates, failed, model_gates

    t0 = time.perf_counter()
    prog = _Progress(not args.quiet)
    assist_mode(args.assist_torque)
    if not (0.0 < args.split <= 1.0):
        raise InputError(f"--split must be in (0, 1], got {args.split!r}")
    if not 1 <= args.order <= 6:
        raise InputError(f"--order: the denominator order must be in 1..6, got {args.order!r}")
    if args.trial and args.whole:
        raise InputError("--trial and --whole exclude each other")
    for name in ("start", "end"):
        v = getattr(args, name)
        if v is not None and not (v == v and abs(v) != float("inf")):
            raise InputError(f"--{name}: must be a finite number of seconds, got {v!r}")
    if args.start is not None and args.end is not None and not args.start < args.end:
        raise InputError(f"--start {args.start:g} s is not before --end {args.end:g} s")
    inputs = list(args.input) if isinstance(args.input, (list, tuple)) else [args.input]
    kw = {}
    if any(str(i).lower().endswith(".mcap") for i in inputs):
        kw = {"max_gap": _number("--max-gap", args.max_gap), "margin": _number("--margin", args.margin),
              "keep_events": _events(args.keep_events), "min_segment": _number("--min-segment", args.min_segment)}
    window = "trial" if args.trial else "all" if args.whole else "auto"
    if len(inputs) > 1:
        _same_trial(inputs)
    parts = [read_dataset(i, resample=args.resample, progress=prog, window=window, start=args.start, end=args.end,
                          rate=_number("--rate", args.rate, strict=True), assist=args.assist_torque, **(kw if str(i).lower().endswith(".mcap")
                                                                              else {})) for i in inputs]
    if len(parts) > 1:   # the parts of one trial: segments of one dataset, fitted jointly
        from .dataset import join_segments

        parts.sort(key=lambda d: float(d.t[0]))
        ds = join_segments(parts)
    else:
        ds = parts[0]
    outputs = args.outputs.split(",") if args.outputs else None
    names = [o for o in (outputs or ds.outputs) if o in ds.outputs]
    outs = {o: ds.outputs[o] for o in names}
    gates, e = data_gates(ds.curvature, outs, ds.dt, ds.segment_bounds, args.split, gamma=args.gamma)
    refused = failed(gates, "refuse")
    doc: dict = {"input": str(inputs[0]) if len(inputs) == 1 else [str(i) for i in inputs], "samples": ds.samples, "sample_time": ds.dt, "split": args.split,
                 "provenance": ds.provenance(), "data_gates": [g.as_dict() for g in gates]}
    if refused and not args.force:
        doc.update({"refused": True, "reasons": [g.reason for g in refused], "recommended": None})
        _write_json(args.json, doc)
        if not args.quiet:
            _head(ds)
        for g in refused:
            print(f"ecopilot identify: refused ({g.name}): {g.reason}", file=sys.stderr)
        print("ecopilot identify: no model and no order recommendation from these data "
              "(--force fits anyway, with these reasons as warnings)", file=sys.stderr)
        return 3
    model = identify_dataset(ds, order=args.order, split=args.split, outputs=outputs, starts=args.starts,
                             progress=prog)
    mg = model_gates(model)
    warnings = [g for g in failed(gates) + failed(mg)]
    doc.update(model.summary())
    doc.update({
        "fit_on": model.info.get("fit_on"),
        "pole_sd": model.pole_sd().tolist(),
        "nw_lag": model.info.get("nw_lag"),
        "identification_wall_s": model.info.get("wall_s"),
        "model_gates": [g.as_dict() for g in mg],
        "warnings": [g.reason for g in warnings],
        "refused": False, "forced": bool(refused),
    })
    if args.orders:
        rep = order_report(ds.curvature, outs, ds.dt, orders=_orders(args.orders), split=args.split,
                           starts=args.starts, progress=prog, segments=ds.segment_bounds,
                           refused=[g.reason for g in refused], inputs=dict(ds.inputs) or None)
        rep.pop("models")
        doc["order_report"] = rep
    if args.model:
        save_model(model, args.model)
        doc["model_file"] = str(args.model)
    if args.plots:
        from .plots import plot_bode, plot_etfe, plot_polezero, plot_residuals, plot_validation

        d = Path(args.plots)
        doc["plots"] = [str(plot_validation(model, ds.t, ds.curvature, ds.outputs, d / "validation.png", args.split,
                                            inputs=ds.inputs)),
                        str(plot_bode(model, d / "bode.png", etfe=e)),
                        str(plot_etfe(e, d / "etfe.png")) if e is not None else None,
                        str(plot_residuals(model, ds.curvature, ds.outputs, d / "residuals.png", inputs=ds.inputs)),
                        str(plot_polezero(model, d / "polezero.png"))]
        doc["plots"] = [x for x in doc["plots"] if x]
        prog("plots", 1.0)
    from .plots import residual_tests

    doc["residual_tests"] = residual_tests(model, ds.curvature, ds.outputs, inputs=ds.inputs)
    dep = [f"{o} {100 * r['cross_outside']:.0f} %" for o, r in doc["residual_tests"]["outputs"].items()
           if not r["independent"]]
    if dep:
        msg = ("residuals correlated with the prewhitened curvature (share of lags outside the 99 % bound, > 5 %): "
               + ", ".join(dep) + "; dynamics left unexplained at this order")
        doc["warnings"].append(msg)
        warnings.append(_Note("residuals", msg))
    doc["wall_s"] = time.perf_counter() - t0
    _write_json(args.json, doc)
    if not args.quiet:
        _head(ds, model, doc)
        for o in model.outputs:
            print(f"  {o:15s} FIT {model.fit[o]:6.1f} %   {model.zpk_string(o)}")
        sd = model.pole_sd()
        print("  poles [1/s] (+- 1 sd): " + ", ".join(
            (f"{p.real:.4g}" if abs(p.imag) < 1e-12 else f"{p.real:.4g}{p.imag:+.4g}j")
            + f" (+-{math.hypot(*sd[k]):.2g})" for k, p in enumerate(model.poles)))
        if model.extra_inputs:
            print(f"  inputs: {', '.join(model.inputs)} (the FIT with the measured {', '.join(model.extra_inputs)}; "
                  f"the model file's numerators are the curvature channel)")
        for g in warnings:
            print(f"  warning ({g.name}): {g.reason}")
        if args.orders:
            for r in doc["order_report"]["orders"]:
                flag = "" if r["eligible"] else "  [not eligible: " + r["gates_failed"][0]["name"] + "]"
                print(f"  order {r['order']}: mean FIT {r['mean_fit']:.1f} %  "
                      + " ".join(f"{k}={v:.1f}" for k, v in r["fit_percent"].items()) + flag)
            rec = doc["order_report"]["recommended"]
            print(f"  recommended order {rec}: {doc['order_report']['reason']}" if rec is not None
                  else f"  {doc['order_report']['reason']}")
    return 0


def _same_trial(inputs) -> None:
    """Several recordings must be the parts of one trial (the recorder room's rule,
    :func:`services.recorder.parts.check_same_trial`, also ``ecopilot metrics``'s)."""
    from ..recorder.parts import check_same_trial

    check_same_trial(inputs, "INPUT", "fitted jointly")


class _Note:
    def __init__(self, name: str, reason: str):
        self.name, self.reason = name, reason


def _head(ds, model=None, doc=None) -> None:
    if model is None:
        print(f"{ds.source}: {ds.samples} samples at {ds.dt:g} s in {len(ds.segments)} segment(s)")
    else:
        print(f"{ds.source}: {ds.samples} samples at {ds.dt:g} s in {len(ds.segments)} segment(s), order "
              f"{model.order}, FIT on {doc['fit_on']} data, {doc['wall_s']:.2f} s")
    for note in ds.notes:
        print(f"  note: {note}")


def _write_json(path, doc) -> None:
    if not path:
        return
    from .modelfile import _jsonable

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(_jsonable(doc), indent=1, allow_nan=False))


def add_assist_option(parser) -> None:
    """``--assist-torque`` of ``identify`` and ``study identify``: any value is parsed and checked
    by :func:`~services.identification.dataset.assist_mode` (one line naming the field and the value,
    not argparse's usage)."""
    from .dataset import ASSIST_MODES

    parser.add_argument("--assist-torque", default="auto", metavar="{" + ",".join(ASSIST_MODES) + "}",
                        help="the assistance torque at the wheel (assist/applied, or an assist_torque CSV column) "
                             "as a second input: auto (when it is not 0: an assisted trial; the curvature channel "
                             "is then the driver-vehicle-road loop without the assistance), input (always), "
                             "ignore (never)")


def register(subparsers) -> None:
    from .recording import IDENT_RATE_HZ, MAX_GAP_S, MIN_SEGMENT_S, SAFETY_MARGIN_S

    p = subparsers.add_parser("identify", help="identify the feedforward (curvature -> torque and states) "
                              "from a CSV or MCAP file", description=__doc__)
    p.add_argument("input", nargs="+",
                   help="data file (.csv with t, curvature, driver_torque, ... columns; or .mcap); several files "
                        "are the parts of one trial (recorder restarted): fitted jointly, one segment each")
    p.add_argument("--order", type=int, default=2, help="denominator order 1..6 (default 2)")
    p.add_argument("--json", help="write the results (JSON) here")
    p.add_argument("--model", help="write the versioned model file (JSON) here")
    p.add_argument("--plots", help="write validation, bode, etfe (with coherence), residuals and polezero PNGs "
                   "into this directory")
    p.add_argument("--split", type=float, default=0.7, help="identification fraction, the rest validates (0.7)")
    p.add_argument("--orders", help="also report FIT per order, e.g. 1-6, and a recommendation")
    p.add_argument("--outputs", help="comma-separated subset of outputs to identify")
    p.add_argument("--starts", type=int, default=6, help="optimisation starts (default 6)")
    p.add_argument("--gamma", type=int, default=30, help="ETFE Hamming lag window width (default 30)")
    p.add_argument("--resample", choices=("auto", "reject"), default="auto",
                   help="non-uniform sampling: resample linearly (auto, with a note) or reject")
    w = p.add_argument_group("window (recordings)")
    w.add_argument("--trial", action="store_true", help="the trial only: session/control START_TRIAL..STOP_TRIAL "
                   "(the default for files with a START_TRIAL; an error without one)")
    w.add_argument("--whole", action="store_true", help="the whole file, even if it has a START_TRIAL")
    w.add_argument("--start", type=float, help="window start [s of the session time base: vehicle/state sim_time]")
    w.add_argument("--end", type=float, help="window end [s]")
    w.add_argument("--max-gap", type=float, default=MAX_GAP_S,
                   help=f"longest gap interpolated linearly [s] (default {MAX_GAP_S:g}); longer ones split segments")
    w.add_argument("--margin", type=float, default=SAFETY_MARGIN_S,
                   help=f"excluded before and after each safety intervention [s] (default {SAFETY_MARGIN_S:g})")
    w.add_argument("--keep-events", help="comma-separated safety event kinds not to exclude (e.g. RATE_LIMIT)")
    w.add_argument("--min-segment", type=float, default=MIN_SEGMENT_S,
                   help=f"shortest segment kept [s] (default {MIN_SEGMENT_S:g})")
    add_assist_option(w)
    w.add_argument("--rate", type=float, default=IDENT_RATE_HZ,
                   help=f"identification rate [Hz]: faster data are decimated (anti-aliased) to it "
                   f"(default {IDENT_RATE_HZ:g})")
    p.add_argument("--force", action="store_true", help="fit even when a data gate refuses (reasons become warnings)")
    p.add_argument("--quiet", action="store_true", help="no progress or summary output")
    p.set_defaults(func=run_identify)
