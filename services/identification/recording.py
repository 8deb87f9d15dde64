"""Identification data from a real-time session recording (MCAP): time base, trial window,
safety exclusions, gaps, segments and decimation.

What a real-time recording holds and what this module does about it (each step is said in
:attr:`Dataset.notes <services.identification.dataset.Dataset>`):

1. **Time base.** Every message carries ``header.sim_time`` (the source's elapsed session time,
   exact sample spacing) and a receive ``log_time`` (the recorder's clock, common to every topic
   but with network jitter of ~ms, as large as a 1 kHz step; and in lockstep runs sim_time runs
   faster than it). A simulator restart sets sim_time back to 0, so sim_time alone cannot order
   a file, and receive time alone would put the jitter into the sample times. So: each topic is
   cut into *runs* where its sim_time goes back by more than :data:`REORDER_TOL_S` (less is a
   reordering: sorted, duplicates dropped) or jumps forward by more than :data:`RESTART_TOL_S`
   beyond the receive time elapsed. The session time base is ``vehicle/state``'s sim_time in
   its first run; each later run is placed after the previous one (the receive gap scaled by
   the sim-to-receive rate). Other topics keep their own sim_time spacing, with the vehicle
   run's offset when their clock agrees within :data:`SAME_CLOCK_TOL_S` (one simulator: aligned
   to the sample); events (``session/control``, ``safety/event``) are placed by their receive
   time, interpolated on vehicle/state's. A restart always ends a segment (the vehicle state
   may restart too). Without sim_time the receive time is used (said in the notes).
2. **Window.** ``trial``: from the first ``session/control`` START_TRIAL to the next STOP_TRIAL,
   the default when the file has a START_TRIAL (a file with only a STOP_TRIAL, the later part of
   a trial whose recorder restarted: from its start to the STOP_TRIAL); ``start``/``end``: seconds of the session time
   base (vehicle/state sim_time), intersected with the trial when both are given.
3. **Safety exclusions.** ``safety/event`` interventions: EMERGENCY_STOP, STALE_INPUT,
   DRIVER_OVERRIDE, LATERAL_ACCELERATION and LATERAL_JERK open an interval closed by the RESUMED
   of the same source (or the end of the file); TORQUE_LIMIT, RATE_LIMIT, NON_FINITE_INPUT,
   BAD_MESSAGE and SERVICE_RESTART are instants. Each is widened by :data:`SAFETY_MARGIN_S` on
   both sides (the supervisor fades the torque in <= 80 ms and ramps it back at its rise rate;
   the loop's own transient after that is absorbed by the segment's initial conditions).
4. **Gaps.** A channel silent for at most :data:`MAX_GAP_S` is linearly interpolated (error below
   ``(w T)^2 / 8``, i.e. 1.2 % of a 1 Hz component, where the driver's torque lives); a longer gap
   ends the segment. Segments shorter than :data:`MIN_SEGMENT_S` are dropped (each segment costs
   ``n`` initial-condition parameters per output).
5. **Uniform grid and decimation.** Each segment is put on a uniform grid at the median sim_time
   step, then, above the identification rate (:data:`IDENT_RATE_HZ`), low-pass filtered by a
   zero-phase linear-phase FIR (``20 q + 1`` Hamming taps, cut-off 0.8 of the new Nyquist
   frequency, odd-reflected edges) and kept one sample in ``q``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError
from .dataset import (ASSIST_INPUT_MIN_NM, EXTRA_INPUT_UNITS, OUTPUT_NAMES, OUTPUT_UNITS, Dataset, DatasetError,
                      assist_input, assist_mode, read_csv, sha256_file)

#: Longest gap linearly interpolated [s]; longer gaps split the data into segments.
MAX_GAP_S = 0.05
#: Margin excluded before and after every safety intervention [s].
SAFETY_MARGIN_S = 1.0
#: Shortest segment kept [s].
MIN_SEGMENT_S = 2.0
#: Default identification rate [Hz]; faster data are decimated to it.
IDENT_RATE_HZ = 100.0
#: A sim_time step that departs from the receive-time step by more than this starts a new run [s].
RESTART_TOL_S = 1.0
#: A sim_time going back by more than this starts a new run; less is a reordering, sorted [s].
REORDER_TOL_S = 0.25
#: Channels whose sim-to-receive offsets agree within this share one clock [s].
SAME_CLOCK_TOL_S = 0.1

#: Safety event kinds that open an interval (closed by RESUMED of the same source).
OPENING_KINDS = ("EMERGENCY_STOP", "STALE_INPUT", "DRIVER_OVERRIDE", "LATERAL_ACCELERATION", "LATERAL_JERK")
#: Saturation events: with an ``assist/applied`` channel, what is excluded for them is where the
#: applied torque departed from the request by more than :data:`LIMIT_DEVIATION_NM`.
LIMIT_KINDS = ("TORQUE_LIMIT", "RATE_LIMIT")
#: A limited torque closer than this to the request leaves the loop as it was [N m].
LIMIT_DEVIATION_NM = 0.1
#: Safety event kinds that are instants.
POINT_KINDS = ("TORQUE_LIMIT", "RATE_LIMIT", "NON_FINITE_INPUT", "BAD_MESSAGE", "SERVICE_RESTART")

#: MCAP channels (topic suffix, field) for each dataset column.
MCAP_CHANNELS = {
    "curvature": ("road/preview", "curvature"),
    "assist_torque": ("assist/applied", "torque"),
    "driver_torque": ("driver/input", "torque"),
    **{k: ("vehicle/state", k) for k in OUTPUT_NAMES[1:]},
}


@dataclass
class Channel:
    """One topic on the common time base.

    Parameters
    ----------
    suffix : str
        Topic suffix (``vehicle/state``, ...).
    t : ndarray, shape (K,)
        Sample times [s] on the session time base (see the module docstring).
    values : dict of str to ndarray, each shape (K,)
        Field values (SI units).
    runs : list of (int, int)
        ``(start, stop)`` index ranges of the runs (no restart inside).
    base : {"sim_time", "receive"}
        Clock the times come from.
    offsets : list of float
        Per run, ``log_time - sim_time`` [s].
    reordered : int, default 0
        Samples that arrived out of order (sorted).
    duplicates : int, default 0
        Repeated samples dropped.
    """

    suffix: str
    t: np.ndarray
    values: dict[str, np.ndarray]
    runs: list[tuple[int, int]]
    base: str
    offsets: list[float] = field(default_factory=list)
    reordered: int = 0
    duplicates: int = 0

    def step(self) -> float:
        """Median sample step within the runs.

        Returns
        -------
        float
            [s], snapped to the nanosecond; NaN with fewer than 2 samples per run.
        """
        d = np.concatenate([np.diff(self.t[a:b]) for a, b in self.runs]) if self.runs else np.array([])
        if not d.size:
            return float("nan")
        med = float(np.median(d))
        snapped = round(med * 1e9) / 1e9      # stamps are ns: 0.00999999999999979 -> 0.01
        return snapped if abs(snapped - med) < 1e-6 * med else med


def _runs(sim: np.ndarray, log: np.ndarray) -> np.ndarray:
    """Run edges (start indices then K): sim_time going back by more than REORDER_TOL_S, or
    jumping forward more than RESTART_TOL_S beyond the receive time elapsed, starts a run."""
    d_sim, d_log = np.diff(sim), np.diff(log)
    brk = np.flatnonzero((d_sim < -REORDER_TOL_S) | (d_sim - d_log > RESTART_TOL_S)) + 1
    return np.concatenate([[0], brk, [sim.size]]).astype(int)


def _sorted_run(sim: np.ndarray, a: int, b: int) -> tuple[np.ndarray, int, int]:
    """Indices of run a:b sorted by sim_time, duplicates dropped; (idx, reordered, duplicates)."""
    s = sim[a:b]
    order = np.argsort(s, kind="stable")
    reordered = int(np.sum(np.diff(s) < 0))
    ss = s[order]
    keep = np.concatenate([[True], np.diff(ss) > 0])
    return (np.arange(a, b)[order])[keep], reordered, int(np.sum(~keep))


class TimeBase:
    """The session time base, defined by ``vehicle/state``.

    Its ``header.sim_time`` in the first run; each later run (after a restart) placed after the
    previous one, the receive-time gap scaled by the previous run's sim-to-receive rate (1 in real
    time, faster in lockstep). Messages without a usable sim_time (events, other clocks) are
    mapped through their receive time (:meth:`of_log`).

    Parameters
    ----------
    arrays : dict of str to ndarray, each shape (K,)
        ``vehicle/state`` columns: ``log_time`` [Unix ns], ``header.sim_time`` [s] and ``fields``.
    fields : list of str
        Fields kept in :attr:`channel` (the vehicle-state :class:`Channel`).
    """

    def __init__(self, arrays: dict, fields: list[str]):
        log = np.asarray(arrays["log_time"], np.int64)
        self.t0_ns = int(log[0])
        L = (log - self.t0_ns).astype(float) * 1e-9
        sim = arrays.get("header.sim_time")
        vals = {f: np.asarray(arrays[f], float) for f in fields}
        self.reordered = self.duplicates = 0
        if sim is None or sim.size < 2 or np.ptp(sim) == 0:
            order = np.argsort(L, kind="stable")
            keep = np.concatenate([[True], np.diff(L[order]) > 0])
            idx = order[keep]
            self.base = "receive"
            self.channel = Channel("vehicle/state", L[idx], {f: v[idx] for f, v in vals.items()},
                                   [(0, idx.size)], "receive", [0.0])
            self.L, self.tau = L[idx], L[idx]
            return
        sim = np.asarray(sim, float)
        edges = _runs(sim, L)
        ts, Ls, vs, runs, offs = [], [], {f: [] for f in fields}, [], []
        n0 = 0
        for a, b in zip(edges[:-1], edges[1:]):
            idx, ro, du = _sorted_run(sim, a, b)
            self.reordered += ro
            self.duplicates += du
            if not runs:
                off = 0.0
            else:
                pa, pb = runs[-1]
                prev_t, prev_L = ts[-1], Ls[-1]
                span_L = float(prev_L.max() - prev_L.min())
                rho = (prev_t[-1] - prev_t[0]) / span_L if span_L > 0 else 1.0
                gap = max((float(L[idx].min()) - float(prev_L.max())) * rho, 1e-3)
                off = float(prev_t[-1]) + gap - float(sim[idx[0]])
            ts.append(sim[idx] + off)
            Ls.append(L[idx])
            for f in fields:
                vs[f].append(vals[f][idx])
            runs.append((n0, n0 + idx.size))
            offs.append(off)
            n0 += idx.size
        self.base = "sim_time"
        self.channel = Channel("vehicle/state", np.concatenate(ts), {f: np.concatenate(v) for f, v in vs.items()},
                               runs, "sim_time", offs, self.reordered, self.duplicates)
        Lc = np.concatenate(Ls)
        o = np.argsort(Lc, kind="stable")
        self.L, self.tau = Lc[o], np.maximum.accumulate(self.channel.t[o])

    def of_log(self, log_ns) -> np.ndarray:
        """Session time of receive times (interpolated on vehicle/state, clamped).

        Parameters
        ----------
        log_ns : array_like of int, shape (K,)
            Receive times [Unix ns].

        Returns
        -------
        ndarray, shape (K,)
            Session time [s].
        """
        x = (np.asarray(log_ns, np.int64) - self.t0_ns).astype(float) * 1e-9
        return np.interp(x, self.L, self.tau)

    def join(self, arrays: dict, suffix: str, fields: list[str]) -> Channel:
        """Another topic on this base.

        Its sim_time with the vehicle run's offset when it runs on the same clock (offsets within
        :data:`SAME_CLOCK_TOL_S`: aligned to the sample), else with its own offset from the
        receive-time mapping.

        Parameters
        ----------
        arrays : dict of str to ndarray, each shape (K,)
            The topic's columns: ``log_time`` [Unix ns], ``header.sim_time`` [s] and ``fields``.
        suffix : str
            Topic suffix.
        fields : list of str
            Fields kept.

        Returns
        -------
        Channel
        """
        log = np.asarray(arrays["log_time"], np.int64)
        vals = {f: np.asarray(arrays[f], float) for f in fields}
        tau_L = self.of_log(log)
        sim = arrays.get("header.sim_time")
        if sim is None or sim.size < 2 or np.ptp(sim) == 0 or self.base == "receive":
            order = np.argsort(tau_L, kind="stable")
            keep = np.concatenate([[True], np.diff(tau_L[order]) > 0])
            idx = order[keep]
            return Channel(suffix, tau_L[idx], {f: v[idx] for f, v in vals.items()}, [(0, idx.size)], "receive")
        sim = np.asarray(sim, float)
        L = (log - self.t0_ns).astype(float) * 1e-9
        edges = _runs(sim, L)
        ts, vs, runs, offs = [], {f: [] for f in fields}, [], []
        ro_all = du_all = 0
        n0 = 0
        veh = self.channel
        for a, b in zip(edges[:-1], edges[1:]):
            idx, ro, du = _sorted_run(sim, a, b)
            ro_all += ro
            du_all += du
            off = float(np.median(tau_L[idx] - sim[idx]))
            lo, hi = sim[idx[0]] + off, sim[idx[-1]] + off
            best, best_ov = None, 0.0
            for (ra, rb), roff in zip(veh.runs, veh.offsets):
                ov = min(hi, veh.t[rb - 1]) - max(lo, veh.t[ra])
                if ov > best_ov:
                    best, best_ov = roff, ov
            if best is not None and abs(best - off) < SAME_CLOCK_TOL_S:
                off = best
            ts.append(sim[idx] + off)
            for f in fields:
                vs[f].append(vals[f][idx])
            runs.append((n0, n0 + idx.size))
            offs.append(off)
            n0 += idx.size
        return Channel(suffix, np.concatenate(ts), {f: np.concatenate(v) for f, v in vs.items()}, runs,
                       "sim_time", offs, ro_all, du_all)


# ------------------------------------------------------------------------------------------- intervals

def _intersect(a: list[tuple[float, float]], b: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out = []
    for x0, x1 in a:
        for y0, y1 in b:
            lo, hi = max(x0, y0), min(x1, y1)
            if hi > lo:
                out.append((lo, hi))
    return sorted(out)


def _subtract(a: list[tuple[float, float]], holes: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """``a`` minus each hole; a hole of zero length is a cut (splits an interval there)."""
    out = list(a)
    for h0, h1 in sorted(holes):
        nxt = []
        for x0, x1 in out:
            if h1 < x0 or h0 > x1 or (h0 == h1 and not x0 < h0 < x1):
                nxt.append((x0, x1))
                continue
            if h0 > x0:
                nxt.append((x0, h0))
            if h1 < x1:
                nxt.append((h1, x1))
        out = nxt
    return [(x0, x1) for x0, x1 in out if x1 > x0]


# ------------------------------------------------------------------------------------------- messages

def _messages(path: Path, suffix: str, have: dict[str, int]) -> list:
    from ..recorder.reader import iter_messages

    if not any((t == suffix or t.endswith("/" + suffix)) and n > 0 for t, n in have.items()):
        return []
    try:
        return list(iter_messages(path, [suffix]))
    except InputError as exc:
        raise DatasetError(f"{path}: {exc}") from None


def trial_window(path: Path, have: dict[str, int], tb: "TimeBase") -> tuple[tuple[float, float] | None, list[str]]:
    """Time range of the first START_TRIAL..STOP_TRIAL pair of ``session/control``.

    Parameters
    ----------
    path : Path
        MCAP recording.
    have : dict of str to int
        Message count per topic key in the file (from its summary).
    tb : TimeBase
        The session time base.

    Returns
    -------
    window : (float, float) or None
        ``(start, stop)`` [s, session time base] (stop = end of file if no STOP_TRIAL follows;
        start = ``-inf``, the start of the file, when a STOP_TRIAL has no START_TRIAL before it:
        a later part of a trial whose recorder restarted), None without either.
    notes : list of str
        What was found (several trials, a missing stop).
    """
    from schemas import session_pb2

    SC = session_pb2.SessionControl
    recs = _messages(path, "session/control", have)
    notes = []
    starts = [r for r in recs if r.message.command == SC.START_TRIAL]
    if not starts:
        stops = [r for r in recs if r.message.command == SC.STOP_TRIAL]
        if not stops:
            return None, notes
        notes.append("a STOP_TRIAL without a START_TRIAL (a later part of a trial?): the trial window runs from "
                     "the start of the file")
        return (-math.inf, float(tb.of_log(stops[0].log_time))), notes
    a = starts[0]
    ta = float(tb.of_log(a.log_time))
    stops = [r for r in recs if r.message.command == SC.STOP_TRIAL and r.log_time > a.log_time]
    if len(starts) > 1:
        notes.append(f"{len(starts)} START_TRIAL messages; the first (trial {a.message.trial}) is used")
    if stops:
        return (ta, float(tb.of_log(stops[0].log_time))), notes
    notes.append("no STOP_TRIAL after the START_TRIAL: the trial runs to the end of the file")
    return (ta, math.inf), notes


def safety_intervals(path: Path, have: dict[str, int], tb: "TimeBase", margin: float = SAFETY_MARGIN_S,
                     keep: tuple[str, ...] = ()) -> list[dict]:
    """Intervals excluded because of ``safety/event`` messages.

    Parameters
    ----------
    path : Path
        MCAP recording.
    have : dict of str to int
        Message count per topic key in the file (from its summary).
    tb : TimeBase
        The session time base.
    margin : float, default SAFETY_MARGIN_S
        Widening of each interval on both sides [s].
    keep : tuple of str, default ()
        Event kinds not excluded.

    Returns
    -------
    list of dict
        ``{"kind", "source", "start", "stop"}``, times [s, session time base].
    """
    from schemas import safety_pb2

    K = safety_pb2.SafetyEvent.Kind
    out, open_ = [], {}
    for r in _messages(path, "safety/event", have):
        kind = K.Name(r.message.kind) if r.message.kind in K.values() else str(r.message.kind)
        t = float(tb.of_log(r.log_time))
        src = r.message.source
        if kind == "RESUMED":
            for key in [k for k in open_ if k[1] == src]:
                k0, t_open = key[0], open_.pop(key)
                out.append({"kind": k0, "source": src, "start": t_open - margin, "stop": t + margin})
        elif kind in OPENING_KINDS and kind not in keep:
            open_.setdefault((kind, src), t)
        elif kind not in keep and kind != "KIND_UNSPECIFIED":
            out.append({"kind": kind, "source": src, "start": t - margin, "stop": t + margin})
    for (kind, src), t_open in open_.items():
        out.append({"kind": kind, "source": src, "start": t_open - margin, "stop": math.inf})
    return sorted(out, key=lambda d: d["start"])


#: Interventions that change only the assistance torque (the supervisor's limits and fades); with
#: ``STALE_INPUT`` and ``SERVICE_RESTART`` of the source ``assist``: kept when that torque is an input.
ASSIST_TORQUE_KINDS = ("TORQUE_LIMIT", "RATE_LIMIT", "DRIVER_OVERRIDE", "LATERAL_ACCELERATION", "LATERAL_JERK")


def on_assistance_torque(event: dict) -> bool:
    """True for an exclusion interval whose intervention acted on the assistance torque alone.

    Parameters
    ----------
    event : dict
        ``{"kind", "source", ...}`` of :func:`safety_intervals`.

    Returns
    -------
    bool
        The supervisor's limits and fades (:data:`ASSIST_TORQUE_KINDS`), and a stale or
        restarted assistance (``STALE_INPUT``/``SERVICE_RESTART`` of source ``assist``); not an
        emergency stop (the wheel is held), a silent or restarted simulator, or a bad message.
    """
    return event["kind"] in ASSIST_TORQUE_KINDS or (
        event["kind"] in ("STALE_INPUT", "SERVICE_RESTART") and event.get("source") == "assist")


def applied_samples(path: Path, have: dict[str, int], tb: "TimeBase") -> tuple[np.ndarray, ...] | None:
    """The ``assist/applied`` samples, read once for the exclusion rules.

    Parameters
    ----------
    path : Path
        MCAP recording.
    have : dict of str to int
        Message count per topic key in the file (from its summary).
    tb : TimeBase
        The session time base.

    Returns
    -------
    (t, torque, requested) : tuple of ndarray, each shape (n,), or None
        Receive time of each sample [s, session time base], the torque applied and the torque
        requested [N m]; None when the file has no ``assist/applied`` channel.
    """
    recs = _messages(path, "assist/applied", have)
    if not recs:
        return None
    return (np.asarray([float(tb.of_log(r.log_time)) for r in recs]),
            np.asarray([r.message.torque for r in recs], float),
            np.asarray([r.message.requested_torque for r in recs], float))


def limit_deviation_intervals(applied: tuple[np.ndarray, ...], margin: float = SAFETY_MARGIN_S,
                              tol: float = LIMIT_DEVIATION_NM) -> list[dict]:
    """Intervals where the supervisor's limits changed the loop: ``|applied - requested| > tol``.

    A ``TORQUE_LIMIT`` or ``RATE_LIMIT`` event marks only where a clipping starts; an ISO rise
    rate of 6.3 N m/s clips a law's bend entry for tens of milliseconds by a few hundredths of a
    N m, which changes nothing a 4th-order fit sees, while a clip held at the cap does. The
    ``assist/applied`` samples carry both torques, so the exclusion follows what was applied.

    Parameters
    ----------
    applied : (t, torque, requested)
        :func:`applied_samples` ([s], [N m], [N m]).
    margin : float, default SAFETY_MARGIN_S
        Widening of each interval on both sides [s].
    tol : float, default LIMIT_DEVIATION_NM
        Deviation of the applied torque from the requested one that counts [N m].

    Returns
    -------
    list of dict
        ``{"kind": "LIMITED", "source": "assist", "start", "stop", "max_deviation_nm"}``, times
        [s, session time base].
    """
    t, torque, requested = applied
    dev = np.abs(torque - requested)
    over = dev > tol
    out: list[dict] = []
    k = 0
    while k < over.size:
        if not over[k]:
            k += 1
            continue
        j = k
        while j + 1 < over.size and over[j + 1]:
            j += 1
        out.append({"kind": "LIMITED", "source": "assist", "start": float(t[k]) - margin,
                    "stop": float(t[j]) + margin, "max_deviation_nm": float(dev[k:j + 1].max())})
        k = j + 1
    return out


# ------------------------------------------------------------------------------------------- fast read

def fast_arrays(path: Path, wanted: dict[str, list[str]]) -> dict[str, dict[str, np.ndarray]] | None:
    """Columns of an indexed recording in one pass over its chunks.

    The mcap reader parses every record of a chunk once per topic asked and orders messages
    through a heap (9 s for 2 minutes at 1 kHz); here the chunk records are scanned once with
    :mod:`struct` and only the wanted channels' payloads decoded.

    Parameters
    ----------
    path : Path
        MCAP recording.
    wanted : dict of str to list of str
        Topic suffix -> message fields to extract.

    Returns
    -------
    dict of str to dict of str to ndarray, or None
        Per topic suffix: ``log_time`` (int64 ns), ``header.sim_time`` [s] and the wanted fields,
        each shape (K,), in file order. None when the file has no chunk index or an unknown
        compression (the caller then uses the mcap reader).
    """
    import struct

    from mcap.reader import make_reader

    from ..recorder.reader import message_classes, resolve_topic

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        if summary is None or not summary.chunk_indexes:
            return None
        classes = message_classes()
        ids: dict[int, str] = {}
        cls_of: dict[str, type] = {}
        for suffix in wanted:
            topic = resolve_topic(path, suffix)
            for cid, ch in summary.channels.items():
                if ch.topic == topic and ch.message_encoding == "protobuf":
                    sch = summary.schemas.get(ch.schema_id)
                    if sch is None or sch.name not in classes:
                        return None
                    ids[cid] = suffix
                    cls_of[suffix] = classes[sch.name]
        raw: dict[str, tuple[list[int], list[bytes]]] = {s: ([], []) for s in wanted}
        u64 = struct.Struct("<Q").unpack_from
        head = struct.Struct("<HIQQ").unpack_from
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset)
            rec = f.read(ci.chunk_length)
            if len(rec) < ci.chunk_length or rec[0] != 0x06:
                return None
            pos = 9
            usize = u64(rec, pos + 16)[0]
            clen = struct.unpack_from("<I", rec, pos + 28)[0]
            comp = rec[pos + 32: pos + 32 + clen].decode()
            pos += 32 + clen
            dlen = u64(rec, pos)[0]
            data = rec[pos + 8: pos + 8 + dlen]
            if comp == "zstd":
                import zstandard

                buf = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
            elif comp == "lz4":
                import lz4.frame

                buf = lz4.frame.decompress(data)
            elif comp == "":
                buf = data
            else:
                return None
            q, end = 0, len(buf)
            while q < end:
                op = buf[q]
                ln = u64(buf, q + 1)[0]
                if op == 0x05:
                    cid, _seq, lt, _pt = head(buf, q + 9)
                    sfx = ids.get(cid)
                    if sfx is not None:
                        raw[sfx][0].append(lt)
                        raw[sfx][1].append(buf[q + 31: q + 9 + ln])
                q += 9 + ln
    out = {}
    for sfx, (lts, payloads) in raw.items():
        cls = cls_of.get(sfx)
        if cls is None:
            return None
        msgs = [cls.FromString(b) for b in payloads]
        d = {"log_time": np.asarray(lts, np.int64),
             "header.sim_time": np.fromiter((m.header.sim_time for m in msgs), float, len(msgs))}
        for fld in wanted[sfx]:
            d[fld] = np.fromiter((getattr(m, fld) for m in msgs), float, len(msgs))
        o = np.argsort(d["log_time"], kind="stable")
        out[sfx] = {k: v[o] for k, v in d.items()}
    return out


def read_columns(path: str | Path, wanted: dict[str, list[str]]) -> dict[str, dict[str, np.ndarray]]:
    """Columns of a recording's topics: :func:`fast_arrays`, else the recorder room's
    :func:`~services.recorder.reader.topic_arrays` (a file without a chunk index).

    Parameters
    ----------
    path : str or Path
        MCAP recording.
    wanted : dict of str to list of str
        Topic suffix -> message fields.

    Returns
    -------
    dict of str to dict of str to ndarray
        Per topic suffix: ``log_time`` (int64, Unix ns), ``header.sim_time`` [s] and the wanted
        fields, each shape (K,), in log-time order.

    Raises
    ------
    DatasetError
        A missing topic or field, or unreadable messages (naming ``ecopilot recover``).
    """
    from ..recorder.reader import topic_arrays

    p = Path(path)
    try:
        fast = fast_arrays(p, wanted)
        arrays = {suffix: fast[suffix] if fast is not None else topic_arrays(p, suffix) for suffix in wanted}
    except InputError as exc:
        raise DatasetError(f"{p}: {exc}") from None
    except Exception as exc:
        raise DatasetError(f"{p}: cannot read the messages ({type(exc).__name__}: {str(exc)[:80]}); "
                           f"if it is torn or in progress, run: ecopilot recover {p}") from None
    for suffix, fields in wanted.items():
        for fld in fields:
            if fld not in arrays[suffix]:
                raise DatasetError(f"{p}: channel {suffix} has no field {fld!r}")
    return arrays


# ------------------------------------------------------------------------------------------- decimation

def fir_decimate(x: np.ndarray, q: int) -> np.ndarray:
    """Anti-aliased decimation of one segment.

    A linear-phase FIR (``20 q + 1`` Hamming taps, cut-off 0.8 of the new Nyquist frequency)
    centred on each kept sample (zero phase), the edges extended by odd reflection (levels and
    slopes pass).

    Parameters
    ----------
    x : ndarray, shape (N,)
        Uniformly sampled signal (any unit).
    q : int
        Decimation factor, >= 1.

    Returns
    -------
    ndarray, shape (ceil(N / q),)
        Samples ``0, q, 2q, ...`` of the filtered signal (unit of ``x``).
    """
    from scipy.signal import firwin, upfirdn

    x = np.asarray(x, float)
    if q <= 1:
        return x.copy()
    P = 10 * q
    if x.size <= P + 1:
        raise DatasetError(f"segment of {x.size} samples too short to decimate by {q} (need > {P + 1})")
    h = firwin(2 * P + 1, 0.8 / q, window="hamming")
    xp = np.concatenate([2 * x[0] - x[P:0:-1], x, 2 * x[-1] - x[-2:-P - 2:-1]])
    y = upfirdn(h, xp, up=1, down=q)
    n_out = (x.size + q - 1) // q
    return y[20: 20 + n_out]


# ------------------------------------------------------------------------------------------- reader

def read_recording(path: str | Path, outputs: tuple[str, ...] | None = None, *, window: str = "auto",
                   start: float | None = None, end: float | None = None, max_gap: float = MAX_GAP_S,
                   margin: float = SAFETY_MARGIN_S, keep_events: tuple[str, ...] = (),
                   rate: float = IDENT_RATE_HZ, min_segment: float = MIN_SEGMENT_S, assist: str = "auto"):
    """Read an ecopilot recording into a segmented :class:`~services.identification.dataset.Dataset`.

    Parameters
    ----------
    path : str or Path
        The MCAP file.
    outputs : tuple of str, optional
        Output columns (default every one of the recording's).
    window : {"auto", "trial", "all"}, default "auto"
        ``"auto"``: the trial if the file has a START_TRIAL, else the whole file; ``"trial"``: the
        trial (an error without a START_TRIAL); ``"all"``: the whole file.
    start, end : float, optional
        Window bounds [s, session time base], intersected with the trial.
    max_gap : float, default MAX_GAP_S
        Longest gap interpolated [s]; longer ones split segments.
    margin : float, default SAFETY_MARGIN_S
        Safety exclusion margin [s].
    keep_events : tuple of str, default ()
        Safety event kinds not excluded.
    rate : float or None, default IDENT_RATE_HZ
        Identification rate [Hz]; faster data are decimated to it (None: never).
    min_segment : float, default MIN_SEGMENT_S
        Shortest segment kept [s].
    assist : {"auto", "input", "ignore"}, default "auto"
        The assistance torque applied at the wheel (``assist/applied`` torque) as a second input
        of the model (:attr:`Dataset.inputs <services.identification.dataset.Dataset.inputs>`
        ``assist_torque``): ``"auto"`` when it is not 0 in the data kept (an assisted trial: the
        driver answers the assistance as well as the road, and the curvature channel of the fit
        is then the driver-vehicle-road loop alone), ``"input"`` always (an error without the
        channel), ``"ignore"`` never (the assisted loop from the curvature alone).

    Returns
    -------
    Dataset
        Curvature [1/m], further inputs and outputs (SI units) in segments, with notes and the window.

    Raises
    ------
    DatasetError
        Torn or unreadable file (naming ``ecopilot recover``), missing channel, bad window
        (naming the option and value), no data left.
    """
    from ..recorder.reader import topics

    p = Path(path)
    if p.is_dir():
        raise _err(f"{p}: is a directory, not an MCAP recording (give one .mcap file; "
                   f"`ecopilot study identify` works over a folder's catalogue)")
    if not p.is_file():
        raise DatasetError(f"{p}: recording does not exist")
    for name, v in (("--max-gap", max_gap), ("--margin", margin), ("--min-segment", min_segment)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise DatasetError(f"{name}: must be a number >= 0, got {v!r}")
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise DatasetError(f"--rate: must be > 0 Hz, got {rate!r}")
    if window not in ("auto", "trial", "all"):
        raise DatasetError(f"window: must be auto, trial or all, got {window!r}")
    assist_mode(assist)
    if start is not None and end is not None and not start < end:
        raise DatasetError(f"--start {start:g} s is not before --end {end:g} s")
    try:
        have = topics(p)
    except InputError as exc:
        msg = str(exc)
        if "recover" not in msg:
            msg += f" (torn or in progress? run: ecopilot recover {p})"
        raise DatasetError(msg) from None
    except Exception as exc:  # mcap raises its own errors on torn and non-MCAP files
        raise DatasetError(f"{p}: not a readable MCAP recording ({type(exc).__name__}: {str(exc)[:80]}); "
                   f"if it is torn or in progress, run: ecopilot recover {p}") from None
    def present(suffix: str) -> bool:
        return any((t == suffix or t.endswith("/" + suffix)) and n > 0 for t, n in have.items())

    with_assist = assist == "input" or (assist == "auto" and present(MCAP_CHANNELS["assist_torque"][0]))
    wanted = ("curvature",) + (("assist_torque",) if with_assist else ()) + tuple(outputs or OUTPUT_UNITS)
    by_topic: dict[str, list[str]] = {}
    for c in wanted:
        suffix, fld = MCAP_CHANNELS[c]
        by_topic.setdefault(suffix, []).append(c)
    by_topic.setdefault("vehicle/state", [])
    missing = [s for s in sorted(by_topic) if not present(s)]
    if missing:
        why = " (--assist-torque input)" if missing == [MCAP_CHANNELS["assist_torque"][0]] else ""
        raise DatasetError(f"{p}: recording lacks the channel(s) {', '.join(missing)} needed for "
                   f"identification{why} (has {', '.join(sorted(have)) or 'none'})")
    arrays = read_columns(p, {sfx: [MCAP_CHANNELS[c][1] for c in cols] for sfx, cols in by_topic.items()})
    for suffix in by_topic:
        if arrays[suffix]["log_time"].size < 2:
            raise DatasetError(f"{p}: channel {suffix} has {arrays[suffix]['log_time'].size} message(s)")
    tb = TimeBase(arrays["vehicle/state"], [MCAP_CHANNELS[c][1] for c in by_topic["vehicle/state"]])
    veh = tb.channel
    chans = {"vehicle/state": veh}
    for suffix in by_topic:
        if suffix != "vehicle/state":
            chans[suffix] = tb.join(arrays[suffix], suffix, [MCAP_CHANNELS[c][1] for c in by_topic[suffix]])
    t_first, t_last = float(veh.t[0]), float(veh.t[-1])
    notes: list[str] = []
    restarts = {s: len(c.runs) - 1 for s, c in chans.items() if len(c.runs) > 1}
    notes.append("time base: vehicle/state header.sim_time (restarted runs placed after each other), "
                 "other topics aligned on their sim_time, events on their receive time"
                 if veh.base == "sim_time" else "time base: receive log_time (no header.sim_time in vehicle/state)")
    if tb.reordered or tb.duplicates:
        notes.append(f"vehicle/state: {tb.reordered} reordered and {tb.duplicates} duplicate sample(s) sorted/dropped")
    if restarts:
        notes.append("sim-time restart(s) split the data: " + ", ".join(f"{s} {k}" for s, k in restarts.items()))
    dt0 = veh.step()
    if not (dt0 > 0):
        raise DatasetError(f"{p}: vehicle/state has no usable sample step")

    # window -------------------------------------------------------------------------------
    win_doc: dict = {"recording_s": [t_first, t_last], "time_base": veh.base}
    trial, tnotes = trial_window(p, have, tb)
    notes += tnotes
    if window == "trial" and trial is None:
        raise DatasetError(f"--trial: {p} has no session/control START_TRIAL message (use --start/--end or the whole file)")
    lo, hi = t_first, t_last
    if trial is not None and window in ("auto", "trial"):
        lo, hi = max(trial[0], t_first), min(trial[1], t_last)
        win_doc["trial_s"] = [x if math.isfinite(x) else None for x in trial]
        notes.append(f"trial window {lo:.3f}..{hi:.3f} s (session/control START_TRIAL..STOP_TRIAL)")
    if start is not None:
        if start >= t_last:
            raise DatasetError(f"--start {start:g} s is after the end of the recording ({t_last:.3f} s)")
        lo = max(lo, start)
    if end is not None:
        if end <= t_first:
            raise DatasetError(f"--end {end:g} s is before the start of the recording ({t_first:.3f} s)")
        hi = min(hi, end)
    if not hi > lo:
        raise DatasetError(f"window {lo:.3f}..{hi:.3f} s is empty (trial {win_doc.get('trial_s')}, --start {start}, --end {end})")
    win_doc["window_s"] = [lo, hi]
    allowed = [(lo, hi)]

    # exclusions ---------------------------------------------------------------------------
    excl = safety_intervals(p, have, tb, margin, tuple(keep_events))
    applied = applied_samples(p, have, tb) if excl else None
    # the applied assistance torque an input of the model: what the supervisor did to that torque
    # (limits, fades for an override or the lateral monitor, a stale or restarted assistance) is
    # measured in the input, not a change of the loop, so those interventions are kept
    assist_in = False
    if excl and with_assist and applied is not None and assist != "ignore":
        w = (applied[0] >= lo) & (applied[0] <= hi)
        assist_in = assist == "input" or bool(w.any() and np.max(np.abs(applied[1][w])) > ASSIST_INPUT_MIN_NM)
    if assist_in:
        mine = [e for e in excl if on_assistance_torque(e)]
        if mine:
            excl = [e for e in excl if not on_assistance_torque(e)]
            n_in = sum(e["stop"] > lo and e["start"] < hi for e in mine)
            if n_in:
                notes.append(f"kept {n_in} intervention interval(s) on the assistance torque alone "
                             f"({', '.join(sorted({e['kind'] for e in mine}))}): the applied torque is an input of "
                             f"the model")
    if any(e["kind"] in LIMIT_KINDS for e in excl):
        dev = limit_deviation_intervals(applied, margin) if applied is not None else None
        if dev is not None:   # the limits' exclusions follow what was applied, not the event instants
            n_lim = sum(e["kind"] in LIMIT_KINDS for e in excl)
            excl = sorted([e for e in excl if e["kind"] not in LIMIT_KINDS] + dev, key=lambda d: d["start"])
            notes.append(f"{n_lim} torque/rate limit event(s): excluded only where the applied torque departed "
                         f"from the request by more than {LIMIT_DEVIATION_NM:g} N m ({len(dev)} interval(s) "
                         f"in the file)")
    inside = [e for e in excl if e["stop"] > lo and e["start"] < hi]
    # the applied torque's nonzero samples [s]; without the channel every intervention changed the loop
    nz = applied[0][applied[1] != 0.0] if inside and applied is not None else None
    if nz is not None:   # an intervention while the applied torque stayed 0 changed nothing in the loop
        idle = [e for e in inside if not np.any((nz >= e["start"]) & (nz <= e["stop"]))]
        if idle:
            notes.append(f"kept {len(idle)} safety intervention interval(s) during which the applied assistance "
                         f"torque stayed 0 (the loop was not changed)")
            inside = [e for e in inside if e not in idle]
    if inside:
        allowed = _subtract(allowed, [(e["start"], e["stop"]) for e in inside])
        kinds = sorted({e["kind"] for e in inside})
        notes.append(f"excluded {len(inside)} safety intervention interval(s) ({', '.join(kinds)}) with a "
                     f"{margin:g} s margin")
    win_doc["excluded"] = [{**e, "stop": e["stop"] if math.isfinite(e["stop"]) else None} for e in inside]

    # coverage, restarts and long gaps of every channel -------------------------------------
    all_holes = []
    for c in chans.values():
        cover = [(float(c.t[a]), float(c.t[b - 1])) for a, b in c.runs]
        allowed = _intersect(allowed, cover)
        holes = []
        for a, b in c.runs:
            d = np.diff(c.t[a:b])
            for i in np.flatnonzero(d > max_gap + 1e-9):
                holes.append((float(c.t[a + i]), float(c.t[a + i + 1])))
        all_holes += holes
        allowed = _subtract(allowed, holes)
        for k in range(len(c.runs) - 1):       # a restart is a cut even without a gap
            cut = float(c.t[c.runs[k + 1][0]])
            allowed = _subtract(allowed, [(cut, cut)])
    merged = []
    for h0, h1 in sorted(all_holes):
        if merged and h0 <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], h1))
        else:
            merged.append((h0, h1))
    merged = [h for h in merged if h[1] > lo and h[0] < hi]
    if merged:
        notes.append(f"{len(merged)} gap(s) longer than {max_gap:g} s split the data: "
                     + ", ".join(f"{h1 - h0:.3g} s at {h0:.2f} s" for h0, h1 in merged[:6]))
    win_doc["long_gaps_s"] = [[h0, h1] for h0, h1 in merged]
    pieces = [(a, b) for a, b in allowed if b - a >= min_segment]
    dropped = [(a, b) for a, b in allowed if b - a < min_segment]
    if dropped:
        notes.append(f"dropped {len(dropped)} segment(s) shorter than {min_segment:g} s "
                     f"({sum(b - a for a, b in dropped):.2f} s in all)")
    if not pieces:
        raise DatasetError(f"{p}: no segment of at least {min_segment:g} s left in the window {lo:.3f}..{hi:.3f} s "
                   f"after the exclusions and gaps")

    # uniform grid, short gaps, decimation ---------------------------------------------------
    q = 1
    if rate is not None and dt0 < 0.75 / rate:
        q = int(round(1.0 / (rate * dt0)))
    ts, cols, bounds = [], {c: [] for c in wanted}, [0]
    short_gaps, worst = 0, 0.0
    for a, b in pieces:
        k = int(np.searchsorted(veh.t, a - 1e-9))       # start on a vehicle/state sample
        a = float(veh.t[min(k, veh.t.size - 1)]) if k < veh.t.size and veh.t[k] <= b else a
        n = int(math.floor((b - a) / dt0 + 1e-6)) + 1
        grid = a + dt0 * np.arange(n)
        seg = {}
        for suffix, names in by_topic.items():
            ch = chans[suffix]
            ra, rb = next(((x, y) for x, y in ch.runs if ch.t[x] <= a + 1e-9 and ch.t[y - 1] >= grid[-1] - 1e-9),
                          ch.runs[0])
            tt = ch.t[ra:rb]
            sel = slice(int(np.searchsorted(tt, a - 1e-9)), int(np.searchsorted(tt, grid[-1] + 1e-9, "right")))
            d = np.diff(tt[sel]) if suffix == "vehicle/state" else np.array([])
            g = d[d > 1.5 * dt0]
            short_gaps += g.size
            worst = max(worst, float(g.max()) if g.size else 0.0)
            for c in names:
                seg[c] = np.interp(grid, tt, ch.values[MCAP_CHANNELS[c][1]][ra:rb])
        if q > 1:
            grid = grid[::q]
            seg = {c: fir_decimate(v, q) for c, v in seg.items()}
        ts.append(grid)
        for c in wanted:
            cols[c].append(seg[c])
        bounds.append(bounds[-1] + grid.size)
    if short_gaps:
        notes.append(f"interpolated {short_gaps} short gap(s) (longest {worst:.4g} s, limit {max_gap:g} s)")
    if q > 1:
        notes.append(f"decimated {1 / dt0:.4g} Hz -> {1 / (dt0 * q):.4g} Hz (zero-phase FIR, {20 * q + 1} taps, "
                     f"cut-off {0.4 / (dt0 * q):.3g} Hz)")
    if len(pieces) > 1:
        notes.append(f"{len(pieces)} segments fitted jointly (one model, initial conditions per segment): "
                     + ", ".join(f"{a:.2f}..{b:.2f}" for a, b in pieces) + " s")
    win_doc["segments_s"] = [[a, b] for a, b in pieces]
    t = np.concatenate(ts)
    extra = {c: np.concatenate(cols[c]) for c in wanted if c in EXTRA_INPUT_UNITS}
    outs = {c: np.concatenate(cols[c]) for c in wanted if c != "curvature" and c not in EXTRA_INPUT_UNITS}
    u = np.concatenate(cols["curvature"])
    for k, v in [("curvature", u)] + list(extra.items()) + list(outs.items()):
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise DatasetError(f"{p}: {k} = {float(v[bad[0]])!r} at t = {t[bad[0]]:.3f} s is not finite")
    return assist_input(Dataset(t=t, curvature=u, outputs=outs, source=str(p), sha256=sha256_file(p), notes=notes,
                                bounds=np.array(bounds), sample_time=dt0 * q, window=win_doc, inputs=extra),
                        "input" if assist_in else assist)


def read_dataset(path: str | Path, resample: str = "auto",
                 progress: Callable[[str, float], None] | None = None, *, window: str = "auto",
                 start: float | None = None, end: float | None = None, rate: float | None = None,
                 assist: str = "auto", **kw) -> Dataset:
    """Read a ``.csv`` or ``.mcap`` file into a :class:`~services.identification.dataset.Dataset` (by extension).

    Parameters
    ----------
    path : str or Path
        ``.csv`` or ``.mcap`` file.
    resample : {"auto", "reject"}, default "auto"
        Non-uniform time: ``"auto"`` resamples linearly (with a note), ``"reject"`` raises.
    progress : callable, optional
        ``progress(stage, fraction)``.
    window : {"auto", "trial", "all"}, default "auto"
        Time window (a CSV has no trial: ``"trial"`` raises).
    start, end : float, optional
        Window limits [s].
    rate : float, optional
        Decimate to this rate [Hz].
    assist : {"auto", "input", "ignore"}, default "auto"
        The assistance torque as a second input (:func:`~services.identification.dataset.assist_input`).
    **kw
        Further :func:`read_recording` keywords.

    Returns
    -------
    Dataset
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if p.is_dir():
        raise DatasetError(f"{p}: is a directory, not an MCAP recording (give one .mcap file; "
                           f"`ecopilot study identify` works over a folder's catalogue)")
    rate = IDENT_RATE_HZ if rate is None else rate
    if suffix == ".csv":
        if window == "trial":
            raise DatasetError(f"--trial: {p} is a CSV file; only MCAP recordings carry session/control START_TRIAL")
        ds = assist_input(read_csv(p, resample=resample, progress=progress), assist)
        return decimate_dataset(window_dataset(ds, start, end), rate)
    if suffix == ".mcap":
        if progress:
            progress("read", 0.0)
        ds = read_recording(p, window=window, start=start, end=end, rate=rate, assist=assist, **kw)
        if progress:
            progress("read", 1.0)
        return ds
    raise DatasetError(f"{p}: unknown data format {suffix or '(no extension)'!r}; use .csv or .mcap")


def window_dataset(ds, start: float | None = None, end: float | None = None):
    """Restrict an array/CSV dataset to ``start <= t <= end``.

    Parameters
    ----------
    ds : Dataset
        The data.
    start, end : float, optional
        Bounds [s of its own t column] (default: its ends).

    Returns
    -------
    Dataset
        ``ds`` itself when neither bound is given.

    Raises
    ------
    DatasetError
        Naming ``--start``/``--end`` when they are out of order or outside the data.
    """
    if start is None and end is None:
        return ds
    t = ds.t
    if start is not None and end is not None and not start < end:
        raise DatasetError(f"--start {start:g} s is not before --end {end:g} s")
    if start is not None and start >= t[-1]:
        raise DatasetError(f"--start {start:g} s is after the end of {ds.source} ({t[-1]:.3f} s)")
    if end is not None and end <= t[0]:
        raise DatasetError(f"--end {end:g} s is before the start of {ds.source} ({t[0]:.3f} s)")
    sel = np.ones(t.size, bool)
    if start is not None:
        sel &= t >= start
    if end is not None:
        sel &= t <= end
    if sel.sum() < 2:
        raise DatasetError(f"window --start {start} --end {end} holds {int(sel.sum())} sample(s) of {ds.source}")
    return Dataset(t=t[sel], curvature=ds.curvature[sel], outputs={k: v[sel] for k, v in ds.outputs.items()},
                   source=ds.source, sha256=ds.sha256, sample_time=ds.dt,
                   notes=ds.notes + [f"window {t[sel][0]:.3f}..{t[sel][-1]:.3f} s"],
                   window={"window_s": [float(t[sel][0]), float(t[sel][-1])]},
                   inputs={k: v[sel] for k, v in ds.inputs.items()})


def decimate_dataset(ds, rate: float | None = IDENT_RATE_HZ):
    """Decimate a dataset sampled faster than ``rate`` (per segment, :func:`fir_decimate`).

    Parameters
    ----------
    ds : Dataset
        The data.
    rate : float or None, default IDENT_RATE_HZ
        Target rate [Hz]; None, or data not faster than 4/3 of it, returns ``ds`` unchanged.

    Returns
    -------
    Dataset
    """
    if rate is None or not ds.dt < 0.75 / rate:
        return ds
    q = int(round(1.0 / (rate * ds.dt)))
    b = ds.segment_bounds
    ts, cols, nb = [], {k: [] for k in ["curvature", *ds.inputs, *ds.outputs]}, [0]
    for k in range(b.size - 1):
        sl = slice(b[k], b[k + 1])
        ts.append(ds.t[sl][::q])
        cols["curvature"].append(fir_decimate(ds.curvature[sl], q))
        for o in ds.inputs:
            cols[o].append(fir_decimate(ds.inputs[o][sl], q))
        for o in ds.outputs:
            cols[o].append(fir_decimate(ds.outputs[o][sl], q))
        nb.append(nb[-1] + ts[-1].size)
    return Dataset(t=np.concatenate(ts), curvature=np.concatenate(cols["curvature"]),
                   outputs={o: np.concatenate(cols[o]) for o in ds.outputs}, source=ds.source, sha256=ds.sha256,
                   notes=ds.notes + [f"decimated {1 / ds.dt:.4g} Hz -> {1 / (ds.dt * q):.4g} Hz (zero-phase FIR, "
                                     f"{20 * q + 1} taps)"],
                   bounds=np.array(nb), sample_time=ds.dt * q, window=dict(ds.window),
                   inputs={o: np.concatenate(cols[o]) for o in ds.inputs})
