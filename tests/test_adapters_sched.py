"""The adapter's own scheduling (``--rt-priority``/``--cpus``, ``adapter.rt_priority``/``adapter.cpus``).

The adapter is the process whose output reaches the wheel; a lab PC runs it ``SCHED_FIFO`` so that
a busy neighbour cannot delay a fade. Asked for and refused, it is reported and the adapter runs;
a value that is not a priority is an error naming the field, before anything starts.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from services.adapters.node import apply_sched
from services.errors import InputError

REPO = Path(__file__).resolve().parents[1]


def _args(rt=None, cpus=None):
    return argparse.Namespace(rt_priority=rt, cpus=cpus)


@pytest.mark.parametrize("rt, ad, field, value", [
    (100, {}, "--rt-priority", "100"),
    (-1, {}, "--rt-priority", "-1"),
    (None, {"rt_priority": "high"}, "adapter.rt_priority", "'high'"),
    (None, {"rt_priority": 2.5}, "adapter.rt_priority", "2.5"),
    (None, {"rt_priority": True}, "adapter.rt_priority", "True"),
])
def test_a_priority_that_is_not_one_is_an_error_naming_the_field_and_value(rt, ad, field, value):
    with pytest.raises(InputError) as e:
        apply_sched(_args(rt), ad)
    assert field in str(e.value) and value in str(e.value), e.value


def test_nothing_asked_changes_nothing():
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
    assert apply_sched(_args(), {}) == "default"
    assert apply_sched(_args(), {"rt_priority": 0}) == "default"
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before


def _adapter(*extra, profile=None):
    cmd = [sys.executable, "-m", "services.adapters.node", "--rig", "schedtest", "--router", "tcp/127.0.0.1:9",
           "--source", "udp", "--udp-listen", "127.0.0.1:0", *extra]
    if profile is not None:
        cmd += ["--profile", str(profile)]
    return cmd


def test_a_bad_profile_priority_exits_2_with_one_line(tmp_path):
    prof = tmp_path / "p.toml"
    prof.write_text('[adapter]\nrt_priority = 120\n')
    p = subprocess.run(_adapter(profile=prof), capture_output=True, text=True, cwd=REPO, timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        "adapter: error: adapter.rt_priority must be an integer in 1..99 (or 0: default scheduling), got 120"]


def test_the_priority_asked_is_the_one_the_running_adapter_has_or_its_refusal_is_reported(tmp_path):
    """Ready line ``sched=fifo:30``: the process (and its threads, zenoh's included) is SCHED_FIFO 30;
    ``sched=fifo-refused(...)``: it runs with the default policy. The command line beats the profile."""
    prof = tmp_path / "p.toml"
    prof.write_text('[adapter]\nrt_priority = 10\n')
    p = subprocess.Popen(_adapter("--rt-priority", "30", profile=prof), cwd=REPO, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        line = ""
        for line in p.stdout:
            if line.startswith("ecopilot-adapter ready"):
                break
        assert line.startswith("ecopilot-adapter ready"), p.stderr.read() if p.poll() is not None else line
        m = re.search(r"sched=(\S+)", line)
        assert m, line
        tids = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        assert len(tids) > 2, "zenoh's threads are running"
        policies = {os.sched_getscheduler(t) for t in tids}
        if m.group(1) == "fifo:30":
            assert policies == {os.SCHED_FIFO}, policies
            assert {os.sched_getparam(t).sched_priority for t in tids} == {30}
        else:
            assert m.group(1).startswith("fifo-refused("), line
            assert os.SCHED_FIFO not in policies
    finally:
        p.terminate()
        p.wait(30)


def test_frozen_time_is_what_the_simulators_send_gaps_exceed_one_period(tmp_path):
    """The deadline tests of tests/test_adapters_node.py take out the time the simulator (at the
    top priority) did not run; a normal jitter of up to 3 periods is not counted."""
    from _proc import frozen_s

    log = tmp_path / "sent.csv"
    ts = [1.000 + 0.001 * k for k in range(50)] + [1.100 + 0.001 * k for k in range(50)]   # 51 ms stopped
    ts.insert(10, 1.0095)                                                                  # jitter: ignored
    log.write_text("".join(f"{t:.6f}\n" for t in sorted(ts)) + "torn")
    assert frozen_s(log, 1.0, 1.2, 1e-3) == pytest.approx(0.100 - 0.049 - 0.001, abs=1e-9)
    assert frozen_s(log, 1.0, 1.04, 1e-3) == 0.0        # before the stop
    assert frozen_s(tmp_path / "none.csv", 0.0, 9.0, 1e-3) == 0.0
