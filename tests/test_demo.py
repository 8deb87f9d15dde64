"""``ecopilot demo`` end to end (real processes), ``ecopilot metrics`` on its recording, and a
SIGKILLed service restarted by the supervisor with the restart in the recording."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest


def test_demo_end_to_end_and_metrics_command(tmp_path):
    out = tmp_path / "demo"
    cp = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--duration", "8", "--out", str(out)],
                        capture_output=True, text=True, timeout=180)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert "lateral error" in cp.stdout and "T_co" in cp.stdout
    s = json.loads((out / "summary.json").read_text())
    n = s["steps"]
    assert n == 800 and s["recorded_steps"] == n and s["missing_steps"] == 0
    ind = s["indicators"]
    for k in ("lateral_error_max_m", "lateral_error_mean_m", "lateral_error_std_m", "T_co"):
        assert ind[k] is not None and math.isfinite(ind[k])
    counts = s["message_counts"]
    rig = "demo"
    for topic in ("vehicle/state", "road/preview", "assist/applied", "driver/input", "assist/command"):
        assert counts[f"ecopilot/{rig}/{topic}"] == n, (topic, counts)
    assert counts.get(f"ecopilot/{rig}/metrics/trial") == 1
    assert s["sequence_gaps_total"] == 0 and not s["raw_payloads"]
    assert all(v == 0 for v in s["restarts"].values())
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    # the live trial summary (metrics service) agrees with the offline one (recording)
    live = s["live_trial_indicators"]
    assert live["samples"] == n
    assert live["lateral_error_max"] == pytest.approx(ind["lateral_error_max_m"], rel=1e-12)
    assert live["t_co"] == pytest.approx(ind["T_co"], abs=1e-12)
    # ecopilot metrics FILE --json OUT reads the recording to the same indicators
    js = tmp_path / "m.json"
    cp = subprocess.run([sys.executable, "-m", "services.cli", "metrics", s["recording"], "--json", str(js)],
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode == 0, cp.stderr
    m = json.loads(js.read_text())
    assert m["indicators"]["lateral_error_std_m"] == pytest.approx(ind["lateral_error_std_m"], rel=1e-12)
    assert m["steps"] == n


def test_metrics_command_bad_file_is_one_line_error(tmp_path):
    cp = subprocess.run([sys.executable, "-m", "services.cli", "metrics", str(tmp_path / "none.mcap")],
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode == 2 and "none.mcap" in cp.stderr and "Traceback" not in cp.stderr


def test_demo_bad_duration_is_input_error(tmp_path):
    cp = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--duration", "-1", "--out", str(tmp_path)],
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode == 2 and "--duration" in cp.stderr and "Traceback" not in cp.stderr


def test_sigkill_of_a_service_is_restarted_and_recorded(tmp_path):
    from services.demo.core import run_demo

    s = run_demo(tmp_path / "kill", duration=6.0, law="none", kill=("driver", 0.3), echo=lambda *_: None)
    assert s["restarts"]["driver"] == 1, s["restarts"]
    ev = [e for e in s["restart_events"] if e["service"] == "driver"]
    assert len(ev) == 1 and "driver" in ev[0]["reason"]
    # the run still completed every step after the restart (the vehicle re-published the step):
    # every applied torque and vehicle state is recorded ...
    counts = s["message_counts"]
    assert counts["ecopilot/demo/assist/applied"] >= s["steps"] and counts["ecopilot/demo/vehicle/state"] >= s["steps"]
    # ... but the killed driver's last torque may have reached the vehicle and not the recorder
    # (peers talk directly; SIGKILL ends the process between the two sends): at most that one step
    assert s["recorded_steps"] >= s["steps"] - 1 and s["missing_steps"] <= 1, (s["recorded_steps"], s["missing_steps"])
    # while the driver was down the vehicle re-published its step (duplicates, not gaps)
    assert s["message_counts"]["ecopilot/demo/assist/applied"] > s["steps"]
    assert s["sequence_gaps_total"] == 0
