"""``ecopilot labsim`` tells the operator it is driving (newcomer trial: it printed its ready
line and then nothing until stopped)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]


def test_labsim_prints_a_status_line_while_it_drives():
    r = subprocess.run([sys.executable, "-m", "services.labsim", "--adapter", "127.0.0.1:9", "--rate", "100",
                        "--duration", "1.5", "--status-every", "0.5"], capture_output=True, text=True,
                       timeout=60, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stdout + r.stderr
    status = [ln for ln in r.stdout.splitlines() if ln.startswith("labsim t=")]
    assert len(status) >= 2, r.stdout
    assert "sent=" in status[-1] and "torque +0.000 N m" in status[-1], status   # no adapter: no torque
