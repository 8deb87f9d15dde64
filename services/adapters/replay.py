"""Replay adapter: plays a recorded participant's torque and curvature back as a live source.

A new assistance design can then be tried against real recorded driving: the
replay publishes the recorded driver torque, steering angle/rate and road
curvature on the bus exactly like a live adapter, and records what the
assistance (after the safety supervisor) would have applied.

Sources behind one interface (:class:`Recording`: sorted time stamps and
per-channel arrays):

* :func:`recording_from_arrays` - numpy arrays;
* :func:`recording_from_csv` - a CSV file whose header names the channels
  (``t`` [s], ``driver_torque`` [N m], ``curvature`` [1/m], optional ``angle``
  [rad], ``rate`` [rad/s], ``s`` [m] and ``vehicle.<field>`` columns);
* :func:`recording_from_mcap` - an ecopilot MCAP recording, read with the recorder
  room's reader (``services.recorder.reader.iter_messages``); a torn file (no
  summary) is read up to the tear with ``mcap``'s stream reader.

Playback is sample-and-hold at the recorded instants (no interpolation, so a
replayed sample is always one that was really recorded), paced by a clock
(real time by default, ``speed`` times faster if asked).
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..errors import InputError
from .contract import VEHICLE_FIELDS, InputFrame, OutputFrame

BASE_CHANNELS = ("driver_torque", "angle", "rate", "curvature", "s")


@dataclass
class Recording:
    """Recorded channels on a common time base.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Strictly increasing time stamps [s].
    channels : dict of str -> ndarray, shape (n,)
        Channel values (names of :data:`BASE_CHANNELS` or ``vehicle.<field>``), SI.
    source : str
        Where it came from (file name), for messages.
    """

    t: np.ndarray
    channels: dict[str, np.ndarray]
    source: str = "<arrays>"

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, float)
        if self.t.ndim != 1 or self.t.size < 1:
            raise InputError(f"{self.source}: t must be a 1-D array with at least one sample, shape {self.t.shape}")
        if not np.all(np.isfinite(self.t)):
            i = int(np.flatnonzero(~np.isfinite(self.t))[0])
            raise InputError(f"{self.source}: t[{i}] = {float(self.t[i])!r} is not finite")
        d = np.diff(self.t)
        if np.any(d <= 0):
            i = int(np.flatnonzero(d <= 0)[0]) + 1
            raise InputError(f"{self.source}: t must increase strictly, t[{i}] = {float(self.t[i])!r} <= t[{i - 1}]")
        for name, v in list(self.channels.items()):
            if name not in BASE_CHANNELS and not (name.startswith("vehicle.") and name[8:] in VEHICLE_FIELDS):
                raise InputError(f"{self.source}: unknown channel {name!r}")
            a = np.asarray(v, float)
            if a.shape != self.t.shape:
                raise InputError(f"{self.source}: channel {name} has shape {a.shape}, t has {self.t.shape}")
            if not np.all(np.isfinite(a)):
                i = int(np.flatnonzero(~np.isfinite(a))[0])
                raise InputError(f"{self.source}: {name}[{i}] = {float(a[i])!r} is not finite")
            self.channels[name] = a
        if "driver_torque" not in self.channels:
            raise InputError(f"{self.source}: a recording needs a driver_torque channel")

    @property
    def duration(self) -> float:
        """Recorded span [s]."""
        return float(self.t[-1] - self.t[0])

    def frame(self, i: int) -> InputFrame:
        """The i-th recorded sample as an :class:`InputFrame` (time relative to the first sample)."""
        ch = self.channels
        f = InputFrame(
            t=float(self.t[i] - self.t[0]),
            driver_torque=float(ch["driver_torque"][i]),
            angle=float(ch["angle"][i]) if "angle" in ch else 0.0,
            rate=float(ch["rate"][i]) if "rate" in ch else 0.0,
            curvature=float(ch["curvature"][i]) if "curvature" in ch else None,
            s=float(ch["s"][i]) if "s" in ch else 0.0,
            seq=i + 1,
        )
        for name, a in ch.items():
            if name.startswith("vehicle."):
                f.vehicle[name[8:]] = float(a[i])
        return f


def recording_from_arrays(t, **channels) -> Recording:
    """Build a :class:`Recording` from arrays (``vehicle__speed=`` for ``vehicle.speed``)."""
    return Recording(np.asarray(t, float), {k.replace("__", "."): np.asarray(v, float) for k, v in channels.items()})


def recording_from_csv(path: str | Path) -> Recording:
    """Read a CSV recording (header row of channel names, one sample per row; ``#`` lines skipped)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InputError(f"replay file {str(p)!r} does not exist") from None
    rows = [r for r in csv.reader(ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#"))]
    if len(rows) < 2:
        raise InputError(f"{p}: needs a header row and at least one sample")
    header = [h.strip() for h in rows[0]]
    if "t" not in header:
        raise InputError(f"{p}: header has no 't' column: {header}")
    data = np.empty((len(rows) - 1, len(header)))
    for r, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise InputError(f"{p}:{r}: {len(row)} fields, header has {len(header)}")
        for c, v in enumerate(row):
            try:
                data[r - 2, c] = float(v)
            except ValueError:
                raise InputError(f"{p}:{r}: column {header[c]} = {v!r} is not a number") from None
    cols = {h: data[:, i] for i, h in enumerate(header)}
    t = cols.pop("t")
    return Recording(t, cols, source=str(p))


def recording_from_messages(messages: Iterable[tuple[float, str, object]], source: str = "<messages>") -> Recording:
    """Build a recording from ``(t, topic, message)`` with ecopilot DriverInput/RoadPreview/VehicleState.

    ``topic`` is the key (``.../driver/input``, ``.../road/preview``, ``.../vehicle/state``);
    the time base is the driver input's; curvature and vehicle fields are held from the
    latest message at or before each driver sample.
    """
    drv: list[tuple[float, float, float, float]] = []
    road: list[tuple[float, float, float]] = []
    veh: list[tuple[float, dict[str, float]]] = []
    for t, topic, msg in messages:
        if topic.endswith("driver/input"):
            drv.append((t, msg.torque, msg.angle, msg.rate))
        elif topic.endswith("road/preview"):
            road.append((t, msg.curvature, msg.s))
        elif topic.endswith("vehicle/state"):
            veh.append((t, {k: float(getattr(msg, k)) for k in VEHICLE_FIELDS}))
    if not drv:
        raise InputError(f"{source}: no driver/input messages to replay")
    drv.sort(key=lambda r: r[0])
    # drop duplicate stamps (keep the first)
    dedup = [drv[0]] + [b for a, b in zip(drv, drv[1:]) if b[0] > a[0]]
    t = np.array([r[0] for r in dedup])
    ch: dict[str, np.ndarray] = {
        "driver_torque": np.array([r[1] for r in dedup]),
        "angle": np.array([r[2] for r in dedup]),
        "rate": np.array([r[3] for r in dedup]),
    }

    def hold(series_t, values):
        idx = np.searchsorted(np.asarray(series_t), t, side="right") - 1
        idx = np.clip(idx, 0, len(values) - 1)
        return np.asarray(values)[idx]

    if road:
        road.sort(key=lambda r: r[0])
        ch["curvature"] = hold([r[0] for r in road], [r[1] for r in road])
        ch["s"] = hold([r[0] for r in road], [r[2] for r in road])
    if veh:
        veh.sort(key=lambda r: r[0])
        for k in VEHICLE_FIELDS:
            ch[f"vehicle.{k}"] = hold([r[0] for r in veh], [r[1][k] for r in veh])
    return Recording(t, ch, source=source)


def recording_from_mcap(path: str | Path) -> Recording:
    """Read an ecopilot MCAP recording (see module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"replay file {str(p)!r} does not exist")
    try:
        from ..recorder.reader import iter_messages
    except ImportError:
        iter_messages = None
    if iter_messages is not None:
        try:
            msgs = [(r.log_time / 1e9, r.topic, r.message) for r in iter_messages(p)]
            return recording_from_messages(msgs, source=str(p))
        except InputError:
            raise
        except Exception:  # a torn file (no summary): the stream reader reads up to the tear
            pass
    return recording_from_messages(_read_mcap_direct(p), source=str(p))


def _read_mcap_direct(p: Path):
    from mcap.stream_reader import StreamReader

    from schemas import driver_pb2, vehicle_pb2

    types = {"driver/input": driver_pb2.DriverInput, "road/preview": vehicle_pb2.RoadPreview,
             "vehicle/state": vehicle_pb2.VehicleState}
    channels: dict[int, tuple[str, type]] = {}
    with p.open("rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                kind = type(rec).__name__
                if kind == "Channel":
                    for suffix, cls in types.items():
                        if rec.topic.endswith(suffix):
                            channels[rec.id] = (rec.topic, cls)
                elif kind == "Message" and rec.channel_id in channels:
                    topic, cls = channels[rec.channel_id]
                    msg = cls()
                    try:
                        msg.ParseFromString(rec.data)
                    except Exception:
                        continue
                    yield rec.log_time / 1e9, topic, msg
        except Exception as exc:  # a torn file: replay what was read up to the tear
            if not channels:
                raise InputError(f"{p}: not a readable MCAP file: {exc}") from None


@dataclass
class ReplaySource:
    """Plays a :class:`Recording` back; implements :class:`~services.adapters.contract.Source`.

    Parameters
    ----------
    recording : Recording
        What to play.
    speed : float
        Playback speed factor (1 = real time).
    loop : bool
        Start again at the end (else :meth:`read` returns None once finished).
    clock : callable
        Monotonic clock [s].
    """

    recording: Recording
    speed: float = 1.0
    loop: bool = False
    clock: Callable[[], float] = time.monotonic
    applied_t: list[float] = field(default_factory=list)
    applied_torque: list[float] = field(default_factory=list)
    name: str = "replay"

    def __post_init__(self) -> None:
        if not (isinstance(self.speed, (int, float)) and math.isfinite(self.speed) and self.speed > 0):
            raise InputError(f"replay.speed must be a finite number > 0, got {self.speed!r}")
        self.has_vehicle = any(k.startswith("vehicle.") for k in self.recording.channels)
        self.has_road = "curvature" in self.recording.channels
        self._start: float | None = None
        self._next = 0
        self._laps = 0

    @property
    def finished(self) -> bool:
        """True once the whole recording was played (never with ``loop``)."""
        return not self.loop and self._next >= len(self.recording.t)

    def open(self) -> None:
        self._start = self.clock()
        self._next = 0

    def read(self, timeout: float) -> InputFrame | None:
        """The newest recorded sample due by now; waits up to ``timeout`` s for the next one."""
        if self._start is None:
            self.open()
        rec = self.recording
        t_rel = rec.t - rec.t[0]
        deadline = self.clock() + max(0.0, timeout)
        while True:
            if self._next >= len(t_rel):
                if not self.loop:
                    return None
                self._laps += 1
                self._start += (t_rel[-1] + (t_rel[1] - t_rel[0] if len(t_rel) > 1 else 0.0)) / self.speed
                self._next = 0
            elapsed = (self.clock() - self._start) * self.speed
            i = int(np.searchsorted(t_rel, elapsed, side="right")) - 1
            if i >= self._next:
                self._next = i + 1
                f = rec.frame(i)
                f.seq = self._laps * len(t_rel) + i + 1
                return f
            wait = (t_rel[self._next] - elapsed) / self.speed
            left = deadline - self.clock()
            if left <= 0:
                return None
            time.sleep(max(0.0, min(wait, left)))

    def write(self, out: OutputFrame) -> None:
        """Record the torque the assistance would have applied [N m]."""
        self.applied_t.append(out.t)
        self.applied_torque.append(out.torque)

    def close(self) -> None:
        pass
