"""Force-feedback wheel adapter against a fake device at the evdev boundary (and real processes for exit paths)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from services.adapters.contract import OutputFrame, Source
from services.adapters.wheel import (
    FF_AUTOCENTER, LEVEL_MAX, MAX_LENGTH_MS, WheelCalibration, WheelSource, make_constant_effect,
)
from services.adapters.wheel_fake import FakeFFDevice
from services.errors import InputError

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make(cal=None):
    clk = Clock()
    dev = FakeFFDevice(clock=clk)
    src = WheelSource(dev, cal or WheelCalibration(full_scale_torque=2.5, device_hard_cap=2.0), clock=clk)
    src.open()
    return clk, dev, src


def test_calibration_levels_and_angles():
    cal = WheelCalibration(full_scale_torque=2.5, device_hard_cap=2.0, torque_sign=-1)
    assert cal.level(1.25) == -round(LEVEL_MAX / 2)
    assert cal.level(100.0) == cal.level(2.0) == -round(LEVEL_MAX * 0.8)
    assert cal.level(float("nan")) == 0 and cal.level(float("-inf")) == 0
    assert cal.torque(cal.level(1.0)) == pytest.approx(1.0, abs=1e-4)
    cal = WheelCalibration(lock_to_lock=math.radians(900))
    assert cal.angle(65535, 0, 65535) == pytest.approx(math.radians(450))
    assert cal.angle(0, 0, 65535) == pytest.approx(-math.radians(450))
    with pytest.raises(InputError, match="torque_sign"):
        WheelCalibration(torque_sign=0)
    with pytest.raises(InputError, match="keepalive"):
        WheelCalibration(keepalive=70.0)
    with pytest.raises(InputError, match="keepalive"):
        WheelCalibration(keepalive=0.1, replay_length=0.1)
    with pytest.raises(InputError, match="replay_length"):
        WheelCalibration(replay_length=0.25)  # a stalled adapter's torque must die within 200 ms
    assert WheelCalibration().replay_length_ms == 100
    with pytest.raises(InputError, match="'bogus'"):
        WheelCalibration.from_mapping({"bogus": 1})


def test_open_turns_autocentre_off_and_plays_one_effect():
    clk, dev, src = make()
    assert isinstance(src, Source)
    assert dev.autocenter == 0 and dev.gain == 0xFFFF
    assert list(dev.effects) == [src.effect_id] and dev.force() == 0
    assert dev.effects[src.effect_id]["length"] == src.cal.replay_length_ms == 100


def test_torque_reuploaded_under_same_id_and_rate_limited():
    clk, dev, src = make()
    for k in range(1, 100):
        clk.t += 0.001  # 1 kHz writes, 500 Hz device
        src.write(OutputFrame(torque=0.01 * k))
    ids = {c[1] for c in dev.calls if c[0] == "upload"}
    assert ids == {src.effect_id} and len(dev.effects) == 1
    uploads = sum(1 for c in dev.calls if c[0] == "upload")
    assert 45 <= uploads <= 52  # about every other write
    assert dev.force() in {src.cal.level(0.98), src.cal.level(0.99)}
    # a zero is sent at once, whatever the rate limit
    src.write(OutputFrame(torque=0.0))
    assert dev.force() == 0


def test_hard_cap_at_device_whatever_is_asked():
    clk, dev, src = make()
    for tq in (5.0, -1e9, float("inf"), float("nan")):
        clk.t += 0.01
        src.write(OutputFrame(torque=tq))
        assert abs(dev.force()) <= round(LEVEL_MAX * 2.0 / 2.5)


def test_loop_refresh_keeps_effect_and_stall_lets_it_expire_within_replay_length():
    clk, dev, src = make()
    clk.t += 0.01
    src.write(OutputFrame(torque=1.0))
    level = dev.force()
    assert level == src.cal.level(1.0) > 0
    # without refresh the fake device (like the kernel) stops the effect after its replay length
    assert dev.force(clk.t + 0.099) == level and dev.force(clk.t + 0.1) == 0
    for _ in range(5000):  # 5 s of a constant torque written by a 1 kHz loop
        clk.t += 0.001
        src.write(OutputFrame(torque=1.0))
        assert dev.force() == level
    refreshes = sum(1 for c in dev.calls if c[0] == "upload")
    assert 5 / src.cal.keepalive - 5 <= refreshes <= 5 / src.cal.keepalive + 5
    # tick() refreshes too when nothing is written
    for _ in range(500):
        clk.t += 0.01
        src.tick()
        assert dev.force() == level
    # the loop stalls: the device stops the effect by itself, replay_length after the last refresh
    last = clk.t
    clk.t += 0.5
    assert dev.force() == 0 and dev.zero_since() == pytest.approx(last + src.cal.replay_length)
    # the loop resumes: no step back to the old level, the torque restarts from zero at resume_slew
    levels = []
    for _ in range(100):
        clk.t += 0.001
        src.write(OutputFrame(torque=1.0))
        levels.append(dev.force())
    assert src.expiries == 1
    assert levels[0] <= src.cal.level(src.cal.resume_slew * 0.0011)
    steps = [b - a for a, b in zip([0] + levels, levels)]
    assert max(steps) <= src.cal.level(src.cal.resume_slew * 0.0021)  # one 500 Hz upload of ramp
    assert levels[-1] == level


def test_stall_inside_an_upload_does_not_restart_the_old_level():
    # SIGSTOP landing inside the upload ioctl: the level uploaded just before the stop has run
    # out when the process resumes; re-playing it would step back to it without the ramp
    clk, dev, src = make()
    for _ in range(50):
        clk.t += 0.002
        src.write(OutputFrame(torque=1.0))
    assert dev.force() == src.cal.level(1.0)
    real = dev.upload_effect

    for before in (False, True):  # stopped just after / just before the ioctl acts
        def stalled_upload(effect, before=before):
            if before:
                clk.t += 0.3
            eid = real(effect)
            if not before:
                clk.t += 0.3  # the process stops here
            return eid

        dev.upload_effect = stalled_upload
        clk.t += 0.019
        n = src.expiries
        src.write(OutputFrame(torque=1.5 if before else 1.2))  # a new level decided, then the stall
        dev.upload_effect = real
        assert dev.force() == 0 and dev.max_abs <= src.cal.level(1.2) and src.expiries == n + 1
        clk.t += 0.002
        src.write(OutputFrame(torque=1.5))
        assert 0 < dev.force() <= src.cal.level(src.cal.resume_slew * 0.0021)
        for _ in range(100):
            clk.t += 0.002
            src.write(OutputFrame(torque=1.2))
        assert dev.force() == src.cal.level(1.2)


def test_fake_device_models_kernel_expiry_restart_and_flush():
    clk = Clock()
    dev = FakeFFDevice(clock=clk)
    e = dev.upload_effect(make_constant_effect(-1, 1000, 100), owner="a")
    assert dev.force() == 0 and dev.zero_since() == -math.inf  # uploaded, not playing
    dev.write(0x15, e, 1, owner="a")
    clk.t += 0.09
    dev.upload_effect(make_constant_effect(e, 2000, 100), owner="a")  # restarts a started effect
    clk.t += 0.09
    assert dev.force() == 2000 and dev.max_abs == 2000
    clk.t += 0.02
    assert dev.force() == 0 and dev.zero_since() == pytest.approx(100.19)
    dev.upload_effect(make_constant_effect(e, 3000, 100), owner="a")  # expired: stays stopped
    assert dev.force() == 0
    with pytest.raises(OSError):
        dev.erase_effect(e, owner="b")  # another file's effect
    dev.write(0x15, e, 1, owner="a")
    assert dev.force() == 3000
    clk.t += 0.01
    dev.flush("a")  # the file closes (process death): the kernel erases its effects
    assert dev.force() == 0 and dev.effects == {} and dev.zero_since() == pytest.approx(clk.t)
    assert dev.calls[-1] == ("close",)


def test_angle_and_rate_left_positive():
    clk, dev, src = make()
    f0 = src.read()
    assert f0.angle == pytest.approx(0.0, abs=1e-3)
    for _ in range(50):
        clk.t += 0.002
        dev.turn_to(dev.axis.value / 65535 * 2 - 1 + 0.0005)
        f = src.read()
    assert f.angle > 0 and f.rate > 0


def test_close_zeroes_and_erases():
    clk, dev, src = make()
    clk.t += 0.01
    src.write(OutputFrame(torque=1.5))
    eid = src.effect_id
    src.close()
    ups = [c for c in dev.calls if c[0] == "upload"]
    assert ups[-1] == ("upload", eid, 0, src.cal.replay_length_ms)
    assert ("erase", eid) in dev.calls and dev.closed
    src.close()  # idempotent
    src.write(OutputFrame(torque=1.0))  # after close: ignored, never raises


def test_effect_built_with_evdev_when_installed():
    pytest.importorskip("evdev")
    from evdev import ff
    e = make_constant_effect(3, -1200)
    assert isinstance(e, ff.Effect) and e.id == 3 and e.u.ff_constant_effect.level == -1200
    assert e.ff_replay.length == 100
    assert make_constant_effect(3, 0, 10**6).ff_replay.length == MAX_LENGTH_MS  # clipped to the kernel's range


CHILD = r"""
import sys, time
from services.adapters.contract import OutputFrame
from services.adapters.wheel import WheelSource, WheelCalibration, install_exit_guards
from services.adapters.wheel_fake import FakeFFDevice
mode, log = sys.argv[1], sys.argv[2]
dev = FakeFFDevice(log_path=log)
src = WheelSource(dev, WheelCalibration())
src.open()
install_exit_guards(src)
# readiness on the device itself: write until the torque is really uploaded (the adapter
# rate-limits uploads to max_update_hz, so the first write right after open() may be held back)
while not any(e["level"] != 0 for e in dev.effects.values()):
    src.write(OutputFrame(torque=2.0))
    time.sleep(0.001)
print("READY", flush=True)
if mode == "crash":
    raise RuntimeError("simulated crash")
if mode == "exit":
    sys.exit(0)
while True:
    time.sleep(0.01)
    src.write(OutputFrame(torque=2.0))
"""


@pytest.mark.parametrize("mode, sig", [("signal", signal.SIGTERM), ("signal", signal.SIGINT),
                                       ("crash", None), ("exit", None)])
def test_zero_torque_on_exit_signal_or_crash(tmp_path, mode, sig):
    log = tmp_path / "ff.log"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-c", CHILD, mode, str(log)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        assert p.stdout.readline().strip() == "READY"
        if sig is not None:
            p.send_signal(sig)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    lines = log.read_text().splitlines()
    uploads = [ln.split() for ln in lines if ln.startswith("upload")]
    assert any(int(u[2]) > 0 for u in uploads), lines  # the torque was really applied
    assert int(uploads[-1][2]) == 0, lines[-5:]        # and zeroed last
    assert lines[-1] == "close" and any(ln.startswith("erase") for ln in lines)
    if sig is not None:
        assert p.returncode == 128 + sig


# A signal arriving while write() holds the source's lock (here: raised from inside the
# device's upload ioctl, the moment a SIGHUP/SIGQUIT of a closed terminal would land) must still
# reach zero torque, erase the effect and exit; before the fix the handler waited on that lock.
CHILD_SIGNAL_IN_UPLOAD = r"""
import os, signal, sys, time
from services.adapters.contract import OutputFrame
from services.adapters.wheel import WheelSource, WheelCalibration, install_exit_guards
from services.adapters.wheel_fake import FakeFFDevice
signum, log = int(sys.argv[1]), sys.argv[2]
class SignalledDevice(FakeFFDevice):
    armed = False
    def upload_effect(self, effect):
        eid = super().upload_effect(effect)
        if self.armed and effect.u.ff_constant_effect.level != 0:
            self.armed = False
            print("SIGNAL", flush=True)
            os.kill(os.getpid(), signum)   # delivered before upload_effect returns: lock held
            time.sleep(0.5)                # the handler runs here (between bytecodes)
        return eid
dev = SignalledDevice(log_path=log)
src = WheelSource(dev, WheelCalibration())
src.open()
install_exit_guards(src)
dev.armed = True
for k in range(100000):
    src.write(OutputFrame(torque=2.0 if k % 2 else 1.0))
    time.sleep(0.003)
print("NOT SIGNALLED", flush=True)
"""


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT])
def test_signal_during_upload_zeroes_and_exits_without_deadlock(tmp_path, sig):
    log = tmp_path / "ff.log"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-c", CHILD_SIGNAL_IN_UPLOAD, str(int(sig)), str(log)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        assert p.stdout.readline().strip() == "SIGNAL"
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pytest.fail(f"signal {sig.name} during an upload: the adapter hangs in its own handler")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    lines = log.read_text().splitlines()
    uploads = [ln.split() for ln in lines if ln.startswith("upload")]
    assert any(int(u[2]) > 0 for u in uploads), lines
    assert int(uploads[-1][2]) == 0, lines[-5:]
    assert any(ln.startswith("erase") for ln in lines) and lines[-1] == "close", lines[-5:]
    assert p.returncode == 128 + sig
