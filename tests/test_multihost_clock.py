"""Clock offsets between hosts (services/bus/clock.py): the NTP core, and the queryable over zenoh."""

from __future__ import annotations

import random

import pytest

from services.bus.clock import best_offset, clock_key, ntp_offset
from services.errors import InputError

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)


def _exchange(rng, offset_ns, out_ns, back_ns, serve_ns, t0):
    """One round trip against a host whose clock reads ours + offset; one-way delays given."""
    t1 = t0 + out_ns + offset_ns
    t2 = t1 + serve_ns
    t3 = t2 - offset_ns + back_ns
    return t0, t1, t2, t3


def test_ntp_offset_exact_with_symmetric_paths():
    for off in (0, 1_234_567, -9_876_543_210):
        t = _exchange(None, off, 2_000_000, 2_000_000, 50_000, 10**18)
        o, d = ntp_offset(*t)
        assert o == off and d == 4_000_000


def test_asymmetry_error_is_half_the_difference_and_best_of_least_delay():
    o, d = ntp_offset(*_exchange(None, 5_000, 3_000_000, 1_000_000, 0, 0))
    assert o == 5_000 + (3_000_000 - 1_000_000) / 2 and d == 4_000_000
    rng = random.Random(3)
    ex = []
    for k in range(50):   # queueing delays on either way; one exchange nearly symmetric and fast
        a, b = rng.uniform(1e6, 20e6), rng.uniform(1e6, 20e6)
        ex.append(_exchange(rng, -777_000, int(a), int(b), 10_000, k * 10**8))
    ex.append(_exchange(rng, -777_000, 500_000, 510_000, 10_000, 99 * 10**8))
    est = best_offset("simulator", ex)
    assert est.samples == 51 and est.delay_ns == pytest.approx(1_010_000)
    assert abs(est.offset_ns - (-777_000)) <= est.error_ns
    # the bound holds for every single exchange too (error <= delay / 2)
    for e in ex:
        off, dl = ntp_offset(*e)
        assert abs(off + 777_000) <= dl / 2 + 1e-6
    with pytest.raises(ValueError, match="no exchange"):
        best_offset("x", [])


def test_offsets_metadata_strings():
    from services.bus.clock import OffsetEstimate, offsets_metadata

    m = offsets_metadata({"control": OffsetEstimate("control", -1.5e6, 5e6, 2.5e6, 8)}, "recording", 42)
    assert m == {"reference_host": "recording", "measured_ns": "42", "hosts": "control",
                 "control_offset_ns": "-1500000", "control_error_ns": "2500000", "control_delay_ns": "5000000",
                 "control_samples": "8"}
    none = offsets_metadata({}, "recording", 42)
    assert none["hosts"] == "" and "no offsets measured" in none["note"]


def test_clock_key_checks_chunks():
    assert clock_key("lab", "control") == "ecopilot/lab/clock/host/control"
    assert clock_key("lab") == "ecopilot/lab/clock/host/*"
    with pytest.raises(InputError):
        clock_key("lab", "a/b")


def test_queryable_answers_with_its_clock_over_a_router():
    """Two processes' worth of sessions on one router: a skewed host clock is measured back."""
    from services.bus.clock import measure_offsets, serve
    from services.bus.config import open_session
    from services.runtime.router import spawn_router

    skew = 3_250_000_000   # the served host's clock runs 3.25 s ahead
    import time

    with spawn_router() as r:
        a = open_session(r.endpoint)
        b = open_session(r.endpoint)
        try:
            q = serve(a, "clk", "simulator", clock=lambda: time.time_ns() + skew)
            deadline = time.monotonic() + 20
            res = {}
            while "simulator" not in res and time.monotonic() < deadline:   # until the queryable is routed
                res = measure_offsets(b, "clk", rounds=4, timeout=1.0)
            est = res["simulator"]
            assert abs(est.offset_ns - skew) <= est.error_ns + 1e5
            assert est.samples >= 1
            q.undeclare()
        finally:
            a.close()
            b.close()
