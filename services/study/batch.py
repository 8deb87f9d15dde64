"""Batch re-identification of the catalogue: one job per recording, a process pool over the cores.

For each recording of status ``ok`` (or ``duplicate``: skipped, said so) the worker

1. reads the trial window (START_TRIAL .. STOP_TRIAL, the catalogue's ``trial_start_ns`` /
   ``trial_end_ns``) of ``road/preview``, ``driver/input`` and ``vehicle/state`` through
   :mod:`services.recorder.reader`, on the ``header.sim_time`` base, interpolated onto the
   ``vehicle/state`` times, as a :class:`services.identification.dataset.Dataset`
   (:func:`from_arrays`, uniform sampling checked there);
2. applies the quality gates (:data:`GATES`): window long enough, input exciting, few sequence
   gaps, the trial stopped (a flag, not a failure);
3. fits every order of ``--orders`` (:func:`services.identification.order.order_report`), refits the
   recommended order with its covariance (:func:`services.identification.oe.identify`), rejects a
   model whose mean validation FIT is under ``GATES["min_fit_percent"]``, and writes the model file
   (:func:`services.identification.modelfile.save_model`) with its provenance (recording, SHA-256,
   window, orders, software version);
4. computes the trial's indicators (:func:`services.metrics.indicators.run_indicators`: the paper's
   section 5.2, plus SDLP and the steering reversal rate) on the same window.

A trial recorded in several parts (a recorder restarted mid-trial: the catalogue's ``trial_key``
shared, parts numbered) is one job: each part's window becomes a segment of one dataset
(:func:`parts_dataset`), fitted jointly (one model, one initial state per segment); the result is
stored on part 1 (``quality.parts``, ``parts_sha256``, ``segments``), the later parts as ``joined``.

The parent writes each result into the catalogue as it arrives, so a run that is stopped resumes
where it stopped (a recording already identified with the same orders is skipped); every failure is
a row with its reason. This module is the adapter to the identification room: only
:func:`window_dataset` and :func:`fit` touch its API.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import InputError
from ..identification.dataset import OUTPUT_NAMES

GATES = {"min_window_s": 20.0, "min_curvature_std": 1e-5, "max_gap_ratio": 0.05, "min_fit_percent": 30.0}


def parse_orders(text: str) -> list[int]:
    try:
        if "-" in text:
            a, b = (int(x) for x in text.split("-", 1))
            orders = list(range(a, b + 1))
        else:
            orders = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"--orders {text!r}: give a range like 2-6 or a list like 2,4") from None
    if not orders or any(not 1 <= n <= 6 for n in orders):
        raise InputError(f"--orders {text!r}: orders must be in 1..6")
    return orders


#: topic suffix -> fields read (one pass over the trial window, time-bounded)
FIELDS = {
    "vehicle/state": ("step", *OUTPUT_NAMES[1:], "lateral_offset_cg"),
    "road/preview": ("curvature",),
    "driver/input": ("torque",),
    "assist/applied": ("step", "torque"),
}


def read_window(path: str | Path, start_ns: int | None, end_ns: int | None) -> dict[str, dict[str, np.ndarray]]:
    """The fields of :data:`FIELDS` (and ``header.sim_time``, ``log_time``) of the messages with log time
    in ``[start_ns, end_ns]``, in one pass (the recorder room's reader, chunks outside the window
    skipped). Raises InputError naming a missing topic."""
    from ..recorder.reader import check_recording, iter_raw, message_classes, topics

    p = check_recording(path)
    have = topics(p)
    full = {}
    for suffix in FIELDS:
        m = [t for t in have if t.endswith("/" + suffix) and not t.endswith("/raw")]
        if len(m) != 1:
            if suffix == "assist/applied":
                continue
            raise InputError(f"{p}: {suffix} is {'missing' if not m else 'on several rigs'} "
                             f"(has {', '.join(sorted(have)) or 'none'})")
        full[m[0]] = suffix
    classes = message_classes()
    cols: dict[str, dict[str, list]] = {s: {f: [] for f in FIELDS[s] + ("header.sim_time", "log_time")}
                                        for s in full.values()}
    with open(p, "rb") as f:
        for schema, channel, msg in iter_raw(p, f, list(full), start_ns, None if end_ns is None else end_ns + 1):
            suffix = full[channel.topic]
            m = classes[schema.name].FromString(msg.data)
            c = cols[suffix]
            c["log_time"].append(msg.log_time)
            c["header.sim_time"].append(m.header.sim_time)
            for fld in FIELDS[suffix]:
                c[fld].append(getattr(m, fld))
    out = {s: {k: np.asarray(v, np.int64 if k in ("log_time", "step") else float) for k, v in c.items()}
           for s, c in cols.items()}
    for s in ("vehicle/state", "road/preview", "driver/input"):
        n = out[s]["log_time"].size
        if n < 2:
            raise InputError(f"{p}: {s} has {n} message(s) in the trial window")
    return out


def window_dataset(path: str | Path, start_ns: int | None, end_ns: int | None):
    """The identification Dataset of one trial window; returns ``(dataset, arrays)``."""
    from ..identification.dataset import sha256_file, from_arrays

    arrays = read_window(path, start_ns, end_ns)
    base = arrays["vehicle/state"]
    t = np.asarray(base["header.sim_time"], float)
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t = t[keep]

    def col(a: dict, fld: str) -> np.ndarray:
        tc = np.asarray(a["header.sim_time"], float)
        o = np.argsort(tc, kind="stable")
        tc, v = tc[o], np.asarray(a[fld], float)[o]
        k = np.concatenate([[True], np.diff(tc) > 0])
        return np.interp(t, tc[k], v[k])

    u = col(arrays["road/preview"], "curvature")
    outs = {"driver_torque": col(arrays["driver/input"], "torque")}
    for o in OUTPUT_NAMES[1:]:
        outs[o] = col(base, o)
    ds = from_arrays(t, u, outs, source=str(path), sha256=sha256_file(Path(path)),
                     notes=["trial window read by services.study.batch"])
    return ds, arrays


def parts_dataset(parts: list[dict]):
    """The Dataset of a trial recorded in several parts (recorder restarted mid-trial): each part's
    window (:func:`window_dataset`) as the segments of one dataset
    (:func:`services.identification.dataset.join_segments`: one model, one initial state per
    segment); returns ``(dataset, arrays)`` with each topic's fields concatenated in part order.

    ``parts``: ``{"abs_path", "path", "start_ns", "end_ns"}`` each, in part order.
    """
    from ..identification.dataset import join_segments

    got = [window_dataset(p["abs_path"], p["start_ns"], p["end_ns"]) for p in parts]
    if len(got) == 1:
        return got[0]
    ds = join_segments([g[0] for g in got], source=" + ".join(p["path"] for p in parts))
    arrays = {s: {k: np.concatenate([a[s][k] for _d, a in got]) for k in got[0][1][s]}
              for s in got[0][1] if all(s in a for _d, a in got)}
    return ds, arrays


class NoOrder(InputError):
    """No order of the report passes the quality gates (the recording is rejected, with the reason)."""


def fit(ds, orders: list[int], starts: int = 4):
    """``(order report without models, model of the recommended order with covariance)``."""
    from ..identification.oe import identify
    from ..identification.order import order_report

    split = 0.7
    outs = {o: ds.outputs[o] for o in ds.outputs}
    seg = ds.segment_bounds if ds.segment_bounds.size > 2 else None   # the parts of a trial: fitted jointly
    rep = order_report(ds.curvature, outs, ds.dt, orders=orders, split=split, starts=starts, segments=seg)
    rep.pop("models")
    if rep["recommended"] is None:   # no order passes the identification room's model gates
        raise NoOrder(f"no order recommended: {rep.get('reason')}")
    model = identify(ds.curvature, outs, ds.dt, order=rep["recommended"], split=split, starts=starts,
                     provenance=ds.provenance(), segments=seg)
    return rep, model


def _last_by_step(steps: np.ndarray, *cols: np.ndarray):
    o = np.argsort(steps, kind="stable")
    st = steps[o]
    last = np.ones(st.size, bool)
    last[:-1] = st[1:] != st[:-1]
    return (st[last],) + tuple(c[o][last] for c in cols)


def _indicators(path: str, arrays: dict, start_ns, end_ns) -> dict[str, float]:
    """Indicators of the trial window, the loop aligned by step as ``services.metrics.recording.loop_signals``
    aligns it (state and applied carry ``step``; the driver input's step is ``round(sim_time / dt)``)."""
    from ..metrics.indicators import run_indicators

    st, dr, ap = arrays["vehicle/state"], arrays["driver/input"], arrays.get("assist/applied")
    if ap is None or ap["step"].size < 10:
        raise InputError(f"{path}: no assist/applied messages in the trial window")
    s_step, s_t, y, delta = _last_by_step(st["step"], st["header.sim_time"], st["lateral_offset_cg"],
                                          st["steering_angle"])
    dt = float(np.median(np.diff(s_t) / np.maximum(np.diff(s_step), 1)))
    if not dt > 0:
        raise InputError(f"{path}: cannot infer the step dt from sim_time")
    d_step, d_tq = _last_by_step(np.rint(dr["header.sim_time"] / dt).astype(np.int64), dr["torque"])
    a_step, a_tq = _last_by_step(ap["step"], ap["torque"])
    common = np.intersect1d(np.intersect1d(s_step, d_step), a_step)
    if common.size < 10:
        raise InputError(f"{path}: fewer than 10 loop steps in the trial window")

    def pick(steps, vals):
        return vals[np.searchsorted(steps, common)]

    sig = {"lateral_offset_cg": pick(s_step, y), "steering_angle": pick(s_step, delta),
           "driver_torque": pick(d_step, d_tq), "assist_torque": pick(a_step, a_tq)}
    ind = run_indicators(sig, dt)
    ind["SDLP_m"] = ind["lateral_error_std_m"]
    ind["duration_s"] = float(common.size * dt)
    return {k: float(v) for k, v in ind.items() if isinstance(v, (int, float))}


def identify_job(job: dict) -> dict:
    """Worker: one recording (see the module doc). Never raises: failures are results."""
    from services import __version__
    from ..identification.modelfile import save_model

    t0 = time.perf_counter()
    out: dict[str, Any] = {"sha256": job["sha256"], "path": job["path"], "status": "failed", "reason": None,
                           "quality": {}, "indicators": {}}
    try:
        q = out["quality"]
        parts = job.get("parts") or [job]
        if len(parts) > 1:
            q["parts"] = [p["path"] for p in parts]
            q["parts_sha256"] = [p["sha256"] for p in parts]
        ds, arrays = parts_dataset(parts)
        q["window_s"] = float(sum(b - a for a, b in ds.segments))   # the parts' windows, without the holes
        q["samples"] = ds.samples
        q["segments"] = len(ds.segments)
        q["curvature_std"] = float(np.std(ds.curvature))
        q["gap_ratio"] = (float(sum(p.get("gaps") or 0 for p in parts))
                          / max(1, int(sum(p.get("messages") or 0 for p in parts) or 1)))
        q["stopped"] = bool(job.get("stopped"))
        q["assisted"] = bool(job.get("assistance"))
        try:
            out["indicators"] = _indicators(job["abs_path"], arrays, job["start_ns"], job["end_ns"])
        except InputError as exc:
            q["indicators_error"] = str(exc)
        if q["window_s"] < GATES["min_window_s"]:
            raise InputError(f"trial window {q['window_s']:.1f} s is shorter than {GATES['min_window_s']:g} s")
        if q["curvature_std"] < GATES["min_curvature_std"]:
            raise InputError(f"curvature std {q['curvature_std']:.2e} 1/m: the input does not excite the driver")
        if q["gap_ratio"] > GATES["max_gap_ratio"]:
            raise InputError(f"sequence gaps {q['gap_ratio']:.1%} of the messages (> {GATES['max_gap_ratio']:.0%})")
        rep, model = fit(ds, job["orders"], job.get("starts", 4))   # NoOrder: rejected, below
        mean_fit = float(np.nanmean(list(model.fit.values())))
        out.update(order_report=rep, order_used=model.order, recommended_order=rep["recommended"],
                   mean_fit=mean_fit, fit=dict(model.fit), samples=ds.samples)
        out["poles"] = [[float(p.real), float(p.imag)] for p in model.poles]
        zeros, gains, dcs = {}, {}, {}
        for o in model.outputs:
            z, _p, k = model.zpk(o)
            zeros[o] = [[float(v.real), float(v.imag)] for v in z]
            gains[o] = float(k)
            dcs[o] = float(model.dc_gain(o))
        out.update(zeros=zeros, gains=gains, dc_gains=dcs)
        if mean_fit < GATES["min_fit_percent"]:
            out.update(status="rejected", reason=f"mean validation FIT {mean_fit:.1f} % < "
                                                 f"{GATES['min_fit_percent']:g} %")
        else:
            model.provenance = {**model.provenance, "recording": job["path"], "window_ns": [job["start_ns"],
                                job["end_ns"]], "orders": job["orders"], "catalogue": job["db"],
                                "software_version": __version__, "by": "ecopilot study identify"}
            if len(parts) > 1:
                model.provenance["parts"] = [{"recording": p["path"], "sha256": p["sha256"],
                                              "window_ns": [p["start_ns"], p["end_ns"]]} for p in parts]
            mp = Path(job["models_dir"]) / (Path(job["path"]).stem + f".o{''.join(map(str, job['orders']))}.model.json")
            save_model(model, mp)
            out.update(status="ok", model_path=str(mp))
    except NoOrder as exc:
        out.update(status="rejected", reason=str(exc))
    except InputError as exc:
        out["reason"] = str(exc)
    except Exception as exc:   # a numerical failure of one recording is that recording's result
        out["reason"] = f"{type(exc).__name__}: {str(exc)[:200]}"
    out["wall_s"] = time.perf_counter() - t0
    return out


def _store(con, r: dict, orders_key: str) -> None:
    con.execute("DELETE FROM identifications WHERE sha256 = ? AND orders = ?", [r["sha256"], orders_key])
    j = lambda k: json.dumps(r[k]) if r.get(k) is not None else None  # noqa: E731
    con.execute("INSERT INTO identifications VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, now())",
                [r["sha256"], orders_key, r["status"], r.get("reason"), r.get("order_used"),
                 r.get("recommended_order"), r.get("mean_fit"), j("fit"), j("poles"), j("zeros"), j("gains"),
                 j("dc_gains"), j("order_report"), json.dumps(r.get("quality") or {}), r.get("model_path"),
                 r.get("samples"), r.get("wall_s")])
    con.execute("DELETE FROM indicators WHERE sha256 = ?", [r["sha256"]])
    ind = {k: v for k, v in (r.get("indicators") or {}).items() if v is not None and math.isfinite(v)}
    if ind:
        con.executemany("INSERT INTO indicators VALUES (?, ?, ?)", [[r["sha256"], k, v] for k, v in ind.items()])


def identify_catalogue(db: str | Path, *, orders: str = "2-6", jobs: int = 1, models_dir: str | Path | None = None,
                       retry_failed: bool = False, limit: int | None = None, starts: int = 4,
                       echo: Callable[[str], None] | None = None) -> dict:
    """Identify every recording of the catalogue not yet identified with ``orders``."""
    from .catalog import connect

    if isinstance(jobs, bool) or not isinstance(jobs, int) or not 1 <= jobs <= 64:
        raise InputError(f"--jobs {jobs!r} must be an integer in 1..64")
    order_list = parse_orders(orders)
    key = ",".join(map(str, order_list))
    con = connect(db)
    root_row = con.execute("SELECT value FROM catalogue_info WHERE key = 'root'").fetchone()
    if root_row is None:
        con.close()
        raise InputError(f"--db {db}: empty catalogue (run `ecopilot study index DIR --db {db}` first)")
    root = Path(root_row[0])
    mdir = Path(models_dir) if models_dir else root / "models"
    done = {r[0]: (r[1], json.loads(r[2] or "{}")) for r in con.execute(
        "SELECT sha256, status, quality_json FROM identifications WHERE orders = ?", [key]).fetchall()}
    rows = con.execute("SELECT path, sha256, trial_start_ns, trial_end_ns, gaps, messages, stopped, assistance, "
                       "participant, trial_key, coalesce(part, 1) FROM recordings WHERE status = 'ok' "
                       "ORDER BY path").fetchall()
    groups: dict[Any, list] = {}
    for r in rows:   # the parts of one trial (same trial_key, duplicates excluded) are one job
        groups.setdefault(r[9] if r[9] is not None else ("file", r[0]), []).append(r)
    todo = []
    skipped = 0
    for grp in sorted(groups.values(), key=lambda g: min(r[0] for r in g)):
        grp.sort(key=lambda r: (r[10], r[2] if r[2] is not None else 0, r[0]))
        path, sha, a, b, gaps, msgs, stopped, assist, part = grp[0][:9]
        parts = [{"path": r[0], "abs_path": str(root / r[0]), "sha256": r[1], "start_ns": r[2], "end_ns": r[3],
                  "gaps": r[4], "messages": r[5], "part": r[10]} for r in grp]
        st, q = done.get(sha, (None, {}))
        same_parts = len(grp) == 1 or q.get("parts_sha256") == [p["sha256"] for p in parts]
        if st is not None and same_parts and (st == "ok" or not retry_failed):
            skipped += 1
            continue
        todo.append({"path": path, "abs_path": str(root / path), "sha256": sha, "start_ns": a, "end_ns": b,
                     "gaps": gaps, "messages": msgs, "stopped": grp[-1][6], "assistance": assist,
                     "orders": order_list, "models_dir": str(mdir / (part or "unknown")), "db": str(db),
                     "starts": starts, **({"parts": parts} if len(parts) > 1 else {})})
    if limit is not None:
        todo = todo[:limit]
    t0 = time.perf_counter()
    results: dict[str, int] = {}
    n = len(todo)

    def progress(k: int, r: dict) -> None:
        el = time.perf_counter() - t0
        eta = el / k * (n - k)
        if echo:
            echo(f"[{k}/{n}] {r['path']}: {r['status']}" + (f" ({r['reason']})" if r.get("reason") else
                                                          f" order {r.get('order_used')} FIT {r.get('mean_fit', 0):.1f} %")
                 + f"  elapsed {el:.1f} s, ETA {eta:.1f} s")

    def _store_all(r: dict) -> None:
        _store(con, r, key)
        parts = r.get("quality", {}).get("parts") or []
        for path, sha in zip(parts[1:], r["quality"].get("parts_sha256", [])[1:]):   # the later parts
            _store(con, {"sha256": sha, "path": path, "status": "joined", "quality": {"joined_to": r["sha256"]},
                         "reason": f"part of the trial of {r['path']}: identified jointly with it "
                                   f"({len(parts)} parts, {r['status']})"}, key)

    if jobs == 1 or n <= 1:
        for k, job in enumerate(todo, 1):
            r = identify_job(job)
            _store_all(r)
            results[r["status"]] = results.get(r["status"], 0) + 1
            progress(k, r)
    else:
        import multiprocessing as mp

        env_threads = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        for v in env_threads:
            os.environ[v] = "1"   # one BLAS thread per worker: the pool is the parallelism
        try:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
                futs = [ex.submit(identify_job, job) for job in todo]
                for k, f in enumerate(as_completed(futs), 1):
                    r = f.result()
                    _store_all(r)
                    results[r["status"]] = results.get(r["status"], 0) + 1
                    progress(k, r)
        finally:
            for v, old in env_threads.items():
                if old is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = old
    wall = time.perf_counter() - t0
    con.close()
    return {"orders": key, "jobs": jobs, "identified": n, "skipped_already_done": skipped, "by_status": results,
            "wall_s": wall, "recordings_per_s": n / wall if n and wall > 0 else None}


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
