"""``ecopilot demo --realtime`` with its recorder SIGKILLed mid-run (issue 15, item 6).

Real parts: the demo as a process (``python -m services.cli demo --realtime``), its launcher,
router and services; the recorder's pid is the one the demo's launcher logged
(``<out>/launcher.log``: ``started recorder pid N``); the kill waits until the recorder itself
confirms (its ``received`` queryable, answered by the recorder process) that it wrote and flushed
a second of the loop, and the demo is left to finish alone. The recording is then read back
with mcap's own reader, independently of the demo's code.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
from pathlib import Path

import pytest

from _proc import spawn_python, stop, wait_for

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

RIG = f"dkill{os.getpid() % 10000}"
DURATION = 12.0   # simulated = wall seconds of the loop: the restart (~1-5 s) lands well inside it


def _loop_steps(path: Path) -> tuple[dict[int, float], set[int], set[int]]:
    """vehicle/state step -> y_CG [m], driver/input steps, assist/applied steps of one file."""
    from mcap.reader import make_reader

    from schemas import assist_pb2, driver_pb2, vehicle_pb2

    y, dr, ap = {}, set(), set()
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(topics=[f"ecopilot/{RIG}/vehicle/state",
                                                               f"ecopilot/{RIG}/driver/input",
                                                               f"ecopilot/{RIG}/assist/applied"]):
            if ch.topic.endswith("vehicle/state"):
                v = vehicle_pb2.VehicleState.FromString(m.data)
                y[int(v.step)] = v.lateral_offset_cg
            elif ch.topic.endswith("driver/input"):
                dr.add(int(round(driver_pb2.DriverInput.FromString(m.data).header.sim_time / 0.01)))
            else:
                ap.add(int(assist_pb2.AssistApplied.FromString(m.data).step))
    return y, dr, ap


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return {r.name: dict(r.metadata) for r in make_reader(f).iter_metadata()}


def test_demo_realtime_recorder_sigkilled_mid_run_reports_parts_and_time_lost(tmp_path):
    from services.bus import keys
    from services.bus.config import open_session
    from services.session.client import RemoteRecorder

    out = tmp_path / "demo"
    demo = spawn_python("-m", "services.cli", "demo", "--realtime", "--duration", str(DURATION), "--law", "none",
                        "--rig", RIG, "--out", str(out), stderr=subprocess.STDOUT,
                        start_new_session=True)
    log = out / "launcher.log"
    s = None
    try:
        def launched(what: str):
            def pred():
                text = log.read_text() if log.exists() else ""
                if demo.poll() is not None:
                    raise AssertionError(f"demo exited {demo.returncode}:\n{demo.stdout.read()}")
                return re.search(what, text)
            return pred

        endpoint = wait_for(launched(r"router ready on (\S+)"), 60, "the demo's router").group(1)
        pid = int(wait_for(launched(r"started recorder pid (\d+)"), 60, "the demo's recorder").group(1))
        s = open_session(endpoint)
        rec = RemoteRecorder(s, RIG, "recorder")
        key = keys.vehicle_state(RIG)

        def recorded(n: int, part2: bool = False):
            def pred():
                doc = rec._query(0.5) or {}
                if part2 and "_part2" not in str(doc.get("path")):
                    return None
                return doc if doc.get("received", {}).get(key, 0) >= n else None
            return pred

        # the loop runs and the recorder has written and flushed 1 s of it (its own confirmation)
        first = wait_for(recorded(100), 90, "the recorder confirming 100 vehicle states")
        os.kill(pid, signal.SIGKILL)
        # the launcher restarts it; the new process continues the trial into part 2 and records
        second = wait_for(recorded(50, part2=True), 30, "the restarted recorder writing part 2")
        s.close()
        s = None
        text, _ = demo.communicate(timeout=120)
    finally:
        if s is not None:
            s.close()
        stop(demo)
    assert demo.returncode == 0, text
    assert "Traceback" not in text, text
    part1, part2 = Path(first["path"]), Path(second["path"])
    assert part2 == part1.with_name(part1.stem + "_part2.mcap")
    summary = json.loads((out / "summary.json").read_text())
    # the parts: count and files, in the JSON and in the printed lines
    parts = summary["parts"]
    assert parts["count"] == 2 and parts["files"] == [str(part1.resolve()), str(part2.resolve())], parts
    assert "2 parts" in text and part1.name in text and part2.name in text, text
    # the time lost, from part 2's gap marker of the loop's vehicle/state stream (read here by mcap)
    m2 = _metadata(part2)
    (g,) = [v for k, v in m2.items() if k.startswith("gap_") and v["topic"] == key
            and int(v["last_log_ns_before"]) <= int(m2["part"]["previous_last_log_ns"])]
    lost = float(g["silent_s"])
    assert 0.0 < lost < DURATION
    assert abs(parts["lost_s"] - lost) < 1e-6, (parts, g)
    assert f"{lost:.2f} s lost" in text, text
    # the comparison figures over the parts joined: every step of either part is counted ...
    y1, d1, a1 = _loop_steps(part1)
    y2, d2, a2 = _loop_steps(part2)
    assert y2 and min(y2) > max(y1), "part 2 continues the loop after part 1"
    common = (set(y1) | set(y2)) & (d1 | d2) & (a1 | a2)
    only1 = set(y1) & d1 & a1
    assert summary["recorded_steps"] == len(common) > len(only1), (summary["recorded_steps"], len(only1))
    yy = {**y1, **y2}
    assert abs(summary["indicators"]["lateral_error_max_m"] - max(abs(yy[k]) for k in common)) < 1e-12
    # ... the steps while no recorder ran are missing, never filled in
    assert summary["missing_steps"] == max(common) - min(common) + 1 - len(common) >= 1
    assert summary["restarts"]["recorder"] == 1
    assert "driver alone" in text
