"""Micro-benchmark of the typed-sample encoding check (``python -m services.bus.bench [--quick]``, JSON).

Real zenoh samples (one session, delivered locally) of three kinds on one key: typed
(``application/protobuf;ecopilot.v1.VehicleState``), untyped (``zenoh/bytes``, a foreign publisher)
and of another type (``...DriverInput``). Per sample, best of 5 passes, in ns:

- ``typed_on_sample_ns``: :class:`TypedSubscriber`'s whole callback on a typed sample (check,
  decode, finite test, gap count, delivery to a no-op callback);
- ``typed_check_ns``: what the check adds on that path (``sample.encoding != expected`` minus an
  empty loop over the same samples), and ``typed_check_share`` = check / whole callback;
- ``typed_untyped_on_sample_ns``: the callback on an untyped sample (the check takes the slow path,
  the encoding's string);
- ``typed_wrong_type_on_sample_ns``: rejecting a sample of another type (no decode);
- ``typed_decode_ns``: ``decode`` alone (strict protobuf decode), for scale;
- ``typed_recorder_encoding_str_ns``: ``str(sample.encoding)``, the recorder's extra work per sample.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time


def _per_sample_ns(fn, samples, passes: int = 5) -> float:
    best = float("inf")
    for _ in range(passes):
        t0 = time.perf_counter_ns()
        for s in samples:
            fn(s)
        best = min(best, (time.perf_counter_ns() - t0) / len(samples))
    return best


def bench_typed(quick: bool = False) -> dict:
    """The figures of the module doc, measured now on this machine."""
    import logging

    import zenoh

    from schemas import driver_pb2, vehicle_pb2

    from .typed import TypedPublisher, TypedSubscriber, decode, encoding_of

    n = 5_000 if quick else 50_000
    bus_log = logging.getLogger("ecopilot.bus")
    level = bus_log.level
    bus_log.setLevel(logging.ERROR)   # the wrong-type samples are logged (rate limited): not timed
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    session = zenoh.open(conf)
    try:
        key = "ecopilot/benchtyped/vehicle/state"
        captured: list = []
        done = threading.Event()

        def keep(sample) -> None:
            captured.append(sample)
            if len(captured) == 3 * n:
                done.set()

        cap = session.declare_subscriber(key, keep)
        typed = TypedPublisher(session, key, vehicle_pb2.VehicleState, sender="bench")
        wrong = TypedPublisher(session, key, driver_pb2.DriverInput, sender="bench")
        raw = session.declare_publisher(key)
        for _ in range(n):
            typed.put(vehicle_pb2.VehicleState(speed=18.0, s=1.0, step=3, lateral_offset_cg=0.1))
        m = vehicle_pb2.VehicleState(speed=18.0, step=3)
        m.header.seq, m.header.sender = 1, "foreign"
        payload = m.SerializeToString()
        for _ in range(n):
            raw.put(payload)
        for _ in range(n):
            wrong.put(driver_pb2.DriverInput(torque=1.0))
        if not done.wait(60):
            raise RuntimeError(f"captured {len(captured)} of {3 * n} samples")
        cap.undeclare()
        s_typed, s_untyped, s_wrong = captured[:n], captured[n:2 * n], captured[2 * n:]
        sub = TypedSubscriber(session, "ecopilot/benchtyped/unused", vehicle_pb2.VehicleState,
                              lambda msg, k, t: None)
        sub._fixed_key = key
        expected = encoding_of(vehicle_pb2.VehicleState)
        on_typed = _per_sample_ns(sub._on_sample, s_typed)
        check = _per_sample_ns(lambda s: s.encoding != expected, s_typed)
        empty = _per_sample_ns(lambda s: None, s_typed)
        out = {
            "typed_samples": n,
            "typed_on_sample_ns": on_typed,
            "typed_check_ns": max(0.0, check - empty),
            "typed_check_share": max(0.0, check - empty) / on_typed,
            "typed_untyped_on_sample_ns": _per_sample_ns(sub._on_sample, s_untyped),
            "typed_wrong_type_on_sample_ns": _per_sample_ns(sub._on_sample, s_wrong),
            "typed_decode_ns": _per_sample_ns(
                lambda s: decode(vehicle_pb2.VehicleState, s.payload.to_bytes()), s_typed) - empty,
            "typed_recorder_encoding_str_ns": _per_sample_ns(lambda s: str(s.encoding), s_typed) - empty,
        }
        st = sub.stats
        assert st.wrong_type == 5 * n and st.untyped == 5 * n and st.delivered == 10 * n, vars(st)
        sub.undeclare()
        return out
    finally:
        bus_log.setLevel(level)
        session.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.bus.bench", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    print(json.dumps(bench_typed(quick=args.quick), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
