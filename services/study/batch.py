"""Batch re-identification of the catalogue: one job per recording, a process pool over the cores.

For each recording of status ``ok`` (or ``duplicate``: skipped, said so) the worker

1. reads the trial as ``ecopilot identify`` reads it: one reader,
   :func:`services.identification.recording.read_recording` (:func:`parts_dataset`): the trial
   window (START_TRIAL .. STOP_TRIAL, the catalogue's ``trial_start_ns`` / ``trial_end_ns``), the
   applied assistance torque as a second input (``--assist-torque auto|input|ignore``), the
   safety interventions excluded with their margin, short gaps interpolated and long ones
   segmented, decimation to the identification rate; the quality row says which inputs and which
   exclusions (``inputs``, ``excluded``, ``assist_torque``);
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
where it stopped (a recording already identified with the same orders and ``--assist-torque`` is
skipped); every failure is a row with its reason. This module is the adapter to the identification
room: only :func:`parts_dataset`, :func:`loop_arrays` and :func:`fit` touch its API. The indicators
are computed on the loop signals of the trial window (:func:`loop_arrays`, at the recorded rate).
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


#: The loop signals of the indicators: topic suffix -> fields (``assist/applied`` read when present).
LOOP_FIELDS = {
    "vehicle/state": ["step", "lateral_offset_cg", "steering_angle"],
    "driver/input": ["torque"],
    "assist/applied": ["step", "torque"],
}


def parts_dataset(parts: list[dict], assist: str = "auto"):
    """The identification Dataset of a trial, read as ``ecopilot identify`` reads it.

    Each part through :func:`services.identification.recording.read_recording` (its trial window:
    START_TRIAL..STOP_TRIAL, a later part from its start to its STOP_TRIAL, a file without markers
    whole, as the catalogue's ``trial_start_ns``/``trial_end_ns``; the assistance torque as an input,
    the safety exclusions, gaps and decimation of that reader), the parts of a trial recorded in
    several files (recorder restarted) as the segments of one dataset
    (:func:`services.identification.dataset.join_segments`: one model, one initial state per segment).

    Parameters
    ----------
    parts : list of dict
        ``{"abs_path", "path", ...}`` each, in part order.
    assist : {"auto", "input", "ignore"}, default "auto"
        ``--assist-torque``: the applied assistance torque as a second input.

    Returns
    -------
    Dataset
    """
    from ..identification.dataset import join_segments
    from ..identification.recording import read_recording

    got = [read_recording(p["abs_path"], window="auto", assist=assist) for p in parts]
    if len(got) == 1:
        return got[0]
    return join_segments(got, source=" + ".join(p["path"] for p in parts))


def loop_arrays(parts: list[dict]) -> dict[str, dict[str, np.ndarray]]:
    """The :data:`LOOP_FIELDS` of each part's trial window (log time in ``[start_ns, end_ns]``), the
    parts concatenated in order; read by the identification room's column reader
    (:func:`services.identification.recording.read_columns`). ``step`` as int64."""
    from ..identification.recording import read_columns
    from ..recorder.reader import topics

    got = []
    for p in parts:
        have = topics(p["abs_path"])
        wanted = {s: f for s, f in LOOP_FIELDS.items()
                  if s != "assist/applied" or any(t.endswith("/" + s) and n > 0 for t, n in have.items())}
        cols = read_columns(p["abs_path"], wanted)
        a, b = p.get("start_ns"), p.get("end_ns")
        win = {}
        for s, c in cols.items():
            lt = c["log_time"]
            sel = np.ones(lt.size, bool)
            if a is not None:
                sel &= lt >= a
            if b is not None:
                sel &= lt <= b
            win[s] = {k: v[sel].astype(np.int64) if k in ("log_time", "step") else v[sel] for k, v in c.items()}
        got.append(win)
    return {s: {k: np.concatenate([g[s][k] for g in got]) for k in got[0][s]}
            for s in got[0] if all(s in g for g in got)}


class NoOrder(InputError):
    """No order of the report passes the quality gates (the recording is rejected, with the reason)."""


def fit(ds, orders: list[int], starts: int = 4):
    """``(order report without models, model of the recommended order with covariance)``, the
    further inputs of ``ds`` (the assistance torque) inputs of every fit, as ``ecopilot identify``
    fits them."""
    from ..identification.oe import identify_dataset
    from ..identification.order import order_report

    split = 0.7
    rep = order_report(ds.curvature, dict(ds.outputs), ds.dt, orders=orders, split=split, starts=starts,
                       segments=ds.segment_bounds, inputs=dict(ds.inputs) or None)
    rep.pop("models")
    if rep["recommended"] is None:   # no order passes the identification room's model gates
        raise NoOrder(f"no order recommended: {rep.get('reason')}")
    model = identify_dataset(ds, order=rep["recommended"], split=split, starts=starts)
    return rep, model


def _excluded(ds) -> list[str]:
    """Kinds of the safety intervals the reader excluded from ``ds`` (every part's), sorted."""
    wins = [pt["window"] for pt in ds.window["parts"]] if "parts" in ds.window else [ds.window]
    return sorted(e["kind"] for w in wins for e in w.get("excluded", []))


def _last_by_step(steps: np.ndarray, *cols: np.ndarray):
    o = np.argsort(steps, kind="stable")
    st = steps[o]
    last = np.ones(st.size, bool)
    last[:-1] = st[1:] != st[:-1]
    return (st[last],) + tuple(c[o][last] for c in cols)


def _indicators(path: str, arrays: dict) -> dict[str, float]:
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
        q["assist_torque"] = job.get("assist", "auto")
        ds = parts_dataset(parts, q["assist_torque"])
        q["inputs"] = sorted(ds.inputs)
        q["excluded"] = _excluded(ds)
        q["window_s"] = float(sum(b - a for a, b in ds.segments))   # the data kept: segments, without holes
        q["samples"] = ds.samples
        q["segments"] = len(ds.segments)
        q["curvature_std"] = float(np.std(ds.curvature))
        q["gap_ratio"] = (float(sum(p.get("gaps") or 0 for p in parts))
                          / max(1, int(sum(p.get("messages") or 0 for p in parts) or 1)))
        q["stopped"] = bool(job.get("stopped"))
        q["assisted"] = bool(job.get("assistance"))
        try:
            out["indicators"] = _indicators(job["abs_path"], loop_arrays(parts))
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
                       assist: str = "auto", echo: Callable[[str], None] | None = None) -> dict:
    """Identify every recording of the catalogue not yet identified with ``orders`` and ``assist``
    (``--assist-torque``: a recording identified with another choice, or before the choice was
    recorded, is identified again)."""
    from ..identification.dataset import assist_mode
    from .catalog import connect

    if isinstance(jobs, bool) or not isinstance(jobs, int) or not 1 <= jobs <= 64:
        raise InputError(f"--jobs {jobs!r} must be an integer in 1..64")
    assist_mode(assist)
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
        path, sha, a, b, gaps, msgs, stopped, assisted, part = grp[0][:9]
        parts = [{"path": r[0], "abs_path": str(root / r[0]), "sha256": r[1], "start_ns": r[2], "end_ns": r[3],
                  "gaps": r[4], "messages": r[5], "part": r[10]} for r in grp]
        st, q = done.get(sha, (None, {}))
        same_parts = len(grp) == 1 or q.get("parts_sha256") == [p["sha256"] for p in parts]
        same = same_parts and q.get("assist_torque") == assist
        if st is not None and same and (st == "ok" or not retry_failed):
            skipped += 1
            continue
        todo.append({"path": path, "abs_path": str(root / path), "sha256": sha, "start_ns": a, "end_ns": b,
                     "gaps": gaps, "messages": msgs, "stopped": grp[-1][6], "assistance": assisted,
                     "orders": order_list, "models_dir": str(mdir / (part or "unknown")), "db": str(db),
                     "starts": starts, "assist": assist, **({"parts": parts} if len(parts) > 1 else {})})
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
    return {"orders": key, "assist_torque": assist, "jobs": jobs, "identified": n, "skipped_already_done": skipped, "by_status": results,
            "wall_s": wall, "recordings_per_s": n / wall if n and wall > 0 else None}


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
