"""Start a distributed run through the infra launcher (:mod:`services.runtime.launcher`).

:func:`launcher_profile` writes the run profile (``run.toml``) and builds the launcher profile
from the process graph of ``deploy/sim.toml`` (the one place it is written): the services asked
for, in the file's order, with overrides for a run in a test, the demo or a benchmark (an
embedded router on a free loopback port ``tcp/127.0.0.1:0``, one log per service in
``<out>/logs``, restart policy, niceness, extra arguments).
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

#: the profile whose [[service]] tables are the process graph the harness starts
SIM_PROFILE = Path(__file__).resolve().parents[2] / "deploy" / "sim.toml"
#: observers (niced with ``nice_observers``)
OBSERVERS = ("recorder", "metrics", "identification")


def launcher_profile(run: RunProfile, out: Path, services: list[str], *, recorder_args: list[str] | None = None,
                     restart: str = "on-failure", max_restarts: int = 3, ready_timeout: float = 60.0,
                     nice_observers: int = 0, extra_args: dict[str, list[str]] | None = None,
                     base: str | Path = SIM_PROFILE):
    """The :class:`services.runtime.profile.Profile` that starts ``services`` of ``base`` for ``run``.

    Each service's command is the one in ``base`` with ``{profile}`` bound to ``<out>/run.toml``
    (``run`` as a ``[run]`` table), then ``recorder_args`` (recorder) or ``extra_args[name]``
    appended (the nodes' parsers keep the last value of an option).
    """
    from ..errors import InputError
    from ..tomlio import read_toml
    from .profile import load_launch_profile, parse_profile

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_file = out / "run.toml"
    run_file.write_text(run.to_toml())
    graph = {s.name: s for s in load_launch_profile(base).services}
    unknown = [s for s in services if s not in graph]
    if unknown:
        raise InputError(f"{base}: no [[service]] named {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(graph)}")
    extra = dict(extra_args or {})
    if recorder_args:
        extra["recorder"] = list(recorder_args) + extra.get("recorder", [])
    specs = []
    for name, spec in graph.items():
        if name not in services:
            continue
        cmd = [a.replace("{profile}", str(run_file)) for a in spec.command] + list(extra.get(name, []))
        specs.append({"name": name, "command": cmd, "restart": restart, "max_restarts": max_restarts,
                      "restart_delay": 0.1, "env": dict(spec.env),
                      "nice": int(nice_observers) if name in OBSERVERS else spec.nice})
    data = {
        "profile": {"name": "run", "rig": run.rig, "log_dir": str(out / "logs"), "ready_timeout": ready_timeout,
                    "stop_timeout": 10.0},
        "router": {"embedded": True, "listen": ["tcp/127.0.0.1:0"], "lease_ms": 1000},
        "service": specs,
    }
    return parse_profile(data, str(out / "launch.toml"))


def service_command(name: str, rig: str, router: str, *extra: str, base: str | Path = SIM_PROFILE) -> list[str]:
    """The command of service ``name`` of ``base`` (placeholders bound, ``extra`` appended), for code
    that starts one process outside the launcher (benchmarks, fault injection): the command line
    stays in the profile. ``{profile}`` is ``base`` itself."""
    from ..errors import InputError
    from .profile import load_launch_profile, placeholder_values, expand

    prof = load_launch_profile(base)
    spec = next((s for s in prof.services if s.name == name), None)
    if spec is None:
        raise InputError(f"{base}: no [[service]] named {name!r}; known: {', '.join(s.name for s in prof.services)}")
    values = placeholder_values(prof, router, name) | {"rig": rig}
    return expand(spec.command, values, f"{base} [[service]] {name} command") + list(extra)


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
        from .launcher import Launcher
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
