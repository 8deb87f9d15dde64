"""The real lab path: router, UDP adapter node, the reference simulator as its UDP peer, the
assistance live (deploy/lab.toml's law and options, ``--rest-between-trials``), and
``ecopilot session --next`` run non-interactively for a manual then a shared trial. The torque
the simulator receives is exactly 0.000 N m for every sample of the manual trial, and not in the
shared one."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _proc import REPO, UDP_SIM, env, spawn_python, spawn_router, stop, torque_log, udp_port, wait_for, wait_line

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

RIG = "labpath"

PLAN = """
[plan]
name = "labpath"
counterbalance = "none"
trial_duration = 3.0
[[condition]]
name = "manual"
assistance = false
[[condition]]
name = "shared50"
sharing = 0.5
[[condition]]
name = "ant25"
sharing = 0.25
law = "shared_tuned"
alpha_ant = 0.25
"""


def lab_profile(tmp_path: Path, endpoint: str) -> Path:
    """deploy/lab.toml for this rig: the test's router, a free UDP port, the test plan and out."""
    text = (REPO / "deploy" / "lab.toml").read_text()
    text = text.replace('rig = "lab"', f'rig = "{RIG}"')
    text = re.sub(r"\[router\]\n(.*\n)*?\n", f'[router]\nembedded = false\nendpoint = "{endpoint}"\n\n', text, count=1)
    text = text.replace('udp_listen = "127.0.0.1:8192"', 'udp_listen = "127.0.0.1:0"')
    assert 'law = "tuned"' in text, "deploy/lab.toml's law changed: update this test's substitution"
    text = text.replace('law = "tuned"', 'law = "tuned"\nmetrics_window = 1.0', 1)
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    text = re.sub(r'\[session\]\n(.*\n)*', f'[session]\nplan = "{plan}"\nout = "{tmp_path / "rec"}"\n'
                  f'wait_for = ["udp-adapter", "assistance", "metrics"]\nwait_timeout = 60.0\n', text)
    p = tmp_path / "lab.toml"
    p.write_text(text)
    return p


@pytest.mark.slow
def test_manual_trial_is_exactly_zero_at_the_simulator_and_shared_is_not(tmp_path):
    from services.recorder.reader import iter_messages

    router = spawn_router(RIG)
    prof = lab_profile(tmp_path, router.endpoint)
    procs = []
    log = tmp_path / "torque.csv"
    try:
        adapter = spawn_python("-m", "services.adapters.node", "--rig", RIG, "--router", router.endpoint,
                               "--profile", str(prof), "--source", "udp")
        procs.append(adapter)
        port = udp_port(wait_line(adapter, r"^ecopilot-adapter ready", 60))
        sim = spawn_python(str(UDP_SIM), "--adapter", f"127.0.0.1:{port}", "--rate", "1000",
                           "--duration", "600", "--torque-log", str(log))
        procs.append(sim)
        wait_line(sim, r"^READY", 60)
        assist = spawn_python("-m", "services.assistance.node", "--rig", RIG, "--router", router.endpoint,
                              "--profile", str(prof), "--rest-between-trials",
                              stderr=open(tmp_path / "assistance.log", "w"))
        procs.append(assist)
        metrics = spawn_python("-m", "services.metrics.node", "--rig", RIG, "--router", router.endpoint,
                               "--profile", str(prof), stderr=subprocess.DEVNULL)
        procs.append(metrics)
        wait_line(metrics, r"^ecopilot-metrics ready", 60)
        ready = wait_line(assist, r"^ecopilot-assistance ready", timeout=120)
        assert "authority=0" in ready and "source=live" in ready, ready

        def session_next():
            t_a = time.monotonic()
            p = subprocess.run([sys.executable, "-m", "services.cli", "session", "--participant", "P01", "--next",
                                "--profile", str(prof), "--summary-wait", "0"],
                               capture_output=True, text=True, timeout=180, cwd=REPO, env=env(),
                               stdin=subprocess.DEVNULL)
            return p, t_a, time.monotonic()

        # the simulator is answered (the assistance at rest commands zero) before the first trial
        wait_for(lambda: len(torque_log(log)) > 500, 60, "adapter datagrams at the simulator")
        manual, m_a, m_b = session_next()
        assert manual.returncode == 0, manual.stdout + manual.stderr
        assert "condition manual, assistance off (0 N m), trial 1" in manual.stdout
        shared, s_a, s_b = session_next()
        assert shared.returncode == 0, shared.stdout + shared.stderr
        assert "condition shared50, assistance on, sharing 0.5, torque scale 0.5, trial 2" in shared.stdout
        # the console shows the metrics service's live indicators after the first window (1 s here)
        assert re.search(r"T_co \d\.\d\d .* P_m \d\.\d\d", shared.stdout), shared.stdout
        assert re.search(r"P_m 0\.00 P_c n/a", manual.stdout), manual.stdout

        # a condition that changes the law's own alpha: rebuilt in the background, swapped in bumplessly
        ant, a_a, a_b = session_next()
        assert ant.returncode == 0, ant.stdout + ant.stderr
        assert ("condition ant25, assistance on, sharing 0.25, torque scale 1, law shared_tuned, alpha_ant 0.25, trial 3"
                in ant.stdout)
        alog = (tmp_path / "assistance.log").read_text()
        assert re.search(r"condition ant25/t3: law law:shared_tuned@ant25/t3 in at step \d+, authority -> 1", alog), \
            alog[-2000:]
        in_ant = [tq for t, tq in torque_log(log) if a_a <= t <= a_b]
        assert max(abs(x) for x in in_ant) > 0.01

        rows = torque_log(log)
        in_manual = [tq for t, tq in rows if m_a <= t <= m_b]
        in_shared = [tq for t, tq in rows if s_a <= t <= s_b]
        assert len(in_manual) > 1000 and len(in_shared) > 1000, (len(in_manual), len(in_shared))
        print(f"\nmanual trial: {len(in_manual)} samples at the simulator, max |torque| "
              f"{max(abs(x) for x in in_manual):.3f} N m; shared50: {len(in_shared)} samples, max |torque| "
              f"{max(abs(x) for x in in_shared):.3f} N m")
        assert all(tq == 0.0 for tq in in_manual), max(abs(x) for x in in_manual)
        assert max(abs(x) for x in in_shared) > 0.01
        assert all(abs(x) <= 3.0 for _, x in rows)

        prog = json.loads((tmp_path / "rec" / "P01_labpath_progress.json").read_text())
        assert [(e["trial"], e["condition"], e["status"]) for e in prog["trials"]] == [
            (1, "manual", "done"), (2, "shared50", "done"), (3, "ant25", "done")]
        applied = [r.message.torque for r in iter_messages(Path(prog["trials"][0]["path"]))
                   if r.topic.endswith("assist/applied")]
        assert len(applied) > 1000 and all(x == 0.0 for x in applied)
        cmds = [r.message.torque for r in iter_messages(Path(prog["trials"][1]["path"]))
                if r.topic.endswith("assist/command")]
        assert max(abs(x) for x in cmds) > 0.01
        # between trials the assistance rests: the torque at the simulator returns to exactly zero
        wait_for(lambda: (lambda r: len(r) > 200 and all(x == 0.0 for _, x in r[-200:]))(
            [(t, x) for t, x in torque_log(log) if t > a_b]), 30, "zero torque after the last trial")
    finally:
        stop(*reversed(procs))
        router.stop()
