"""Tracks: centre lines with curvature along the path.

A track is sampled at increasing path abscissae ``s`` [m] with the centre line
``x, y`` [m], ``heading`` [rad] and ``curvature`` [1/m] (positive to the left).
Curvature between samples is interpolated linearly; past the end of an open
track the road is taken as straight (curvature 0), and a closed track wraps.

CSV files have the columns ``s,x,y,heading,curvature`` (any order, extra columns
ignored), ``#`` comment lines and blank lines allowed. Repeated points (equal
``s``, as SCANeR exports contain) are merged by averaging; a decreasing ``s`` is
an error naming the line.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import InputError

COLUMNS = ("s", "x", "y", "heading", "curvature")


class TrackError(InputError):
    """A track file or track argument is invalid (the message names file, line and field)."""


@dataclass(frozen=True)
class Track:
    """A road centre line.

    Parameters
    ----------
    name : str
        Track name (file stem or built-in name).
    s, x, y, heading, curvature : ndarray, shape (N,)
        Path abscissa [m] (strictly increasing, starting anywhere), centre line [m],
        heading [rad], curvature [1/m] (left positive).
    closed : bool, default False
        True when the end joins the start (curvature then wraps around).
    source : str, default ""
        Where it came from (file path or ``builtin:<name>``).
    notes : tuple of str, default ()
        What the loader did to the data (merged repeated points, ...).
    """

    name: str
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    closed: bool = False
    source: str = ""
    notes: tuple[str, ...] = field(default=())

    @property
    def length(self) -> float:
        """Path length [m]."""
        return float(self.s[-1] - self.s[0])

    def curvature_at(self, s: float | np.ndarray) -> np.ndarray:
        """Curvature at path distances from the track start (vectorised).

        Parameters
        ----------
        s : float or ndarray, any shape
            Distance along the path from the track start [m].

        Returns
        -------
        ndarray, shape of ``s``
            Curvature [1/m], linearly interpolated; 0 past the ends of an open track, wrapped on a
            closed one.
        """
        q = np.asarray(s, dtype=float) + self.s[0]
        if self.closed:
            q = self.s[0] + np.mod(q - self.s[0], self.length)
            return np.interp(q, self.s, self.curvature)
        return np.interp(q, self.s, self.curvature, left=0.0, right=0.0)

    def preview(self, s: float | np.ndarray, distances: Iterable[float]) -> np.ndarray:
        """Curvature ahead of path positions.

        Parameters
        ----------
        s : float or ndarray, shape (M,)
            Distances along the path from the track start [m].
        distances : iterable of float, length P
            Look-ahead distances [m].

        Returns
        -------
        ndarray, shape (M, P)
            Curvature [1/m] at ``s[i] + distances[j]``.
        """
        d = np.asarray(list(distances), dtype=float)
        return self.curvature_at(np.add.outer(np.atleast_1d(np.asarray(s, dtype=float)), d))

    def summary(self) -> dict:
        """Length and curvature range, for reports.

        Returns
        -------
        dict
            ``name``, ``source``, ``length_m`` [m], ``points``, ``curvature_min``,
            ``curvature_max`` [1/m], ``closed`` and ``notes``.
        """
        return {
            "name": self.name, "source": self.source, "length_m": self.length, "points": int(self.s.size),
            "curvature_min": float(self.curvature.min()), "curvature_max": float(self.curvature.max()),
            "closed": self.closed, "notes": list(self.notes),
        }


def _float(text: str, path: str, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise TrackError(f"{path}: line {line}: column {column!r} is not a number: {text.strip()!r}") from None
    if not math.isfinite(value):
        raise TrackError(f"{path}: line {line}: column {column!r} is not finite: {text.strip()!r}")
    return value


def load_track(path: str | Path, name: str | None = None) -> Track:
    """Load a track CSV file (see the module doc).

    Parameters
    ----------
    path : str or Path
        CSV file with the columns ``s,x,y,heading,curvature`` ([m], [m], [m], [rad], [1/m]).
    name : str, optional
        Track name (default: the file stem).

    Returns
    -------
    Track
        Repeated points merged (noted in ``notes``); ``closed`` when the ends are within 1 m.

    Raises
    ------
    TrackError
        Naming the file, line and column of the first bad value.
    """
    p = Path(path)
    if not p.is_file():
        raise TrackError(f"track file {str(p)!r} does not exist")
    src = str(p)
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    header_line = 0
    with p.open(newline="", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            text = raw.strip()
            if not text or text.startswith("#"):
                continue
            cells = next(csv.reader([text]))
            if header is None:
                header = [c.strip().lower() for c in cells]
                header_line = lineno
                continue
            rows.append((lineno, cells))
    if header is None:
        raise TrackError(f"{src}: the file is empty (no header line with columns {', '.join(COLUMNS)})")
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise TrackError(f"{src}: line {header_line}: missing column(s) {', '.join(missing)}; "
                         f"found {', '.join(header)}")
    if len(rows) < 2:
        raise TrackError(f"{src}: needs at least 2 data rows, found {len(rows)}")
    idx = [header.index(c) for c in COLUMNS]
    data = np.empty((len(rows), 5))
    for i, (lineno, cells) in enumerate(rows):
        if len(cells) < len(header):
            raise TrackError(f"{src}: line {lineno}: {len(cells)} values, expected {len(header)}")
        for j, (col, k) in enumerate(zip(COLUMNS, idx)):
            data[i, j] = _float(cells[k], src, lineno, col)
    ds = np.diff(data[:, 0])
    bad = np.flatnonzero(ds < 0)
    if bad.size:
        i = bad[0] + 1
        raise TrackError(f"{src}: line {rows[i][0]}: s decreases ({data[i - 1, 0]} then {data[i, 0]}); "
                         "s must be non-decreasing")
    notes: list[str] = []
    if np.any(ds == 0):
        # merge runs of equal s by averaging (heading averaged on the circle)
        uniq, start, counts = np.unique(data[:, 0], return_index=True, return_counts=True)
        sums = np.add.reduceat(data, start, axis=0)
        merged = sums / counts[:, None]
        hs = np.add.reduceat(np.sin(data[:, 3]), start)
        hc = np.add.reduceat(np.cos(data[:, 3]), start)
        merged[:, 3] = np.arctan2(hs, hc)
        notes.append(f"merged {data.shape[0] - uniq.size} repeated points (equal s) by averaging")
        data = merged
    if data.shape[0] < 2:
        raise TrackError(f"{src}: fewer than 2 distinct s values")
    closed = bool(np.hypot(data[-1, 1] - data[0, 1], data[-1, 2] - data[0, 2]) < 1.0 and data[-1, 0] - data[0, 0] > 10.0)
    return Track(
        name=name or p.stem, s=data[:, 0].copy(), x=data[:, 1].copy(), y=data[:, 2].copy(),
        heading=data[:, 3].copy(), curvature=data[:, 4].copy(), closed=closed, source=src, notes=tuple(notes),
    )


def save_track(track: Track, path: str | Path) -> None:
    """Write a track as CSV with a units comment.

    Parameters
    ----------
    track : Track
        The track to write.
    path : str or Path
        Output CSV file (overwritten).
    """
    with Path(path).open("w", encoding="utf-8") as fh:
        fh.write(f"# {track.name}: s [m], x [m], y [m], heading [rad], curvature [1/m] (left positive)\n")
        fh.write(",".join(COLUMNS) + "\n")
        for row in zip(track.s, track.x, track.y, track.heading, track.curvature):
            fh.write("%.4f,%.4f,%.4f,%.6f,%.9f\n" % row)


# ---------------------------------------------------------------------------------------------
# Built-in tracks, made from straights, clothoids (curvature linear in s) and arcs.

#: Segments of the built-in test circuit: (length [m], curvature at start, curvature at end).
CIRCUIT_SEGMENTS: tuple[tuple[float, float, float], ...] = (
    (100.0, 0.0, 0.0),
    (50.0, 0.0, 0.002), (220.0, 0.002, 0.002), (50.0, 0.002, 0.0),        # very gentle left
    (80.0, 0.0, 0.0),
    (60.0, 0.0, -0.010), (150.0, -0.010, -0.010), (60.0, -0.010, 0.0),   # right, R = 100 m
    (60.0, 0.0, 0.0),
    (50.0, 0.0, 0.020), (100.0, 0.020, 0.020), (50.0, 0.020, 0.0),       # left, R = 50 m
    (120.0, 0.0, 0.0),
    (40.0, 0.0, 0.038), (60.0, 0.038, 0.038), (40.0, 0.038, 0.0),        # tight left, R = 26 m
    (90.0, 0.0, 0.0),
    (60.0, 0.0, -0.005), (200.0, -0.005, -0.005), (60.0, -0.005, 0.0),   # long right, R = 200 m
    (50.0, 0.0, 0.0),
    (40.0, 0.0, 0.015), (80.0, 0.015, 0.015), (40.0, 0.015, -0.015),     # S-bend through a clothoid
    (80.0, -0.015, -0.015), (40.0, -0.015, 0.0),
    (150.0, 0.0, 0.0),
)


def track_from_segments(name: str, segments: Iterable[tuple[float, float, float]], step: float = 0.5) -> Track:
    """Build a track from piecewise-linear curvature segments.

    Heading and position are integrated exactly for the piecewise-linear curvature
    (heading by the trapezoid rule, which is exact for linear curvature; position by
    Simpson's rule on each step).

    Parameters
    ----------
    name : str
        Track name (``source`` becomes ``builtin:<name>``).
    segments : iterable of (float, float, float)
        ``(length [m], curvature at start [1/m], curvature at end [1/m])``; lengths > 0, the
        curvature continuous from one segment to the next.
    step : float, default 0.5
        Sampling step along the path [m].

    Returns
    -------
    Track
        Open track starting at the origin heading along x.
    """
    s_nodes = [0.0]
    k_nodes = []
    for length, k0, k1 in segments:
        if not (length > 0 and math.isfinite(length)):
            raise TrackError(f"segment length must be > 0, got {length!r}")
        if not k_nodes:
            k_nodes.append(k0)
        elif abs(k_nodes[-1] - k0) > 1e-12:
            raise TrackError(f"curvature jumps from {k_nodes[-1]} to {k0} at s = {s_nodes[-1]}")
        s_nodes.append(s_nodes[-1] + length)
        k_nodes.append(k1)
    s = np.arange(0.0, s_nodes[-1] + 1e-9, step)
    k = np.interp(s, s_nodes, k_nodes)
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * np.diff(s))])
    h_mid = heading[:-1] + np.diff(s) * (3 * k[:-1] + k[1:]) / 8.0
    ds = np.diff(s)
    dx = ds / 6.0 * (np.cos(heading[:-1]) + 4 * np.cos(h_mid) + np.cos(heading[1:]))
    dy = ds / 6.0 * (np.sin(heading[:-1]) + 4 * np.sin(h_mid) + np.sin(heading[1:]))
    x = np.concatenate([[0.0], np.cumsum(dx)])
    y = np.concatenate([[0.0], np.cumsum(dy)])
    return Track(name=name, s=s, x=x, y=y, heading=heading, curvature=k, closed=False, source=f"builtin:{name}")


def _builtin(name: str) -> Track:
    if name == "straight":
        return track_from_segments("straight", [(1000.0, 0.0, 0.0)])
    if name == "bend":
        # a 100 m straight, a clothoid into R = 100 m, 400 m of arc, out, 100 m straight
        return track_from_segments("bend", [(100.0, 0.0, 0.0), (50.0, 0.0, 0.01), (400.0, 0.01, 0.01),
                                            (50.0, 0.01, 0.0), (100.0, 0.0, 0.0)])
    if name == "circuit":
        return track_from_segments("circuit", CIRCUIT_SEGMENTS)
    raise TrackError(f"unknown built-in track {name!r}; built-in: {', '.join(BUILTIN)}")


BUILTIN = ("straight", "bend", "circuit")
_CACHE: dict[str, Track] = {}


def builtin_track(name: str) -> Track:
    """A built-in track (cached).

    Parameters
    ----------
    name : str
        One of :data:`BUILTIN`.

    Returns
    -------
    Track
    """
    if name not in _CACHE:
        _CACHE[name] = _builtin(name)
    return _CACHE[name]


def get_track(name_or_path: str | Path) -> Track:
    """A built-in track by name, or a CSV file by path.

    Parameters
    ----------
    name_or_path : str or Path
        A name of :data:`BUILTIN` or a CSV file.

    Returns
    -------
    Track
    """
    text = str(name_or_path)
    if text in BUILTIN:
        return builtin_track(text)
    if text.endswith(".csv") or "/" in text or Path(text).exists():
        return load_track(text)
    raise TrackError(f"track {text!r} is neither a built-in ({', '.join(BUILTIN)}) nor an existing CSV file")
