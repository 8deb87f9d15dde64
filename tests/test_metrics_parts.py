"""``ecopilot metrics`` treats the parts of a trial (a recorder restarted mid-trial) as one trial.

The two parts are written the way a restarted recorder writes them (services/recorder/node.py:
part 2 continues part 1's sequence accounting, :func:`services.recorder.parts.last_messages`,
so the loss across the restart is a gap marker, and carries the ``part`` metadata record); the
recorder process itself doing so is tests/test_recorder_parts.py and tests/test_demo_parts.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from schemas import assist_pb2, driver_pb2, vehicle_pb2
from services.bus import keys

RIG = "mparts"
DT = 0.01
T0 = 1_700_000_000_000_000_000
#: part 1 holds steps 0..399, part 2 steps 450..899 (50 steps, 0.5 s, without recorder)
PART1, PART2 = range(0, 400), range(450, 900)


def _signals(k: int) -> tuple[float, float, float, float]:
    """y_CG [m], steering [rad], driver and assist torque [N m] at step ``k``. The steering ramps
    up in each part from 0 (the hole between them is a 0.2 rad drop: filtered across it, it would be
    two reversals that never happened)."""
    j = k - (PART2.start if k >= PART2.start else 0)
    return 0.3 * math.sin(0.01 * k), 0.2 * j / 400, 1.0 + 0.5 * math.sin(0.02 * k), 0.4 * math.cos(0.03 * k)


def _write(path, steps, ids: dict, previous=None):
    from services.recorder.parts import last_messages
    from services.recorder.writer import RecordingWriter

    meta = dict(ids)
    if previous is not None:
        meta["part"] = 2
    w = RecordingWriter(path, metadata=meta)
    if previous is not None:
        last, end = last_messages(previous)
        w.add_metadata("part", {"part": 2, "previous_part": str(previous), "previous_last_log_ns": end})
        w.continue_from(last)
    for k in steps:
        ns = T0 + k * 10_000_000
        y, delta, gd, ga = _signals(k)
        v = vehicle_pb2.VehicleState(lateral_offset_cg=y, steering_angle=delta, step=k)
        d = driver_pb2.DriverInput(torque=gd)
        a = assist_pb2.AssistApplied(torque=ga, requested_torque=ga, step=k)
        for m, sender in ((v, "vehicle"), (d, "driver"), (a, "vehicle")):
            m.header.seq, m.header.sender, m.header.sim_time, m.header.stamp_ns = k + 1, sender, k * DT, ns
        w.write(keys.vehicle_state(RIG), v.SerializeToString(), ns + 1000)
        w.write(keys.driver_input(RIG), d.SerializeToString(), ns + 2000)
        w.write(keys.assist_applied(RIG), a.SerializeToString(), ns + 3000)
    w.close()
    return path


@pytest.fixture()
def parts(tmp_path):
    d = tmp_path / "P09"
    d.mkdir()
    ids = {"participant": "P09", "condition": "shared", "trial": 4}
    p1 = _write(d / "2026-12-15_P09_shared_t04.mcap", PART1, ids)
    p2 = _write(d / "2026-12-15_P09_shared_t04_part2.mcap", PART2, ids, previous=p1)
    return p1, p2


def _expected(steps) -> dict:
    from services.metrics.indicators import run_indicators

    cols = np.array([_signals(k) for k in steps])
    sig = {"lateral_offset_cg": cols[:, 0], "steering_angle": cols[:, 1], "driver_torque": cols[:, 2],
           "assist_torque": cols[:, 3]}
    return run_indicators(sig, DT)


def test_metrics_of_both_parts_is_the_joined_trial_without_the_hole(parts, tmp_path, capsys):
    from services.cli import main

    p1, p2 = parts
    js = tmp_path / "m.json"
    assert main(["metrics", str(p1), str(p2), "--json", str(js)]) == 0
    text = capsys.readouterr().out
    m = json.loads(js.read_text())
    both = list(PART1) + list(PART2)
    assert m["steps"] == len(both) and m["missing_steps"] == PART2.start - PART1.stop
    want = _expected(both)   # every recorded step, nothing of the hole
    for k in ("lateral_error_max_m", "lateral_error_mean_m", "lateral_error_std_m", "T_co", "T_res", "T_cont",
              "P_m", "driver_torque_peak_Nm"):
        assert m["indicators"][k] == pytest.approx(want[k], rel=1e-12, abs=1e-15), k
    # part 1 alone is not what is reported
    assert m["indicators"]["lateral_error_mean_m"] != pytest.approx(_expected(PART1)["lateral_error_mean_m"])
    # the steering reversal rate is filtered per part: the drop across the hole is no reversal
    assert m["indicators"]["steering_reversal_rate_per_min"] == 0.0
    assert _expected(both)["steering_reversal_rate_per_min"] > 0.0   # (what crossing the hole would count)
    # the parts and the time lost, from part 2's gap marker of vehicle/state (0.5 s of receive time)
    pa = m["parts"]
    assert pa["count"] == 2 and pa["files"] == [str(p1.resolve()), str(p2.resolve())]
    assert pa["lost_s"] == pytest.approx((PART2.start - (PART1.stop - 1)) * DT, abs=1e-9)
    assert pa["lost"][0]["from"] == f"gap marker {keys.vehicle_state(RIG)}"
    assert pa["segments_steps"] == [[PART1.start, PART1.stop - 1], [PART2.start, PART2.stop - 1]]
    # the messages lost while no recorder ran are sequence gaps of the trial
    assert m["sequence_gaps"][keys.vehicle_state(RIG)] == PART2.start - PART1.stop
    # and it says so
    assert "2 parts of one trial joined" in text and p1.name in text and p2.name in text, text
    assert "0.510 s without recorder between the parts" in text and "the 50 steps left out" in text, text


def test_metrics_of_part_one_finds_its_parts_like_rec_info(parts, tmp_path, capsys):
    from services.cli import main

    p1, p2 = parts
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["metrics", str(p1), "--json", str(a)]) == 0
    assert main(["metrics", str(p2), str(p1), "--json", str(b)]) == 0   # any order: part order kept
    ma, mb = json.loads(a.read_text()), json.loads(b.read_text())
    assert ma["parts"]["files"] == mb["parts"]["files"] == [str(p1.resolve()), str(p2.resolve())]
    assert ma["indicators"] == mb["indicators"] and ma["steps"] == len(PART1) + len(PART2)
    assert "2 parts of one trial joined" in capsys.readouterr().out


def test_metrics_of_files_of_different_trials_is_a_one_line_error(parts, tmp_path):
    import subprocess
    import sys

    p1, _p2 = parts
    other = _write(tmp_path / "2026-12-15_P10_shared_t01.mcap", PART1,
                   {"participant": "P10", "condition": "shared", "trial": 1})
    cp = subprocess.run([sys.executable, "-m", "services.cli", "metrics", str(p1), str(other)],
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode == 2 and "Traceback" not in cp.stderr, cp.stderr
    assert "FILE: several files are joined only as the parts of one trial" in cp.stderr
    assert "P09/shared/4" in cp.stderr and "P10/shared/1" in cp.stderr
