"""One dataset type for identification, with its array and CSV readers (MCAP: :mod:`.recording`).

A :class:`Dataset` holds uniformly sampled ``t`` [s], the input ``curvature`` [1/m] and named
outputs among :data:`OUTPUT_UNITS` (SI, left positive), plus provenance: source path, the
file's SHA-256, the time range, and notes (for instance an explicit resampling).

CSV: a header row with ``t``, ``curvature``, ``driver_torque`` and any of ``slip_angle``,
``yaw_rate``, ``heading_error``, ``lateral_offset``, ``steering_angle``, ``steering_rate``;
a unit may follow in brackets (``t [s]``) and must then be the SI one. Lines starting with
``#`` are comments. MCAP: an ecopilot recording (``vehicle/state``, ``road/preview``,
``driver/input`` channels), read by :mod:`services.identification.recording` (which also holds
:func:`~services.identification.recording.read_dataset`, either format by extension).
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from ..errors import InputError

#: The identified outputs, in the paper's order (the driver's torque, then the six vehicle-road
#: states), and their SI units: the one definition of these names in the identification room.
OUTPUT_UNITS = {
    "driver_torque": "N m", "slip_angle": "rad", "yaw_rate": "rad/s", "heading_error": "rad",
    "lateral_offset": "m", "steering_angle": "rad", "steering_rate": "rad/s",
}
OUTPUT_NAMES = tuple(OUTPUT_UNITS)
INPUT_UNITS = {"t": "s", "curvature": "1/m"}
#: Further inputs a dataset may carry beside the curvature (a MISO identification), SI units:
#: the assistance's torque at the wheel, which drives the driver-vehicle-road loop in an assisted
#: trial as the curvature does.
EXTRA_INPUT_UNITS = {"assist_torque": "N m"}
#: ``--assist-torque auto``: the assistance torque is an input when it departs from 0 by more than
#: this anywhere in the data kept [N m].
ASSIST_INPUT_MIN_NM = 0.01
#: The ``--assist-torque`` choices (:func:`assist_input`).
ASSIST_MODES = ("auto", "input", "ignore")
COLUMN_UNITS = {**INPUT_UNITS, **EXTRA_INPUT_UNITS, **OUTPUT_UNITS}
REQUIRED_CSV = ("t", "curvature", "driver_torque")
_UNIT_ALIASES = {"N m": {"n m", "nm", "n.m", "n*m", "n·m"}, "1/m": {"1/m", "m^-1", "m-1", "/m"},
                 "rad/s": {"rad/s", "rad s^-1", "rad.s^-1"}, "rad": {"rad"}, "m": {"m"}, "s": {"s"}}


class DatasetError(InputError):
    """Bad identification data; the message names the file, row or column and the value."""


@dataclass
class Dataset:
    """Uniformly sampled identification data, possibly in segments.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times [s], uniform within each segment.
    curvature : ndarray, shape (N,)
        Road curvature input [1/m].
    outputs : dict of str to ndarray, each shape (N,)
        Outputs named among :data:`OUTPUT_UNITS` (SI units).
    source : str, default "arrays"
        Where the data came from (a path, or ``"arrays"``).
    sha256 : str, optional
        SHA-256 of the source file (None for arrays).
    notes : list of str
        What the reader did (resampling, channel alignment).
    bounds : ndarray of int, shape (S + 1,), optional
        Segment start indices then N (default: one segment).
    sample_time : float, optional
        Sample time [s] (default: from ``t``, for one uniform segment).
    window : dict
        The time window the reader kept (trial, start/end [s]).
    inputs : dict of str to ndarray, each shape (N,)
        Further measured inputs beside the curvature, named among :data:`EXTRA_INPUT_UNITS`
        (SI units): ``assist_torque``, the assistance's torque at the wheel in an assisted trial.
    """

    t: np.ndarray
    curvature: np.ndarray
    outputs: dict[str, np.ndarray]
    source: str = "arrays"
    sha256: str | None = None
    notes: list[str] = field(default_factory=list)
    bounds: np.ndarray | None = None
    sample_time: float | None = None
    window: dict = field(default_factory=dict)
    inputs: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def dt(self) -> float:
        if self.sample_time is not None:
            return float(self.sample_time)
        return float((self.t[-1] - self.t[0]) / (self.t.size - 1)) if self.t.size > 1 else float("nan")

    @property
    def segment_bounds(self) -> np.ndarray:
        """Start index of each segment and the total count, shape (S + 1,): segment k is
        ``bounds[k]:bounds[k + 1]``; each is uniformly sampled at :attr:`dt`, with its own
        initial conditions in the fit."""
        if self.bounds is None:
            return np.array([0, self.t.size])
        return np.asarray(self.bounds, int)

    @property
    def segments(self) -> list[tuple[float, float]]:
        """Time range [s] of each segment."""
        b = self.segment_bounds
        return [(float(self.t[b[k]]), float(self.t[b[k + 1] - 1])) for k in range(b.size - 1)]

    @property
    def samples(self) -> int:
        return int(self.t.size)

    @property
    def time_range(self) -> tuple[float, float]:
        return float(self.t[0]), float(self.t[-1])

    def provenance(self) -> dict:
        """Where the data came from, for a model's provenance.

        Returns
        -------
        dict
            ``source``, ``sha256``, ``t_start``/``t_end`` [s], ``samples``, ``sample_time`` [s],
            ``segments`` (time ranges [s]), ``window`` and ``notes``.
        """
        return {"source": self.source, "sha256": self.sha256, "t_start": self.time_range[0],
                "t_end": self.time_range[1], "samples": self.samples, "sample_time": self.dt,
                "segments": self.segments, "window": dict(self.window), "notes": list(self.notes)}


def _check_uniform(t: np.ndarray, where: str, resample: str, rows: np.ndarray | None = None):
    """Return (t_uniform, dt, note or None) or raise; ``rows`` maps samples to file lines."""
    word = "line" if rows is not None else "sample"
    if t.size < 2:
        raise DatasetError(f"{where}: needs at least 2 samples, got {t.size}")
    d = np.diff(t)
    bad = np.flatnonzero(~(d > 0))
    if bad.size:
        i = int(bad[0]) + 1
        row = int(rows[i]) if rows is not None else i
        raise DatasetError(f"{where}: {word} {row}: t = {float(t[i])!r} s is not after the previous sample ({float(t[i - 1])!r} s); "
                           "time must increase strictly")
    dt = float(np.median(d))
    if np.max(np.abs(d - dt)) <= 1e-6 * dt + 1e-12:
        return t, dt, None
    if resample == "reject":
        i = int(np.argmax(np.abs(d - dt))) + 1
        row = int(rows[i]) if rows is not None else i
        raise DatasetError(f"{where}: {word} {row}: non-uniform sampling (step {d[i - 1]:.6g} s against the median "
                           f"{dt:.6g} s); resample it or allow resampling")
    big = np.flatnonzero(d > 10 * dt)
    if big.size:
        i = int(big[0]) + 1
        row = int(rows[i]) if rows is not None else i
        raise DatasetError(f"{where}: {word} {row}: gap of {d[i - 1]:.6g} s (median step {dt:.6g} s); "
                           "a gap over 10 steps is not interpolated, split the file")
    n = int(math.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    tu = t[0] + dt * np.arange(n)
    note = (f"non-uniform sampling (steps {d.min():.6g}..{d.max():.6g} s) resampled linearly to a uniform "
            f"{dt:.6g} s grid ({t.size} -> {n} samples)")
    return tu, dt, note


def from_arrays(t, curvature, outputs: Mapping[str, np.ndarray] | None = None, *, source: str = "arrays",
                sha256: str | None = None, resample: str = "auto", notes: list[str] | None = None,
                inputs: Mapping[str, np.ndarray] | None = None, **more: np.ndarray) -> Dataset:
    """Dataset from arrays.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s], increasing.
    curvature : array_like, shape (N,)
        Road curvature [1/m].
    outputs : mapping of str to array_like, each shape (N,), optional
        Outputs named among :data:`OUTPUT_UNITS` (SI units).
    source : str, default "arrays"
        Where the data came from.
    sha256 : str, optional
        SHA-256 of the source file.
    resample : {"auto", "reject"}, default "auto"
        Non-uniform time: ``"auto"`` resamples linearly (with a note), ``"reject"`` raises.
    notes : list of str, optional
        Notes carried into the dataset.
    inputs : mapping of str to array_like, each shape (N,), optional
        Further inputs named among :data:`EXTRA_INPUT_UNITS` (SI units).
    **more : array_like, each shape (N,)
        Further outputs by keyword.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        Unknown output names, lengths that differ, non-finite values, time not increasing.
    """
    if resample not in ("auto", "reject"):
        raise DatasetError(f"resample must be 'auto' or 'reject', got {resample!r}")
    outs = dict(outputs or {})
    outs.update(more)
    t = np.asarray(t, float).ravel()
    u = np.asarray(curvature, float).ravel()
    unknown = [k for k in outs if k not in OUTPUT_UNITS]
    if unknown:
        raise DatasetError(f"{source}: unknown output(s) {', '.join(map(repr, unknown))}; "
                           f"known: {', '.join(OUTPUT_UNITS)}")
    if not outs:
        raise DatasetError(f"{source}: no output; give at least one of {', '.join(OUTPUT_UNITS)}")
    ins = dict(inputs or {})
    unknown = [k for k in ins if k not in EXTRA_INPUT_UNITS]
    if unknown:
        raise DatasetError(f"{source}: unknown input(s) {', '.join(map(repr, unknown))}; "
                           f"known: curvature, {', '.join(EXTRA_INPUT_UNITS)}")
    cols = {"t": t, "curvature": u}
    for k, v in list(ins.items()) + list(outs.items()):
        cols[k] = np.asarray(v, float).ravel()
    for k, v in cols.items():
        if v.size != t.size:
            raise DatasetError(f"{source}: column {k} has {v.size} samples, t has {t.size}")
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise DatasetError(f"{source}: sample {int(bad[0])}: {k} = {float(v[bad[0]])!r} is not finite")
    tu, dt, note = _check_uniform(t, source, resample)
    notes = list(notes or [])
    if note:
        notes.append(note)
        cols = {k: (tu if k == "t" else np.interp(tu, t, v)) for k, v in cols.items()}
    return Dataset(t=cols["t"], curvature=cols["curvature"],
                   outputs={k: cols[k] for k in outs}, source=source, sha256=sha256, notes=notes,
                   inputs={k: cols[k] for k in ins})


def assist_mode(mode: str) -> str:
    """The ``--assist-torque`` choice, checked.

    Parameters
    ----------
    mode : str
        One of :data:`ASSIST_MODES`.

    Returns
    -------
    str
        ``mode``.

    Raises
    ------
    DatasetError
        One line naming ``--assist-torque``, the value and the choices.
    """
    if mode not in ASSIST_MODES:
        raise DatasetError(f"--assist-torque: must be one of {', '.join(ASSIST_MODES)}, got {mode!r}")
    return mode


def assist_input(ds: Dataset, mode: str = "auto") -> Dataset:
    """Apply the ``--assist-torque`` rule: keep ``assist_torque`` as an input, or drop it.

    Parameters
    ----------
    ds : Dataset
        The data, with or without an ``assist_torque`` input [N m].
    mode : {"auto", "input", "ignore"}, default "auto"
        ``"auto"``: keep it when it departs from 0 by more than :data:`ASSIST_INPUT_MIN_NM`
        anywhere (an assisted trial; a manual trial's is exactly 0); ``"input"``: keep it (an
        error when the data have none); ``"ignore"``: drop it.

    Returns
    -------
    Dataset
        ``ds`` with its :attr:`~Dataset.inputs` decided and a note saying so.

    Raises
    ------
    DatasetError
        Naming ``--assist-torque`` for an unknown mode, or ``input`` on data without the torque.
    """
    assist_mode(mode)
    tq = ds.inputs.get("assist_torque")
    if tq is None:
        if mode == "input":
            raise DatasetError(f"--assist-torque input: {ds.source} has no assistance torque (an assist/applied "
                               f"channel, or an assist_torque column)")
        return ds
    peak = float(np.max(np.abs(tq))) if tq.size else 0.0
    if mode == "ignore" or (mode == "auto" and peak <= ASSIST_INPUT_MIN_NM):
        why = ("--assist-torque ignore" if mode == "ignore"
               else f"it is {peak:.3g} N m at most (<= {ASSIST_INPUT_MIN_NM:g})")
        ds.inputs = {k: v for k, v in ds.inputs.items() if k != "assist_torque"}
        ds.notes.append(f"assistance torque not an input ({why}): the curvature is the only input")
    else:
        ds.notes.append(f"assistance torque (up to {peak:.3g} N m) is a second input: the curvature channel is "
                        f"the driver-vehicle-road loop without the assistance")
    return ds


def join_segments(datasets: Sequence[Dataset], source: str | None = None, rel_tol: float = 1e-6) -> Dataset:
    """Several datasets as the segments of one (the parts of one trial, fitted jointly).

    Each input keeps its own segments (one initial state each in the fit); the result has their
    samples in time order, :attr:`Dataset.bounds` over all of them and the common sample time.

    Parameters
    ----------
    datasets : sequence of Dataset
        At least one; the same outputs and sample time [s] (within ``rel_tol``), each starting
        after the previous one ends (the session time base: ``t`` [s] keeps increasing).
    source : str, optional
        Name of the joined data (default: the sources joined by ``" + "``).
    rel_tol : float, default 1e-6
        Relative tolerance on the sample times.

    Returns
    -------
    Dataset
        ``t``, ``curvature`` and every output of shape (sum N_k,); ``sha256`` of the first part
        (each part's in ``window["parts"]`` and the notes).

    Raises
    ------
    DatasetError
        No dataset, outputs or sample times that differ, parts that overlap in time.
    """
    ds = list(datasets)
    if not ds:
        raise DatasetError("join: no dataset to join")
    if len(ds) == 1:
        return ds[0]
    first = ds[0]
    names = sorted(first.outputs)
    dt = first.dt
    for d in ds[1:]:
        if sorted(d.outputs) != names:
            raise DatasetError(f"join: {d.source} has outputs {', '.join(sorted(d.outputs))}, {first.source} has "
                               f"{', '.join(names)}")
        if not abs(d.dt - dt) <= rel_tol * abs(dt):
            raise DatasetError(f"join: {d.source} is sampled at {d.dt:g} s, {first.source} at {dt:g} s")
    for a, b in zip(ds, ds[1:]):
        if not b.t[0] > a.t[-1]:
            raise DatasetError(f"join: {b.source} starts at t = {float(b.t[0]):.3f} s, before {a.source} ends "
                               f"({float(a.t[-1]):.3f} s): parts must follow each other in time")
    bounds, offset = [0], 0
    for d in ds:
        bounds += [offset + int(x) for x in d.segment_bounds[1:]]
        offset += d.samples
    notes = []
    for k, d in enumerate(ds, 1):
        notes.append(f"part {k}: {d.source} ({d.samples} samples, {float(d.t[0]):.3f}..{float(d.t[-1]):.3f} s, "
                     f"{len(d.segments)} segment(s))")
        notes += [f"part {k}: {n}" for n in d.notes]
    parts = [{"source": d.source, "sha256": d.sha256, "samples": d.samples, "window": dict(d.window)} for d in ds]
    # a part without an input another part has: its torque stayed within ASSIST_INPUT_MIN_NM of 0
    # (assist_input's rule dropped it), so 0 stands for it
    ins = sorted({k for d in ds for k in d.inputs})
    for k in ins:
        zero = [d.source for d in ds if k not in d.inputs]
        if zero:
            notes.append(f"{k}: 0 in {', '.join(zero)} (not an input there)")
    inputs = {k: np.concatenate([d.inputs.get(k, np.zeros(d.samples)) for d in ds]) for k in ins}
    return Dataset(t=np.concatenate([d.t for d in ds]), curvature=np.concatenate([d.curvature for d in ds]),
                   outputs={o: np.concatenate([d.outputs[o] for d in ds]) for o in first.outputs},
                   source=source or " + ".join(d.source for d in ds), sha256=first.sha256, notes=notes,
                   bounds=np.asarray(bounds, int), sample_time=dt, window={"parts": parts}, inputs=inputs)


def sha256_file(path: str | Path) -> str:
    """SHA-256 of a file's bytes, read in 1 MiB blocks: the provenance of a dataset.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    str
        The digest, 64 hex digits.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_HEAD = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\[\s*([^\]]*)\s*\])?\s*$")


def _parse_header(cells: list[str], where: str) -> list[str | None]:
    """Column names in order; ``None`` for a column of an ``ecopilot simulate --csv`` file that
    identification does not use (ignored, with a note by the caller)."""
    from ..simulation.signals import SIGNAL_UNITS

    names: list[str | None] = []
    for j, cell in enumerate(cells):
        m = _HEAD.match(cell)
        if not m:
            raise DatasetError(f"{where}: header column {j + 1}: cannot read {cell!r} (expected a name, "
                               "optionally followed by [unit])")
        name, unit = m.group(1), m.group(2)
        if name not in COLUMN_UNITS and name in SIGNAL_UNITS:
            names.append(None)
            continue
        if name not in COLUMN_UNITS:
            raise DatasetError(f"{where}: header column {j + 1}: unknown column {name!r}; known: "
                               f"{', '.join(COLUMN_UNITS)}")
        if unit is not None:
            want = COLUMN_UNITS[name]
            if unit.strip().lower() not in _UNIT_ALIASES[want] | {want.lower()}:
                raise DatasetError(f"{where}: header column {j + 1}: {name} is in {unit!r}, expected SI {want!r}")
        if name in names:
            raise DatasetError(f"{where}: header column {j + 1}: duplicate column {name!r}")
        names.append(name)
    missing = [c for c in REQUIRED_CSV if c not in names]
    if missing:
        raise DatasetError(f"{where}: missing column(s) {', '.join(missing)} (has {', '.join(names)})")
    return names


def read_csv(path: str | Path, resample: str = "auto",
             progress: Callable[[str, float], None] | None = None) -> Dataset:
    """Read an identification CSV (see the module docstring).

    Parameters
    ----------
    path : str or Path
        CSV file with SI units in the header.
    resample : {"auto", "reject"}, default "auto"
        Non-uniform time: ``"auto"`` resamples linearly (with a note), ``"reject"`` raises.
    progress : callable, optional
        ``progress(stage, fraction)``.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        Unreadable file, bad header (unknown/missing column, wrong unit), a row with a wrong number
        of fields, a value that is not a number or not finite (row = file line, column named),
        time not increasing, non-uniform sampling with ``resample="reject"``.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{p}: cannot read ({exc})") from None
    lines = text.splitlines()
    header_line = None
    for i, line in enumerate(lines):
        if line.strip() and not line.lstrip().startswith("#"):
            header_line = i
            break
    if header_line is None:
        raise DatasetError(f"{p}: empty file (no header)")
    header = next(csv.reader([lines[header_line]]))
    names = _parse_header(header, str(p))
    labels = [h.split("[")[0].strip() for h in header]
    ncol = len(names)
    data_lines = [(i + 1, ln) for i, ln in enumerate(lines[header_line + 1:], start=header_line + 1)
                  if ln.strip() and not ln.lstrip().startswith("#")]
    if not data_lines:
        raise DatasetError(f"{p}: no data rows after the header")
    rows = np.array([r for r, _ in data_lines])
    arr = None
    try:
        arr = np.loadtxt(io.StringIO("\n".join(ln for _, ln in data_lines)), delimiter=",", ndmin=2)
        if arr.shape[1] != ncol:
            arr = None
    except ValueError:
        arr = None
    if arr is None:   # locate the offending row and column
        arr = np.empty((len(data_lines), ncol))
        for k, (row, ln) in enumerate(data_lines):
            cells = next(csv.reader([ln]))
            if len(cells) != ncol:
                raise DatasetError(f"{p}: line {row}: {len(cells)} fields, the header has {ncol}")
            for j, c in enumerate(cells):
                try:
                    arr[k, j] = float(c)
                except ValueError:
                    raise DatasetError(f"{p}: line {row}, column {labels[j]}: {c.strip()!r} is not a number") from None
            if progress and k % 20000 == 0:
                progress("read", k / len(data_lines))
    finite = np.isfinite(arr) | np.array([n is None for n in names])[None, :]
    if not finite.all():
        k, j = map(int, np.argwhere(~finite)[0])
        raise DatasetError(f"{p}: line {rows[k]}, column {labels[j]}: {float(arr[k, j])!r} is not finite "
                           "(NaN/inf rows are not accepted; remove or fill them)")
    if progress:
        progress("read", 1.0)
    cols = {n: arr[:, j] for j, n in enumerate(names) if n is not None}
    t = cols.pop("t")
    u = cols.pop("curvature")
    ins = {k: cols.pop(k) for k in list(cols) if k in EXTRA_INPUT_UNITS}
    _check_uniform(t, str(p), resample, rows)   # raises with the file line when needed
    ignored = [lab for lab, n in zip(labels, names) if n is None]
    notes = [f"ignored simulator columns not used for identification: {', '.join(ignored)}"] if ignored else None
    return from_arrays(t, u, cols, source=str(p), sha256=sha256_file(p), resample=resample, notes=notes,
                       inputs=ins)


def write_csv(ds: Dataset, path: str | Path) -> Path:
    """Write ``ds`` as an identification CSV with SI units in the header.

    Parameters
    ----------
    ds : Dataset
        The data (one segment).
    path : str or Path
        Output file (overwritten).

    Returns
    -------
    Path
        The written file.
    """
    p = Path(path)
    names = ["t", "curvature"] + list(ds.inputs) + list(ds.outputs)
    head = ",".join(f"{n} [{COLUMN_UNITS[n]}]" for n in names)
    arr = np.column_stack([ds.t, ds.curvature] + [ds.inputs[k] for k in ds.inputs] + [ds.outputs[k] for k in ds.outputs])
    np.savetxt(p, arr, delimiter=",", header=head, comments="", fmt="%.10g")
    return p
