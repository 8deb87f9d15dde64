"""Bus: real zenoh sessions and real router processes (free ports from the OS, readiness from
ready lines, liveliness and matching status; no fixed sleeps)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas import driver_pb2, safety_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import check_endpoint, config_dict, open_session, peer_config
from services.runtime.launcher import Launcher
from services.bus.liveliness import AliveMonitor, BusTimeout, declare_alive, wait_for_services, wait_matching
from services.runtime.profile import load_launch_profile as load_profile, parse_profile
from services.runtime.router import spawn_router
from services.bus.typed import TypedPublisher, TypedSubscriber, count_gap, decode, DecodeFailure, non_finite_fields
from services.errors import InputError

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

REPO = Path(__file__).resolve().parents[1]
RIG = f"t{os.getpid()}"


@pytest.fixture(scope="module")
def router():
    r = spawn_router(rig=RIG, lease_ms=1000)
    yield r
    assert r.stop() == 0


@pytest.fixture()
def two_sessions(router):
    a = open_session(router.endpoint, lease_ms=1000)
    b = open_session(router.endpoint, lease_ms=1000)
    yield a, b
    a.close()
    b.close()


# ---------------------------------------------------------------- configuration (pure)
def test_config_defaults_loopback_multicast_off():
    cfg = peer_config("tcp/127.0.0.1:7447", lease_ms=1000)
    assert cfg["mode"] == "peer"
    assert cfg["scouting/multicast/enabled"] is False
    assert cfg["scouting/gossip/enabled"] is True
    assert cfg["listen/endpoints"] == ["tcp/127.0.0.1:0"]
    assert cfg["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert cfg["transport/link/tx/lease"] == 1000


@pytest.mark.parametrize("bad", ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "", 7447])
def test_bad_endpoint_raises_input_error(bad):
    with pytest.raises(InputError, match="listen"):
        config_dict("peer", listen=bad)
    with pytest.raises(InputError, match="router"):
        check_endpoint("router", bad)


def test_bad_mode_and_lease_raise_input_error():
    with pytest.raises(InputError, match="mode"):
        config_dict("broker")
    with pytest.raises(InputError, match="lease_ms"):
        config_dict("peer", lease_ms=5)


def test_non_finite_fields_and_decode():
    m = vehicle_pb2.RoadPreview(curvature=float("nan"), curvatures_ahead=[0.0, float("inf")])
    m.header.sim_time = -math.inf
    assert sorted(non_finite_fields(m)) == ["curvature", "curvatures_ahead[1]", "header.sim_time"]
    assert non_finite_fields(vehicle_pb2.RoadPreview(curvature=0.01)) == []
    with pytest.raises(DecodeFailure, match="VehicleState"):
        decode(vehicle_pb2.VehicleState, b"\xff\xff\xff\xff")
    with pytest.raises(DecodeFailure, match="no header"):
        decode(vehicle_pb2.VehicleState, vehicle_pb2.VehicleState(speed=1.0).SerializeToString())
    s = vehicle_pb2.VehicleState(step=3)
    s.header.seq = 1
    with pytest.raises(DecodeFailure, match="unknown fields"):
        decode(driver_pb2.DriverInput, s.SerializeToString())
    assert count_gap({}, "a", 5) == (0, False)
    d = {"a": 5}
    assert count_gap(d, "a", 9) == (3, False) and count_gap(d, "a", 1) == (0, True)


# ---------------------------------------------------------------- pub/sub through a router process
def test_typed_pubsub_block_no_loss(two_sessions):
    a, b = two_sessions
    key = keys.driver_input(RIG)
    got: list[driver_pb2.DriverInput] = []
    sub = TypedSubscriber(b, key, driver_pb2.DriverInput)
    pub = TypedPublisher(a, key, driver_pb2.DriverInput, sender="driver")
    wait_matching(pub, 10)
    assert pub.matching
    n = 2000
    t0 = time.time_ns()
    for i in range(n):
        pub.put(driver_pb2.DriverInput(torque=0.001 * i, angle=0.1, rate=-0.2), sim_time=i * 1e-3)
    for _ in range(n):
        got.append(sub.recv(timeout=10))
    assert [m.header.seq for m in got] == list(range(1, n + 1))
    assert got[-1].torque == pytest.approx(0.001 * (n - 1))
    assert got[10].header.sim_time == pytest.approx(0.010)
    assert all(m.header.sender == "driver" for m in got)
    assert t0 <= got[0].header.stamp_ns <= time.time_ns()
    assert sub.stats.sequence_gaps == 0 and sub.stats.decode_errors == 0
    with pytest.raises(InputError, match="msg"):
        pub.put(vehicle_pb2.VehicleState())
    sub.undeclare()
    pub.undeclare()


def test_garbage_wrong_type_and_nan_are_counted_not_raised(two_sessions):
    a, b = two_sessions
    key = keys.vehicle_state(RIG)
    sub = TypedSubscriber(b, key, vehicle_pb2.VehicleState)
    pub = TypedPublisher(a, key, vehicle_pb2.VehicleState, sender="vehicle")
    wait_matching(pub, 10)
    pub.put_bytes(b"\xff\xfe garbage \x00\x01")                      # undecodable
    wrong_pb = safety_pb2.SafetyEvent(kind=2, reason="x")              # string field 3 -> wrong wire type
    wrong_pb.header.seq = 1
    pub.put_bytes(wrong_pb.SerializeToString())
    pub.put(vehicle_pb2.VehicleState(speed=float("nan")))             # non-finite: dropped
    pub.put(vehicle_pb2.VehicleState(speed=18.0, step=4))             # good one still delivered
    msg = sub.recv(timeout=10)
    assert msg.speed == 18.0 and msg.step == 4
    assert sub.stats.received == 4
    assert sub.stats.decode_errors == 2
    assert sub.stats.non_finite == 1
    assert sub.stats.delivered == 1
    # the NaN message used seq 1, the good one seq 2: no gap although the NaN one was dropped
    assert sub.stats.sequence_gaps == 0
    sub.undeclare()
    pub.undeclare()


def test_sequence_gaps_are_counted(two_sessions):
    a, b = two_sessions
    key = keys.clock_tick(RIG)
    from schemas import clock_pb2

    sub = TypedSubscriber(b, key, clock_pb2.ClockTick)
    pub = TypedPublisher(a, key, clock_pb2.ClockTick, sender="vehicle")
    wait_matching(pub, 10)
    for seq in (1, 2, 5, 6, 10):
        m = clock_pb2.ClockTick(step=seq)
        m.header.seq, m.header.sender = seq, "vehicle"
        pub.put(m, keep_header=True)
    for _ in range(5):
        sub.recv(timeout=10)
    assert sub.stats.sequence_gaps == 2 + 3
    sub.undeclare()
    pub.undeclare()


def test_wait_matching_times_out_without_subscriber(two_sessions):
    a, _ = two_sessions
    pub = TypedPublisher(a, keys.metrics_live(RIG) + "/nobody", vehicle_pb2.VehicleState, sender="x")
    t = time.monotonic()
    with pytest.raises(BusTimeout, match="no subscriber"):
        wait_matching(pub, 0.3)
    assert time.monotonic() - t < 3
    pub.undeclare()


# ---------------------------------------------------------------- liveliness with real processes
def _probe(router_endpoint: str, name: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.runtime.probe", "--rig", RIG, "--router",
                             router_endpoint, "--name", name, *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_liveliness_probe_process_and_sigkill(router):
    s = open_session(router.endpoint, lease_ms=1000)
    p = _probe(router.endpoint, "probe-a")
    try:
        wait_for_services(s, RIG, ["probe-a", "router"], timeout=20)
        mon = AliveMonitor(s, RIG)
        mon.wait(["probe-a"], 5)
        p.send_signal(signal.SIGKILL)
        p.wait(5)
        t = time.monotonic()
        mon.wait(["probe-a"], 5, alive=False)
        assert time.monotonic() - t < 2.0  # killed process: token gone long before the lease
        mon.close()
        with pytest.raises(BusTimeout, match="probe-a"):
            wait_for_services(s, RIG, ["probe-a"], timeout=0.3)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
        s.close()


def test_probe_sigterm_exits_cleanly(router):
    s = open_session(router.endpoint)
    p = _probe(router.endpoint, "probe-b")
    try:
        wait_for_services(s, RIG, ["probe-b"], timeout=20)
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        s.close()


# ---------------------------------------------------------------- two routers, separate processes
def test_two_bridged_routers_pub_on_one_sub_on_other():
    ra = spawn_router(lease_ms=1000)
    rb = spawn_router(connect=ra.endpoint, lease_ms=1000)
    try:
        assert ra.endpoint != rb.endpoint
        # clients: every sample must cross the router-router link
        from services.bus.config import client_config, to_zenoh
        import zenoh

        sa = zenoh.open(to_zenoh(client_config(ra.endpoint)))
        sb = zenoh.open(to_zenoh(client_config(rb.endpoint)))
        key = keys.assist_command(RIG + "x")
        from schemas import assist_pb2

        sub = TypedSubscriber(sb, key, assist_pb2.AssistCommand)
        pub = TypedPublisher(sa, key, assist_pb2.AssistCommand, sender="assistance")
        wait_matching(pub, 15)
        for i in range(100):
            pub.put(assist_pb2.AssistCommand(torque=i * 0.1, feedforward_torque=i * 0.05, feedback_torque=i * 0.05))
        got = [sub.recv(timeout=10) for _ in range(100)]
        assert [m.header.seq for m in got] == list(range(1, 101))
        assert got[-1].torque == pytest.approx(9.9)
        # liveliness crosses the bridge as well
        token = declare_alive(sa, RIG + "x", "far-service")
        wait_for_services(sb, RIG + "x", ["far-service"], timeout=10)
        token.undeclare()
        sa.close()
        sb.close()
    finally:
        assert rb.stop() == 0
        assert ra.stop() == 0


def test_deploy_json5_files_parse_and_local_router_config_runs():
    import zenoh

    files = sorted((REPO / "deploy").rglob("*.json5"))
    assert len(files) >= 6
    for f in files:
        zenoh.Config.from_file(str(f))  # zenoh's own parser and validation
    # the one-machine router file, with the port overridden by a free one
    proc = subprocess.Popen([sys.executable, "-m", "services.runtime.router", "--config",
                             str(REPO / "deploy" / "zenoh-local.json5"), "--listen", "tcp/127.0.0.1:0",
                             "--rig", RIG + "c"], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        from services.runtime.router import parse_ready_line

        zid, locs = parse_ready_line(line)
        assert locs and locs[0].startswith("tcp/127.0.0.1:") and not locs[0].endswith(":7447")
        s = open_session(locs[0])
        wait_for_services(s, RIG + "c", ["router"], timeout=10)
        s.close()
    finally:
        proc.terminate()
        assert proc.wait(10) == 0


# ---------------------------------------------------------------- profiles and the launcher
def _profile(tmp_path: Path, services: str, rig: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(f"""
[profile]
name = "test"
rig = "{rig}"
log_dir = "{tmp_path / 'logs'}"
ready_timeout = 30.0
stop_timeout = 5.0

[router]
embedded = true
listen = ["tcp/127.0.0.1:0"]
lease_ms = 1000
{services}
""")
    return p


_PROBE = '["{python}", "-m", "services.runtime.probe", "--rig", "{rig}", "--router", "{router}", "--name", "{name}"]'


def test_profile_validation_names_the_field():
    with pytest.raises(InputError, match="restart = 'sometimes'"):
        parse_profile({"service": [{"name": "a", "command": ["x"], "restart": "sometimes"}]}, "p.toml")
    with pytest.raises(InputError, match="unknown placeholder"):
        parse_profile({"service": [{"name": "a", "command": ["{nope}"]}]}, "p.toml")
    with pytest.raises(InputError, match="listen"):
        parse_profile({"router": {"listen": ["localhost"]}}, "p.toml")
    with pytest.raises(InputError, match="used twice"):
        parse_profile({"service": [{"name": "a", "command": ["x"]}, {"name": "a", "command": ["y"]}]}, "p.toml")
    with pytest.raises(InputError, match="max_restarts"):
        parse_profile({"service": [{"name": "a", "command": ["x"], "max_restarts": "3"}]}, "p.toml")
    with pytest.raises(InputError, match="does not exist"):
        load_profile("/nonexistent/p.toml")


def test_deploy_sim_profile_is_valid():
    prof = load_profile(REPO / "deploy" / "sim.toml")
    assert prof.router.embedded and prof.services
    assert prof.services[0].name == "recorder"  # first started, last stopped


def test_launcher_restarts_killed_service_and_stops_cleanly(tmp_path):
    rig = RIG + "l"
    services = f"""
[[service]]
name = "p1"
command = {_PROBE}
restart = "on-failure"
max_restarts = 2
restart_delay = 0.0

[[service]]
name = "p2"
command = {_PROBE}
restart = "no"

[[service]]
name = "p3"
command = ["{{python}}", "-m", "services.runtime.probe", "--rig", "{{rig}}", "--router", "{{router}}", "--name", "{{name}}", "--exit-after", "0.5", "--exit-code", "3"]
restart = "on-failure"
max_restarts = 1
restart_delay = 0.0
alive = false
"""
    la = Launcher(load_profile(_profile(tmp_path, services, rig)), out=sys.stderr)
    la.start()
    try:
        la.wait_ready(30)
        events = TypedSubscriber(la.session, keys.safety_event(rig), safety_pb2.SafetyEvent)
        # wait until our subscriber reaches the launcher's own publisher
        wait_matching(la._events, 10)
        first_pid = la.children[0].proc.pid
        os.kill(first_pid, signal.SIGKILL)
        la.monitor.wait(["p1"], 5, alive=False)
        deadline = time.monotonic() + 20
        while not (la.children[0].restarts == 1 and la.children[0].running) and time.monotonic() < deadline:
            la.supervise_once()
            time.sleep(0.02)  # polling the supervisor, bounded by the deadline
        assert la.children[0].restarts == 1 and la.children[0].proc.pid != first_pid
        la.monitor.wait(["p1"], 20)
        ev = events.recv(timeout=10)
        while ev.source != "p1":
            ev = events.recv(timeout=10)
        assert ev.kind == safety_pb2.SafetyEvent.SERVICE_RESTART and ev.value == -signal.SIGKILL
        # p3 exits with 3 twice: restarted once then given up
        deadline = time.monotonic() + 20
        while not la.children[2].failed and time.monotonic() < deadline:
            la.supervise_once()
            time.sleep(0.02)
        st = la.status()
        assert st["p3"]["failed"] and st["p3"]["restarts"] == 1 and st["p3"]["exits"] == [3, 3]
        assert st["p2"]["alive"] and st["p2"]["restarts"] == 0
        pids = [c.proc.pid for c in la.children if c.proc is not None]
        events.undeclare()
    finally:
        codes = la.stop()
    assert codes["p1"] == 0 and codes["p2"] == 0 and codes["router"] == 0
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    log = (tmp_path / "logs" / "p1.log").read_text()
    assert "restart 1" in log and (tmp_path / "logs" / "router.log").exists()


def test_launcher_kills_and_restarts_a_frozen_service(tmp_path):
    rig = RIG + "f"
    services = f"""
[[service]]
name = "frozen"
command = {_PROBE}
restart_delay = 0.0
health_timeout = 0.3
"""
    la = Launcher(load_profile(_profile(tmp_path, services, rig)), out=sys.stderr)
    la.start()
    try:
        la.wait_ready(30)
        child = la.children[0]
        pid = child.proc.pid
        os.kill(pid, signal.SIGSTOP)  # frozen: the token disappears only when the 1 s lease expires
        deadline = time.monotonic() + 20
        while not (child.restarts == 1 and child.running) and time.monotonic() < deadline:
            la.supervise_once()
            time.sleep(0.02)  # polling the supervisor, bounded by the deadline
        assert child.health_kills == 1 and child.exits == [-signal.SIGKILL] and child.proc.pid != pid
        la.wait_ready(20)
    finally:
        la.stop()


def test_ecopilot_up_cli_restart_recorded_and_sigterm_clean_shutdown(tmp_path):
    """`ecopilot up` as a process: recorder + two probes; a SIGKILLed probe is restarted and the
    restart is in the recording; SIGTERM stops everything and leaves a finished MCAP file."""
    rig = RIG + "u"
    rec_dir = tmp_path / "rec"
    services = f"""
[[service]]
name = "recorder"
command = ["{{python}}", "-m", "services.recorder.node", "--rig", "{{rig}}", "--router", "{{router}}", "--out", "{rec_dir}", "--participant", "t1", "--condition", "c", "--trial", "1", "--profile", "{{profile}}"]

[[service]]
name = "pa"
command = {_PROBE}
restart_delay = 0.0

[[service]]
name = "pb"
command = {_PROBE}
"""
    prof = _profile(tmp_path, services, rig)
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--profile", str(prof)],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=REPO)
    lines = []

    def read_until(text: str) -> None:
        for line in proc.stderr:
            lines.append(line)
            if text in line:
                return
        raise AssertionError("".join(lines))

    try:
        read_until("services up")
        assert any("all 3 services up" in x for x in lines), "".join(lines)
        pids = {x.split("started ")[1].split(" ")[0]: int(x.split(" pid ")[1].split(":")[0])
                for x in lines if x.startswith("[launcher] started")}
        assert set(pids) == {"recorder", "pa", "pb"}
        os.kill(pids["pa"], signal.SIGKILL)
        read_until("restarted pa")
        read_until("pa alive")
        proc.send_signal(signal.SIGTERM)
        rest = proc.stderr.read()
        assert proc.wait(30) == 0, rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # reverse order: the recorder (first) stops last, just before the router
    assert "stopped: pb=0, pa=0, recorder=0, router=0" in rest, rest
    for pid in pids.values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    (path,) = rec_dir.glob("t1/*_t1_c_t01.mcap")   # recording_path: <out>/<participant>/<date>_<p>_<c>_t<NN>.mcap
    from mcap.reader import make_reader

    with open(path, "rb") as f:  # the seeking reader needs a finished file (summary + footer)
        reader = make_reader(f)
        assert reader.get_summary() is not None
        events = [safety_pb2.SafetyEvent.FromString(m.data)
                  for _s, _c, m in reader.iter_messages(topics=[keys.safety_event(rig)])]
        atts = [a.name for a in reader.iter_attachments()]
    assert [(e.kind, e.source) for e in events] == [(safety_pb2.SafetyEvent.SERVICE_RESTART, "pa")]
    assert events[0].value == -signal.SIGKILL
    assert "p.toml" in atts


def test_launcher_names_a_service_it_did_not_start_as_another_launchers(tmp_path):
    """A lab of several hosts: one launcher hears every host's liveliness on the rig; a service it
    did not start is said to be another launcher's, its own are not."""
    import io
    from types import SimpleNamespace

    from services.runtime.launcher import Child, Launcher

    out = io.StringIO()
    la = Launcher(load_profile(_profile(tmp_path, "", "hosts")), out=out)
    la.children.append(Child(spec=SimpleNamespace(name="recorder", alive=True), argv=[]))
    la.started = True
    la._on_alive("recorder", True)
    la._on_alive("assistance", False)
    assert out.getvalue().splitlines() == [
        "[launcher] recorder alive",
        "[launcher] assistance gone (not started by this launcher: another launcher, on this host or another, "
        "or `ecopilot session`'s trial recorder)"]


def test_a_service_that_exits_before_it_is_alive_fails_the_start_at_once(tmp_path):
    """A newcomer's adapter died at start with a traceback and the launcher waited out its 30 s
    ready_timeout before saying the service was "not alive". Now the start fails as soon as the
    process has exited without a restart, naming it, its exit code and its log's last lines."""
    from services.runtime.launcher import LaunchError

    rig = f"exit{os.getpid()}"
    services = f"""
[[service]]
name = "ok"
command = {_PROBE}
restart = "no"

[[service]]
name = "dies"
command = ["{{python}}", "-c", "import sys; print('NameError: boom', file=sys.stderr); sys.exit(1)"]
restart = "no"
"""
    la = Launcher(load_profile(_profile(tmp_path, services, rig)), out=sys.stderr)
    la.start()
    try:
        t = time.monotonic()
        with pytest.raises(LaunchError) as e:
            la.wait_ready(30)
        assert time.monotonic() - t < 15, "waited out the ready timeout"
        msg = str(e.value)
        assert msg.startswith("dies exited with 1 before it was alive (log: ") and "NameError: boom" in msg, msg
    finally:
        la.stop()
