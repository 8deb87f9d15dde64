"""Start a distributed run through the infra launcher (:mod:`services.bus.launcher`).

:func:`launch_profile` writes the run profile (``run.toml``) and builds a launcher profile
whose services are the node modules of this platform, an embedded router on a free
loopback port (``tcp/127.0.0.1:0``), one log per service in ``<out>/logs``.
:class:`Collector` listens to the loop topics from its own session and keeps every sample
by step (for tests, the demo and the benchmarks).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from schemas import assist_pb2, driver_pb2, metrics_pb2, safety_pb2, vehicle_pb2

from ..bus import keys
from .profile import RunProfile

#: node modules by service name (started as ``python -m <module>``)
MODULES = {
    "vehicle": "services.vehicle.node",
    "driver": "services.driver.node",
    "assistance": "services.assistance.node",
    "metrics": "services.metrics.node",
    "identification": "services.identification.node",
    "recorder": "services.recorder.node",
}
#: start order (the launcher stops in reverse order: the recorder last)
ORDER = ("recorder", "metrics", "identification", "assistance", "driver", "vehicle")


def launcher_profile(run: RunProfile, out: Path, services: list[str], *, recorder_args: list[str] | None = None,
                     restart: str = "on-failure", max_restarts: int = 3, ready_timeout: float = 60.0,
                     nice_observers: int = 0, extra_args: dict[str, list[str]] | None = None):
    """The :class:`services.bus.profile.Profile` that starts ``services`` for ``run``."""
    from ..bus.profile import parse_profile

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_file = out / "run.toml"
    run_file.write_text(run.to_toml())
    specs = []
    for name in [s for s in ORDER if s in services]:
        cmd = ["{python}", "-m", MODULES[name], "--rig", "{rig}", "--router", "{router}"]
        if name == "recorder":
            cmd += list(recorder_args or [])
        else:
            cmd += ["--profile", str(run_file)]
        cmd += list((extra_args or {}).get(name, []))
        spec = {"name": name, "command": cmd, "restart": restart, "max_restarts": max_restarts,
                "restart_delay": 0.1}
        if nice_observers and name in ("recorder", "metrics", "identification"):
            spec["nice"] = int(nice_observers)
        specs.append(spec)
    data = {
        "profile": {"name": "run", "rig": run.rig, "log_dir": str(out / "logs"), "ready_timeout": ready_timeout,
                    "stop_timeout": 10.0},
        "router": {"embedded": True, "listen": ["tcp/127.0.0.1:0"], "lease_ms": 1000},
        "service": specs,
    }
    return parse_profile(data, str(out / "launch.toml"))


class Collector:
    """Every loop sample by step, from its own zenoh session (peer of the router).

    Attributes
    ----------
    state : step -> VehicleState; driver : step -> DriverInput; applied, command : step -> message.
    events : list of SafetyEvent; trial : the TrialSummary once received; live : MetricsLive list.
    """

    def __init__(self, session, rig: str, dt: float) -> None:
        from ..bus.typed import TypedSubscriber

        self.dt = dt
        self.cond = threading.Condition()
        self.state: dict[int, object] = {}
        self.driver: dict[int, object] = {}
        self.applied: dict[int, object] = {}
        self.command: dict[int, object] = {}
        self.events: list = []
        self.live: list = []
        self.trial = None
        self.done = threading.Event()

        def put(store, step_of):
            def cb(msg, key, recv_ns):  # noqa: ARG001
                with self.cond:
                    store[step_of(msg)] = msg
                    self.cond.notify_all()
            return cb

        by_step = lambda m: int(m.step)  # noqa: E731
        by_time = lambda m: int(round(m.header.sim_time / dt))  # noqa: E731
        self.subs = [
            TypedSubscriber(session, keys.vehicle_state(rig), vehicle_pb2.VehicleState, put(self.state, by_step)),
            TypedSubscriber(session, keys.driver_input(rig), driver_pb2.DriverInput, put(self.driver, by_time)),
            TypedSubscriber(session, keys.assist_applied(rig), assist_pb2.AssistApplied, put(self.applied, by_step)),
            TypedSubscriber(session, keys.assist_command(rig), assist_pb2.AssistCommand, put(self.command, by_step)),
            TypedSubscriber(session, keys.safety_event(rig), safety_pb2.SafetyEvent, self._on_event),
            # indicators may be NaN (undefined, e.g. P_c without assistance): keep them
            TypedSubscriber(session, keys.metrics_live(rig), metrics_pb2.MetricsLive, self._on_live,
                            drop_non_finite=False),
            TypedSubscriber(session, keys.metrics_trial(rig), metrics_pb2.TrialSummary, self._on_trial,
                            drop_non_finite=False),
        ]

    def _on_event(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        with self.cond:
            self.events.append(msg)
            self.cond.notify_all()

    def _on_live(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        with self.cond:
            self.live.append(msg)

    def _on_trial(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        with self.cond:
            self.trial = msg
            self.cond.notify_all()
        self.done.set()

    def wait_applied(self, n: int, timeout: float) -> bool:
        """Wait until ``assist/applied`` of steps ``0..n-1`` arrived (True) or ``timeout`` s passed."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not all(k in self.applied for k in (n - 1,)) or len(self.applied) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True

    def wait_trial(self, timeout: float) -> bool:
        return self.done.wait(timeout)

    def arrays(self, n: int, timeout: float = 30.0) -> dict:
        """``lateral_offset_cg``, ``driver_torque``, ``assist_torque`` (n,) for steps ``0..n-1``.

        Waits (at most ``timeout`` s) until state, driver input and applied torque of every step
        have arrived: the topics are delivered independently, so the last applied torque may
        come before the last driver input. KeyError names a step still missing after that."""
        import numpy as np

        deadline = time.monotonic() + timeout
        with self.cond:
            stores = (self.state, self.driver, self.applied)
            missing = [[k for k in range(n) if k not in d] for d in stores]

            def complete() -> bool:
                for i, d in enumerate(stores):
                    missing[i] = [k for k in missing[i] if k not in d]
                return not any(missing)

            while not complete():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(left)
            return {
                "lateral_offset_cg": np.array([self.state[k].lateral_offset_cg for k in range(n)]),
                "steering_angle": np.array([self.state[k].steering_angle for k in range(n)]),
                "driver_torque": np.array([self.driver[k].torque for k in range(n)]),
                "assist_torque": np.array([self.applied[k].torque for k in range(n)]),
            }

    def close(self) -> None:
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:
                pass


class RunHarness:
    """Services of ``run`` started by the launcher (router on a free port, recorder to
    ``<tmp_path>/rec.mcap``), a :class:`Collector` on its own session and a ``tester``
    liveliness token; :meth:`close` stops everything and returns the exit codes."""

    def __init__(self, tmp_path, run: RunProfile, services, recorder=True, extra_args=None):
        from ..bus.config import open_session
        from ..bus.launcher import Launcher
        from ..bus.liveliness import declare_alive

        tmp_path = Path(tmp_path)
        self.run = run
        self.rec = tmp_path / "rec.mcap"
        rec_args = ["--path", str(self.rec), "--flush-ms", "20"]
        svcs = list(services) + (["recorder"] if recorder else [])
        self.la = Launcher(launcher_profile(run, tmp_path, svcs, recorder_args=rec_args, extra_args=extra_args),
                           out=open(tmp_path / "launcher.log", "a"))
        self.session = self.col = self.token = None
        try:
            self.la.start()
            self.session = open_session(self.la.router_endpoint)
            self.col = Collector(self.session, run.rig, run.dt)
            self.token = declare_alive(self.session, run.rig, "tester")
            self.la.wait_ready(60)
        except BaseException:
            self.close()
            raise

    def close(self):
        for obj in (self.col,):
            if obj is not None:
                obj.close()
        if self.token is not None:
            self.token.undeclare()
        if self.session is not None:
            self.session.close()
            self.session = None
        return self.la.stop()
