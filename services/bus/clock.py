"""Clock offsets between lab hosts, measured over zenoh (NTP-style round trips).

Every host runs a clock queryable (``python -m services.runtime.clock serve --rig R --host H --router EP``)
on ``ecopilot/<rig>/clock/host/<H>`` that answers a query with its wall clock (``time.time_ns()``)
at receipt (``t1``) and at reply (``t2``). The recording host sends the query at ``t0`` and takes
the reply at ``t3`` on its own wall clock; per round trip

    offset = ((t1 - t0) + (t2 - t3)) / 2      (the host's clock minus the recording host's)
    delay  = (t3 - t0) - (t2 - t1)            (the network round trip, the host's time excluded)

and, as NTP's clock filter does, the round trip of least delay gives the estimate (its error is
at most half that delay, plus the asymmetry of the path). ``python -m services.runtime.clock measure``
prints the offsets of every host that answers as JSON, for the trial's metadata.

The core (:func:`ntp_offset`, :func:`best_offset`) is pure; :func:`measure_offsets` and
:func:`serve` need a zenoh session.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

from . import keys


def clock_key(rig: str, host: str = "*") -> str:
    """``ecopilot/<rig>/clock/host/<host>`` (``host="*"``: every host's queryable)."""
    keys.check_chunk("rig", rig)
    if host != "*":
        keys.check_chunk("host", host)
    return f"{keys.ROOT}/{rig}/clock/host/{host}"


def ntp_offset(t0: int, t1: int, t2: int, t3: int) -> tuple[float, float]:
    """Offset and round-trip delay of one exchange.

    Parameters
    ----------
    t0 : query sent, local clock [ns]; t1 : query received, remote clock [ns];
    t2 : reply sent, remote clock [ns]; t3 : reply received, local clock [ns].

    Returns
    -------
    (offset, delay) : offset = remote clock - local clock [ns]; delay = network round trip [ns]
        (>= 0 unless the clocks moved during the exchange).
    """
    offset = ((t1 - t0) + (t2 - t3)) / 2.0
    delay = float((t3 - t0) - (t2 - t1))
    return offset, delay


@dataclass(frozen=True)
class OffsetEstimate:
    """Clock offset of one host to the measuring host.

    Attributes
    ----------
    host : the host's name; offset_ns : its clock minus ours [ns]; delay_ns : round trip of the
    exchange used [ns]; error_ns : bound on the offset error from the delay (delay / 2) [ns];
    samples : exchanges completed.
    """

    host: str
    offset_ns: float
    delay_ns: float
    error_ns: float
    samples: int

    def as_dict(self) -> dict:
        return {"host": self.host, "offset_ns": self.offset_ns, "delay_ns": self.delay_ns,
                "error_ns": self.error_ns, "samples": self.samples}


def best_offset(host: str, exchanges: list[tuple[int, int, int, int]]) -> OffsetEstimate:
    """The estimate from the exchange of least round-trip delay (NTP's clock filter).

    Parameters
    ----------
    exchanges : (t0, t1, t2, t3) per round trip [ns], see :func:`ntp_offset`; at least one.
    """
    if not exchanges:
        raise ValueError(f"clock offset of {host!r}: no exchange completed")
    pairs = [ntp_offset(*e) for e in exchanges]
    off, dly = min(pairs, key=lambda p: p[1])
    return OffsetEstimate(host, off, dly, max(dly, 0.0) / 2.0, len(pairs))


def serve(session, rig: str, host: str, clock=time.time_ns):
    """Declare ``host``'s clock queryable on ``session``; keep the returned queryable alive."""
    import zenoh

    key = clock_key(rig, host)

    def on_query(query) -> None:
        t1 = clock()
        body = {"host": host, "t1_ns": t1}
        body["t2_ns"] = clock()
        query.reply(key, zenoh.ZBytes(json.dumps(body).encode()))

    return session.declare_queryable(key, on_query)


def measure_offsets(session, rig: str, hosts: list[str] | None = None, rounds: int = 8,
                    timeout: float = 2.0, clock=time.time_ns) -> dict[str, OffsetEstimate]:
    """Offsets of the hosts that answer ``rounds`` queries each (all queryables, or ``hosts``).

    Returns host -> :class:`OffsetEstimate`; a host that never answered is absent.
    """
    exch: dict[str, list[tuple[int, int, int, int]]] = {}
    targets = [clock_key(rig, h) for h in hosts] if hosts else [clock_key(rig)]
    for _ in range(rounds):
        for key in targets:
            t0 = clock()
            for reply in session.get(key, timeout=timeout):
                t3 = clock()
                ok = reply.ok
                if ok is None:
                    continue
                try:
                    body = json.loads(ok.payload.to_bytes())
                    exch.setdefault(str(body["host"]), []).append((t0, int(body["t1_ns"]), int(body["t2_ns"]), t3))
                except (ValueError, KeyError, TypeError):
                    continue
    return {h: best_offset(h, e) for h, e in exch.items()}


def offsets_metadata(estimates: dict[str, OffsetEstimate], reference: str, measured_ns: int | None = None) -> dict:
    """The offsets as an MCAP metadata record (string values), e.g. ``clock_offsets`` of a trial.

    Keys: ``reference_host`` (the measuring host, whose clock ``log_time`` is on), ``measured_ns``,
    ``hosts`` (the hosts measured, comma-separated; empty when none answered, with a ``note``: a
    one-machine rig without clock services is not an error), and per host ``<host>_offset_ns``,
    ``<host>_error_ns``, ``<host>_delay_ns``, ``<host>_samples``.
    """
    meta = {"reference_host": reference, "measured_ns": str(measured_ns if measured_ns is not None else time.time_ns()),
            "hosts": ",".join(sorted(estimates))}
    if not estimates:
        meta["note"] = "no clock queryable answered: no offsets measured (one machine, or no clock service running)"
    for h, e in sorted(estimates.items()):
        meta.update({f"{h}_offset_ns": f"{e.offset_ns:.0f}", f"{h}_error_ns": f"{e.error_ns:.0f}",
                     f"{h}_delay_ns": f"{e.delay_ns:.0f}", f"{h}_samples": str(e.samples)})
    return meta


def estimates_of_metadata(meta: dict) -> dict[str, OffsetEstimate | None]:
    """The inverse of :func:`offsets_metadata`: per host of ``hosts``, its :class:`OffsetEstimate`
    (None for a host whose keys are missing or not numbers: named, not guessed).

    Parameters
    ----------
    meta : the ``clock_offsets`` metadata record (string values).

    Returns
    -------
    dict : host name -> OffsetEstimate (offset, delay and error in ns) or None.
    """
    out: dict[str, OffsetEstimate | None] = {}
    for h in filter(None, str(meta.get("hosts", "")).split(",")):
        try:
            out[h] = OffsetEstimate(h, float(meta[f"{h}_offset_ns"]), float(meta[f"{h}_delay_ns"]),
                                    float(meta[f"{h}_error_ns"]), int(meta[f"{h}_samples"]))
        except (KeyError, ValueError):
            out[h] = None
    return out
