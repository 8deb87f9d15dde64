"""Live view: the bridge process serves the bus to a real Foxglove WebSocket client.

A router and the bridge run as processes; this test publishes typed messages on the bus and
reads them with a protocol client on a plain socket (``services.liveview.wsclient``): every
table topic is advertised as a protobuf channel whose schema is the FileDescriptorSet, payloads
decode with a class built from that advertised schema alone, garbage is not forwarded, a
per-service topic is advertised when first seen, SIGTERM ends the process with 0 and removes
its liveliness token.
"""

from __future__ import annotations

import base64
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk (extra 'live'/'test') is not installed")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from schemas import assist_pb2, health_pb2, metrics_pb2, vehicle_pb2
from services.bus import keys
from services.bus.config import open_session
from services.bus.liveliness import AliveMonitor, wait_matching
from services.runtime.router import spawn_router
from services.bus.typed import TypedPublisher
from services.liveview.wsclient import FoxgloveWSClient, MessageData

pytestmark = pytest.mark.realtime   # wall-clock deadlines or rates: run alone (make test)

RIG = f"lv{os.getpid()}"
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Proc:
    """A child process whose stdout lines are collected by a thread."""

    def __init__(self, argv: list[str]) -> None:
        self.p = subprocess.Popen([sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, cwd=REPO)
        self.lines: list[str] = []
        self.err: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, args=(self.p.stdout, self.lines), daemon=True).start()
        threading.Thread(target=self._read, args=(self.p.stderr, self.err), daemon=True).start()

    def _read(self, stream, sink) -> None:
        for line in stream:
            with self._cond:
                sink.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, prefix: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for ln in self.lines:
                    if ln.startswith(prefix):
                        return ln
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no line {prefix!r} within {timeout} s; stderr: {self.err[-10:]}")
                if self.p.poll() is not None:
                    raise AssertionError(f"exited {self.p.returncode} before {prefix!r}; stderr: {self.err[-10:]}")
                self._cond.wait(min(left, 0.5))

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
        self.p.wait(10)


def _bridge(router_ep: str, port: int = 0) -> Proc:
    return Proc(["-m", "services.liveview.node", "--rig", RIG, "--router", router_ep, "--port", str(port),
                 "--period-ms", "5", "--lease-ms", "1000"])


def _class_from_advertised(ch: dict):
    """Message class built only from the advertised schema (no import of schemas/)."""
    assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))


def _wait_advertised(cli: FoxgloveWSClient, topics: set[str], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not topics <= {c["topic"] for c in cli.channels.values()}:
        left = deadline - time.monotonic()
        assert left > 0, f"not advertised: {sorted(topics - {c['topic'] for c in cli.channels.values()})}"
        try:
            cli.next_event(timeout=left)
        except TimeoutError:
            pass


def _publish_until_received(cli, subs: dict[int, str], publish, timeout: float) -> dict[str, list[MessageData]]:
    """Call ``publish()`` repeatedly until every subscription got data (the WS subscribe is
    asynchronous and the bus has no history), collecting the message data by topic."""
    got: dict[str, list[MessageData]] = {t: [] for t in subs.values()}
    deadline = time.monotonic() + timeout
    while not all(got.values()):
        assert time.monotonic() < deadline, f"no data on {[t for t, v in got.items() if not v]}"
        publish()
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            try:
                ev = cli.next_event(timeout=max(0.001, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(ev, MessageData) and ev.subscription_id in subs:
                got[subs[ev.subscription_id]].append(ev)
    return got


def test_bridge_process_serves_bus_to_foxglove_client():
    router = spawn_router(rig=RIG, lease_ms=1000)
    bridge = other = None
    session = None
    try:
        bridge = _bridge(router.endpoint)
        ready = bridge.wait_line("ecopilot-liveview ready", 30)
        port = int(ready.split("port=")[1].split()[0])
        assert port > 0 and f"url=ws://127.0.0.1:{port}" in ready
        session = open_session(router.endpoint, lease_ms=1000)
        mon = AliveMonitor(session, RIG)
        mon.wait(["liveview"], 20)

        # a second bridge on the same port: one-line error, exit 2, no traceback
        other = _bridge(router.endpoint, port)
        assert other.p.wait(30) == 2
        other.stop()
        text = "\n".join(other.err)
        assert f"--host/--port: cannot serve on 127.0.0.1:{port}" in text and "Traceback" not in text

        cli = FoxgloveWSClient(f"ws://127.0.0.1:{port}", timeout=10)
        assert cli.subprotocol == "foxglove.sdk.v1"
        fixed = {f"ecopilot/{RIG}/{s}" for s in keys.TOPICS}
        _wait_advertised(cli, fixed, 10)
        assert cli.server_info and cli.server_info["op"] == "serverInfo"
        for topic in fixed:
            ch = cli.channel_by_topic(topic)
            cls = keys.message_type(topic)
            assert ch["schemaName"] == cls.DESCRIPTOR.full_name, topic
            adv_cls = _class_from_advertised(ch)
            assert [f.name for f in adv_cls.DESCRIPTOR.fields] == [f.name for f in cls.DESCRIPTOR.fields]

        topics = {"vehicle/state": vehicle_pb2.VehicleState, "assist/command": assist_pb2.AssistCommand,
                  "metrics/live": metrics_pb2.MetricsLive}
        pubs = {t: TypedPublisher(session, f"ecopilot/{RIG}/{t}", c, sender="test") for t, c in topics.items()}
        for p in pubs.values():
            wait_matching(p, 10)
        subs = {cli.subscribe(cli.channel_by_topic(f"ecopilot/{RIG}/{t}")["id"]): t for t in topics}
        classes = {t: _class_from_advertised(cli.channel_by_topic(f"ecopilot/{RIG}/{t}")) for t in topics}
        raw = session.declare_publisher(keys.vehicle_state(RIG))
        sent: dict[str, dict[int, object]] = {t: {} for t in topics}

        def publish() -> None:
            raw.put(b"\xff\xfe not a VehicleState")  # garbage: must never reach the client
            k = pubs["vehicle/state"].seq + 1
            m = vehicle_pb2.VehicleState(lateral_offset_cg=0.01 * k, aligning_torque=-0.5 * k, speed=18.0, step=k)
            pubs["vehicle/state"].put(m, sim_time=0.001 * k)
            sent["vehicle/state"][m.header.seq] = m
            a = assist_pb2.AssistCommand(torque=1.25 + k, feedforward_torque=0.75, feedback_torque=0.5 + k, step=k)
            pubs["assist/command"].put(a)
            sent["assist/command"][a.header.seq] = a
            w = metrics_pb2.MetricsLive(window_start=k, window_end=k + 1.0, samples=100)
            w.indicators.lateral_error_max = 0.2 + k
            pubs["metrics/live"].put(w)
            sent["metrics/live"][w.header.seq] = w

        t_pub = time.time_ns()
        got = _publish_until_received(cli, subs, publish, 20)
        for t, events in got.items():
            for ev in events:
                adv = classes[t].FromString(ev.payload)             # decodes with the advertised schema
                ours = topics[t].FromString(ev.payload)             # and with the schemas/ class
                assert ours == sent[t][ours.header.seq], t          # the very message published
                assert adv.SerializeToString() == ev.payload
                assert adv.header.sender == "test" and adv.header.seq == ours.header.seq
                assert ev.log_time >= t_pub                         # log time = receive time [Unix ns]
        assert got["vehicle/state"][0].payload and classes["vehicle/state"].FromString(
            got["vehicle/state"][0].payload).speed == 18.0

        # a per-service topic appears when first seen
        hp = TypedPublisher(session, keys.health(RIG, "probe"), health_pb2.ServiceHealth, sender="probe")
        wait_matching(hp, 10)
        hp.put(health_pb2.ServiceHealth(service="probe", state=health_pb2.ServiceHealth.READY))
        _wait_advertised(cli, {keys.health(RIG, "probe")}, 10)
        assert cli.channel_by_topic(keys.health(RIG, "probe"))["schemaName"] == "ecopilot.v1.ServiceHealth"
        cli.close()

        # clean shutdown: SIGTERM -> exit 0, token gone, counters logged (garbage counted)
        bridge.p.send_signal(signal.SIGTERM)
        assert bridge.p.wait(15) == 0
        mon.wait(["liveview"], 10, alive=False)
        bridge.stop()
        exit_line = next(ln for ln in bridge.err if "exit counters" in ln)
        assert "'decode_errors': 0" not in exit_line and "'forwarded': 0" not in exit_line
        mon.close()
    finally:
        for p in (bridge, other):
            if p is not None:
                p.stop()
        if session is not None:
            session.close()
        router.stop()


def test_bridge_core_queue_bound_and_unwatched_channels():
    """Without a WebSocket subscriber nothing is decoded; a full queue drops and counts."""
    import foxglove

    from services.liveview.bridge import Bridge

    b = Bridge("core", foxglove.Context(), max_queue=3)
    assert set(b.topics()) == {f"ecopilot/core/{s}" for s in keys.TOPICS}
    m = vehicle_pb2.VehicleState(speed=1.0)
    m.header.seq, m.header.sender = 1, "t"
    for _ in range(5):
        b.push(keys.vehicle_state("core"), m.SerializeToString(), time.time_ns())
    b.push("ecopilot/core/not/a/topic", b"x", 0)
    assert b.pending() == 3
    assert b.drain() == 3
    st = b.stats
    assert (st.received, st.dropped, st.unwatched, st.forwarded, st.unknown_keys) == (6, 3, 3, 0, 0)
    b.push("ecopilot/core/not/a/topic", b"x", 0)
    b.push("ecopilot/other/vehicle/state", m.SerializeToString(), 0)
    b.drain()
    assert b.stats.unknown_keys == 2
    b.close()


def test_bench_liveview_short_run_delivers_everything():
    """Five loop topics at 200 Hz for 0.5 s through the bridge: the client gets every message."""
    from services.liveview.bench import bench_liveview

    res = bench_liveview(seconds=0.5, rate=200.0)
    assert res["liveview_published"] == 5 * 100
    assert res["liveview_delivered"] == res["liveview_published"] and res["liveview_lost"] == 0
    for k in ("liveview_msgs_per_s", "liveview_cpu_pct", "liveview_latency_p50_ms", "liveview_latency_p99_ms"):
        assert res[k] is not None and res[k] > 0, k
