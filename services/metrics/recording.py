"""Loop signals and bookkeeping of a recording (reads MCAP through :mod:`services.recorder.reader`).

:func:`loop_signals` aligns ``vehicle/state``, ``driver/input`` and ``assist/applied`` by step
(state and applied carry ``step``; the driver input's step is ``round(sim_time / dt)``); a step
re-published by the vehicle appears once. :func:`recording_report` adds message counts per
topic, sequence gaps per (topic, sender), raw (undecodable) payloads and service restarts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def _by_step(steps: np.ndarray, *cols: np.ndarray) -> tuple[np.ndarray, ...]:
    """Keep the last sample of each step, sorted by step."""
    order = np.argsort(steps, kind="stable")
    s = steps[order]
    last = np.ones(s.size, bool)
    last[:-1] = s[1:] != s[:-1]
    return (s[last],) + tuple(c[order][last] for c in cols)


def loop_signals(path: str | Path, dt: float | None = None) -> dict[str, np.ndarray]:
    """Per-step signals of the loop recorded in ``path``.

    Returns
    -------
    dict with ``step`` (N,), ``t`` [s], ``lateral_offset_cg`` [m], ``steering_angle`` [rad],
    ``driver_torque`` [N m], ``assist_torque`` [N m] (applied), ``assist_command`` [N m] and ``dt``
    (0-d array) over the steps present on all three topics.

    Raises
    ------
    InputError
        If the recording lacks a loop topic or has no common step.
    """
    from ..recorder.reader import RecordingError, check_recording, topic_arrays

    check_recording(path)   # torn / in-progress / not MCAP: the reader's one-line error, unchanged
    try:
        st = topic_arrays(path, "vehicle/state", ["step", "header.sim_time", "lateral_offset_cg", "steering_angle"])
        dr = topic_arrays(path, "driver/input", ["header.sim_time", "torque"])
        ap = topic_arrays(path, "assist/applied", ["step", "torque", "requested_torque"])
    except RecordingError:
        raise
    except InputError as exc:
        raise InputError(f"recording {str(path)!r}: {exc}") from None
    if "step" not in st or st["step"].size < 2:
        raise InputError(f"recording {str(path)!r}: fewer than 2 vehicle/state messages")
    s_step, s_t, y, delta = _by_step(st["step"].astype(np.int64), st["header.sim_time"], st["lateral_offset_cg"],
                                     st["steering_angle"])
    if dt is None:
        dts = np.diff(s_t) / np.maximum(np.diff(s_step), 1)
        dt = float(np.median(dts))
    if not (dt > 0):
        raise InputError(f"recording {str(path)!r}: cannot infer the step dt from sim_time (got {dt!r})")
    if "torque" not in dr or "torque" not in ap:
        raise InputError(f"recording {str(path)!r}: no driver/input or assist/applied messages")
    d_step, d_tq = _by_step(np.rint(dr["header.sim_time"] / dt).astype(np.int64), dr["torque"])
    a_step, a_tq, a_cmd = _by_step(ap["step"].astype(np.int64), ap["torque"], ap["requested_torque"])
    common = np.intersect1d(np.intersect1d(s_step, d_step), a_step)
    if common.size == 0:
        raise InputError(f"recording {str(path)!r}: no step present on state, driver and applied topics")

    def pick(steps, vals):
        return vals[np.searchsorted(steps, common)]

    return {"step": common, "t": common * dt, "lateral_offset_cg": pick(s_step, y),
            "steering_angle": pick(s_step, delta), "driver_torque": pick(d_step, d_tq),
            "assist_torque": pick(a_step, a_tq), "assist_command": pick(a_step, a_cmd), "dt": np.asarray(dt)}


def _files(path) -> list[Path]:
    """The files of the trial ``path`` names: a list of parts, or one file and the parts found
    beside it (:func:`services.recorder.parts.trial_files`)."""
    from ..recorder.parts import trial_files

    paths = [path] if isinstance(path, (str, Path)) else list(path)
    if not paths:
        raise InputError("FILE: no recording given")
    return trial_files(paths, "FILE", "joined")


def trial_signals(path) -> tuple[dict[str, np.ndarray], np.ndarray, list[Path]]:
    """:func:`loop_signals` of a trial recorded in one file or in parts (a recorder restarted
    mid-trial), joined as the identification room joins the parts of a trial
    (:func:`services.identification.dataset.join_segments`: in time order, the same step dt,
    each part after the previous one, one segment each; the hole between parts stays a hole).

    Parameters
    ----------
    path : str or Path, or a sequence of them
        One file (its parts found beside it, as ``ecopilot rec info`` finds them) or the parts.

    Returns
    -------
    (signals, bounds, files) : :func:`loop_signals`'s dict over the joined steps, the segment
        bounds (S + 1,) into it, and the files in part order.
    """
    from ..identification.dataset import Dataset, join_segments

    from ..recorder.reader import RecordingError

    files = _files(path)
    if len(files) == 1:
        sig = loop_signals(files[0])
        return sig, np.array([0, sig["step"].size]), files
    sigs, kept = [], []
    for f in files:
        try:
            sigs.append(loop_signals(f))
            kept.append(f)
        except RecordingError:   # torn or unreadable: the one-line error naming `ecopilot recover`
            raise
        except InputError:   # a part without loop steps (the restart came after the loop ended)
            continue
    if not sigs:
        loop_signals(files[0])   # raises the first part's error
    if len(sigs) == 1:
        return sigs[0], np.array([0, sigs[0]["step"].size]), files
    names = [k for k in sigs[0] if k not in ("step", "t", "dt")]
    # the loop signals as the segments of one dataset (the step is carried as an output)
    ds = join_segments([Dataset(t=g["t"], curvature=np.zeros(g["t"].size), source=str(f),
                                outputs={"step": g["step"].astype(float), **{k: g[k] for k in names}},
                                sample_time=float(g["dt"]))
                        for g, f in sorted(zip(sigs, files), key=lambda gf: float(gf[0]["t"][0]))])
    out = {k: ds.outputs[k] for k in names}
    out.update(step=ds.outputs["step"].astype(np.int64), t=ds.t, dt=np.asarray(ds.dt))
    return out, ds.segment_bounds, files


def recording_report(path) -> dict:
    """Message counts per topic, sequence gaps, raw payloads, restarts and step coverage of one
    recording or of the parts of one trial (sequence numbers followed across the parts, so what
    was lost while no recorder ran counts as gaps)."""
    from schemas import safety_pb2

    from ..recorder.reader import iter_messages, topics

    files = [Path(path)] if isinstance(path, (str, Path)) else [Path(p) for p in path]
    counts: dict[str, int] = {}
    for f in files:
        for k, v in topics(f).items():
            counts[k] = counts.get(k, 0) + v
    last: dict[tuple[str, str], int] = {}
    gaps: dict[str, int] = {}
    resets: dict[str, int] = {}
    restarts: list[dict] = []
    t0 = None
    for rec in (r for f in files for r in iter_messages(f)):
        h = getattr(rec.message, "header", None)
        if t0 is None:
            t0 = rec.log_time
        if h is not None and h.seq:
            k = (rec.topic, h.sender)
            prev = last.get(k)
            if prev is not None:
                if h.seq > prev + 1:
                    gaps[rec.topic] = gaps.get(rec.topic, 0) + int(h.seq - prev - 1)
                elif h.seq <= prev:
                    resets[f"{rec.topic}|{h.sender}"] = resets.get(f"{rec.topic}|{h.sender}", 0) + 1
            last[k] = h.seq
        if isinstance(rec.message, safety_pb2.SafetyEvent) and \
                rec.message.kind == safety_pb2.SafetyEvent.SERVICE_RESTART:
            restarts.append({"service": rec.message.source, "reason": rec.message.reason,
                             "log_time_ns": rec.log_time, "after_s": (rec.log_time - t0) / 1e9})
    raw = {t: c for t, c in counts.items() if t.endswith("/raw")}
    return {"path": str(files[0]), "message_counts": dict(sorted(counts.items())), "messages": int(sum(counts.values())),
            "sequence_gaps": dict(sorted(gaps.items())), "sequence_gaps_total": int(sum(gaps.values())),
            "sequence_resets": resets, "raw_payloads": raw, "restarts": restarts}


def recording_indicators(path, deadband: float = 0.0) -> dict:
    """Indicators of the loop recorded in ``path`` (same as ``SimResult.indicators``): one file, or
    the parts of one trial joined (:func:`trial_signals`; the steps while no recorder ran are
    left out, never filled in: ``missing_steps`` counts them, ``parts`` says which files)."""
    from ..recorder.parts import lost_between_parts
    from .indicators import run_indicators

    sig, bounds, files = trial_signals(path)
    dt = float(sig["dt"])
    ind = run_indicators(sig, dt, deadband=deadband, bounds=bounds)
    steps = sig["step"]
    missing = int(steps[-1] - steps[0] + 1 - steps.size)
    lost = lost_between_parts(files)
    parts = {"count": len(files), "files": [str(f.resolve()) for f in files], "lost": lost,
             "lost_s": float(sum(x["lost_s"] for x in lost)),
             "segments_steps": [[int(steps[a]), int(steps[b - 1])] for a, b in zip(bounds[:-1], bounds[1:])]}
    return {"indicators": ind, "steps": int(steps.size), "first_step": int(steps[0]), "last_step": int(steps[-1]),
            "missing_steps": missing, "dt": dt, "parts": parts, "files": files}


def metrics_of(path, deadband: float = 0.0) -> dict:
    """Indicators of the loop recorded in ``path`` plus its bookkeeping.

    Parameters
    ----------
    path : str or Path, or a sequence of them
        MCAP recording; a trial recorded in parts (a recorder restarted mid-trial) is one trial:
        give its parts, or one of them and the others are found beside it.
    deadband : float, default 0.0
        Dead-band of the torque time ratios [N m], >= 0.

    Returns
    -------
    dict
        :func:`recording_indicators` (``indicators``, ``steps``, ``dt`` [s], ``missing_steps``,
        ``parts``: count, files, ``lost_s`` [s] between parts from the gap markers, ...) updated
        with :func:`recording_report` over every part (message counts, sequence gaps, restarts).
    """
    out = recording_indicators(path, deadband=deadband)
    out.update(recording_report(out.pop("files")))
    return out
