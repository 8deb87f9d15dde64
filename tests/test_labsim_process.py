"""labsim as a process, at 1 kHz, against the real adapter node and a router (all real processes).

* it drives: y_CG not identically 0, driver torque correlated with the road curvature, the
  assistance torque of a bus publisher reaches the simulator's column (measured in labsim's log);
* the adapter publishes every datagram or counts it: published + dropped == sent (10 s at 1 kHz
  after a simulator sending malformed datagrams; the sent counts from the simulators' own
  summaries, published from the samples seen on the bus and in the MCAP recording);
* labsim's own torque watchdog: adapter killed -> 0 applied within the timeout;
* a restart (SIGUSR2) starts the sequence at 1 again, a scenario reset (SIGUSR1) restarts the lap.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _proc import REPO, UDP_MAP, UDP_SIM, spawn_assist, spawn_python, spawn_router, stop, udp_port, \
    wait_for, wait_line

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)


def read_log(path: Path) -> dict[str, np.ndarray]:
    """labsim's step log as columns (a last line being written is skipped)."""
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    rows = [ln.split(",") for ln in lines[1:]]
    rows = [r for r in rows if len(r) == len(head)]
    data = np.array(rows, dtype=float).reshape(-1, len(head))
    return {h: data[:, i] for i, h in enumerate(head)}


class Rig:
    """Router, adapter node and a bus observer in this process (vehicle/state steps, adapter health)."""

    def __init__(self, rig: str) -> None:
        self.rig = rig
        self.router = spawn_router(rig)
        self.procs: list[subprocess.Popen] = []
        self.steps: list[int] = []
        self.last_seq = 0
        self.health = None
        self.session = None

    def start_adapter(self) -> int:
        adapter = spawn_python("-m", "services.adapters.node", "--rig", self.rig, "--router", self.router.endpoint,
                               "--source", "udp", "--udp-listen", "127.0.0.1:0", "--channel-map", str(UDP_MAP))
        self.procs.append(adapter)
        self.adapter = adapter
        return udp_port(wait_line(adapter, r"^ecopilot-adapter ready"))

    def observe(self) -> None:
        from schemas import health_pb2, vehicle_pb2
        from services.bus import keys
        from services.bus.config import open_session
        from services.bus.typed import TypedSubscriber

        self.session = s = open_session(self.router.endpoint)

        def on_state(msg, key, ns):
            self.steps.append(msg.step)
            self.last_seq = msg.header.seq

        def on_health(msg, key, ns):
            self.health = msg

        self._subs = [TypedSubscriber(s, keys.vehicle_state(self.rig), vehicle_pb2.VehicleState, on_state),
                      TypedSubscriber(s, keys.health(self.rig, "udp-adapter"), health_pb2.ServiceHealth, on_health)]
        wait_for(lambda: self.health is not None, 20, "adapter health seen")

    def labsim(self, port: int, *extra: str, log: Path | None = None, summary: Path | None = None,
               rate: int = 1000):
        cmd = ["-m", "services.labsim", "--adapter", f"127.0.0.1:{port}", "--map", str(UDP_MAP), "--rate", str(rate),
               *extra]
        if log:
            cmd += ["--log", str(log)]
        if summary:
            cmd += ["--summary", str(summary)]
        p = spawn_python(*cmd)
        self.procs.append(p)
        wait_line(p, r"^labsim ready")
        return p

    def recorder(self, path: Path):
        p = spawn_python("-m", "services.recorder.node", "--rig", self.rig, "--router", self.router.endpoint,
                         "--path", str(path), "--participant", "labsim")
        self.procs.append(p)
        wait_line(p, r"^ecopilot-recorder ready")
        return p

    def assistance(self, torque: float):
        p = spawn_assist(self.rig, self.router.endpoint, torque)
        self.procs.append(p)
        return p

    def close(self) -> None:
        stop(*reversed(self.procs), timeout=5)
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
        self.router.stop()


@pytest.fixture
def rig(request):
    r = Rig(f"labsim{os.getpid()}" + re.sub(r"[^A-Za-z0-9]", "", request.node.name)[-10:])
    yield r
    r.close()


@pytest.mark.slow
def test_labsim_1khz_drives_and_the_adapter_publishes_every_datagram_or_counts_it(rig, tmp_path):
    mcap = tmp_path / "rec.mcap"
    recorder = rig.recorder(mcap)
    port = rig.start_adapter()
    rig.observe()
    rig.assistance(0.5)
    # first a simulator sending malformed datagrams too (5 of each of 4 kinds), then labsim (a restart:
    # its sequence starts at 1 again): everything is published or counted
    ref = subprocess.run([sys.executable, str(UDP_SIM), "--adapter",
                          f"127.0.0.1:{port}", "--rate", "1000", "--duration", "1", "--malformed", "5"],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert ref.returncode == 0, ref.stderr
    ref_sent = json.loads(ref.stdout.split("DONE ", 1)[1])["sent"]
    assert ref_sent > 500
    n_ref = wait_for(lambda: rig.health.dropped >= 20 and len(rig.steps) + rig.health.dropped == ref_sent
                  and len(rig.steps), 15, "reference simulator's datagrams published or counted")
    log, summ = tmp_path / "labsim.csv", tmp_path / "summary.json"
    sim = rig.labsim(port, "--duration", "10", "--track", "circuit", "--participant",
                     str(REPO / "deploy" / "participants" / "P01.toml"), log=log, summary=summ)
    assert sim.wait(60) == 0
    s = json.loads(summ.read_text())
    sent = s["sent"]
    assert sent == 10000 and s["last_seq"] == 10000
    total = ref_sent + sent

    def balanced():
        h = rig.health
        return h is not None and len(rig.steps) + h.dropped == total and rig.last_seq == len(rig.steps)

    wait_for(balanced, 15, f"published + dropped == sent ({ref_sent} + {sent})")
    published, dropped = len(rig.steps), rig.health.dropped
    lab = rig.steps[n_ref:]
    assert len(set(lab)) == len(lab), "a datagram published twice"
    assert set(lab) <= set(range(1, sent + 1)) and lab == sorted(lab)
    print(f"\nreference sim {ref_sent} sent (20 malformed), then labsim 1 kHz 10 s: sent {sent}; "
          f"published {published}, dropped {dropped} ({rig.health.detail}); "
          f"labsim late steps {s['late_steps']}, max late {s['max_late_ms']:.2f} ms")

    # the recording holds the same: every published sample, and the drop count in the adapter's health
    rig.adapter.send_signal(signal.SIGTERM)          # its last health (STOPPING) carries the final count
    assert rig.adapter.wait(10) == 0
    wait_for(lambda: rig.health.state == 4, 10, "adapter's final health seen")
    recorder.send_signal(signal.SIGTERM)
    assert recorder.wait(20) == 0
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from services.bus import keys

    with open(mcap, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        rec_steps = [m.step for _s, _c, _m, m in reader.iter_decoded_messages(topics=[keys.vehicle_state(rig.rig)])]
    with open(mcap, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        healths = [m for _s, _c, _m, m in reader.iter_decoded_messages(topics=[keys.health(rig.rig, "udp-adapter")])]
    assert healths and healths[-1].state == 4
    assert len(rec_steps) == published and len(rec_steps) + healths[-1].dropped == total

    d = read_log(log)
    assert d["seq"].size == sent
    # it drives: the participant follows the road
    assert np.max(np.abs(d["y_cg"])) > 1e-3
    assert np.corrcoef(d["driver_torque"], d["curvature"])[0, 1] > 0.6
    # the assistance torque reached the column (through the supervisor's ramp), never above 0.5
    a = d["assist_torque"]
    assert np.max(np.abs(a)) <= 0.5 + 1e-12
    first = int(np.flatnonzero(np.abs(a - 0.5) < 1e-9)[0])
    share = float(np.mean(np.abs(a[first:] - 0.5) < 1e-9))
    print(f"assistance 0.5 N m applied at the column from step {first}, on {100 * share:.1f} % of the steps after")
    # the rest: the adapter's input watchdog (50 ms) fading over labsim steps descheduled on a loaded
    # machine (90-99 % measured with other test suites running)
    assert share > 0.5


@pytest.mark.slow
def test_labsim_watchdog_zeroes_the_torque_when_the_adapter_dies(rig, tmp_path):
    port = rig.start_adapter()
    rig.assistance(0.8)
    log = tmp_path / "labsim.csv"
    sim = rig.labsim(port, "--torque-timeout", "0.05", log=log)

    def steady():
        try:
            d = read_log(log)
        except (IndexError, ValueError):
            return False
        return d["seq"].size > 500 and np.all(np.abs(d["assist_torque"][-200:] - 0.8) < 1e-9)

    wait_for(steady, 30, "assistance torque 0.8 N m applied at the simulator")
    t_kill = time.monotonic()
    rig.adapter.send_signal(signal.SIGKILL)
    rig.adapter.wait(5)
    wait_for(lambda: np.sum(read_log(log)["t_mono"] > t_kill + 0.1) >= 100, 20,
          "labsim logging 100 steps from 0.1 s after the kill")
    sim.send_signal(signal.SIGTERM)
    assert sim.wait(10) == 0
    d = read_log(log)
    after = d["t_mono"] > t_kill
    t_zero = d["t_mono"][after & (d["assist_torque"] == 0.0)][0]
    age, tq, rx = d["rx_age"], d["assist_torque"], d["assist_received"]
    stale = age > 0.05 + 1e-6
    i_zero = int(np.flatnonzero(d["t_mono"] == t_zero)[0])
    print(f"\nlabsim watchdog: zero {1e3 * (t_zero - t_kill):.1f} ms after the adapter kill (timeout 50 ms); "
          f"last torque received {1e3 * age[i_zero]:.1f} ms before the zero step; "
          f"{int(stale.sum())} stale steps, {int(np.sum(stale & ~after))} of them before the kill")
    # the watchdog, step by step: older than the timeout -> 0, fresher -> the torque received
    assert np.all(tq[stale] == 0.0), list(zip(age[stale & (tq != 0)][:5], tq[stale & (tq != 0)][:5]))
    assert np.sum(stale & after) > 50, f"{int(np.sum(stale & after))} stale steps after the kill"
    fresh = (age >= 0) & (age < 0.05 - 1e-6)
    assert fresh.sum() > 300 and np.all(tq[fresh] == rx[fresh])
    assert np.all(tq[d["t_mono"] >= t_zero] == 0.0)
    assert t_zero - t_kill <= 0.25     # end to end, with room for a descheduled step on a loaded machine


@pytest.mark.slow
@pytest.mark.parametrize("rate", [1000, 100])
def test_labsim_restart_starts_the_sequence_at_1_and_reset_restarts_the_lap(rig, tmp_path, rate):
    port = rig.start_adapter()
    rig.observe()
    log = tmp_path / "labsim.csv"
    sim = rig.labsim(port, log=log, rate=rate)

    def rows(n):
        try:
            d = read_log(log)
        except (IndexError, ValueError):
            return None
        return d if d["seq"].size > n else None

    d = wait_for(lambda: rows(300), 30, "300 steps")
    n0 = d["seq"].size
    sim.send_signal(signal.SIGUSR1)            # scenario reset: lap restarts, sequence goes on
    d = wait_for(lambda: (r := rows(n0 + 300)) is not None and np.any(np.diff(r["s"][n0:]) < 0) and r, 10,
              "lap restart")
    seq, s = d["seq"], d["s"]
    i = n0 + int(np.flatnonzero(np.diff(s[n0:]) < 0)[0]) + 1
    assert s[i] == 0.0 and np.all(np.diff(seq) == 1)
    n1 = seq.size
    sim.send_signal(signal.SIGUSR2)            # simulator restart: sequence starts at 1 again
    d = wait_for(lambda: (r := rows(n1 + 300)) is not None and np.any(r["seq"][n1:] == 1) and r, 10,
              "sequence restart")
    j = n1 + int(np.flatnonzero(d["seq"][n1:] == 1)[0])
    assert d["seq"][j - 1] > 300 and d["s"][j] == 0.0 and d["t_sim"][j] == 0.0
    assert np.all(np.diff(d["seq"][j:]) == 1)
    assert np.all(np.diff(d["t_sim"][:j]) == pytest.approx(1.0 / rate))   # simulator time: k / rate
    wait_for(lambda: len(rig.steps) > 100, 10, "the adapter publishing labsim's samples")
    sim.send_signal(signal.SIGTERM)
    assert sim.wait(10) == 0
