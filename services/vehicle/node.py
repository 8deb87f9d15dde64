"""Vehicle service: integrates the vehicle-road model and owns the clock in simulation.

``python -m services.vehicle.node --router EP [--rig R] [--profile run.toml]``

Each step ``k`` it publishes ``road/preview`` and ``vehicle/state`` (step ``k``), takes the
driver torque and the assistance command of that step, applies the torque cap and slew
limit (:func:`services.lti.bound_torque`, as the in-process co-simulation does),
publishes ``assist/applied`` and steps :class:`VehicleStepper` with column torque
``Gamma_d + a`` (zero-order held) and curvature/wind first-order held.

* lockstep: waits for both inputs of step ``k`` (re-publishing the step every
  ``run.resend_s`` while they are missing, so a restarted service resynchronises). The zenoh
  callback that brings the last missing input does the step and publishes the next one itself
  (no wake-up of another thread on the critical path);
* realtime: a wall clock at ``1/dt`` Hz; it sleeps until ~0.2 ms before the deadline, then
  spins (yielding the GIL); a late input is replaced by the last value received (counted as
  ``late_*``).

The per-step arithmetic is the stepper's, compiled to Python floats
(:class:`~services.vehicle.stepper.FastVehicle`); curvature, preview and forcing are precomputed for the run.

In a simulation-only rig the vehicle is also the last stage before the (simulated) wheel, so it
obeys ``safety/command``: EMERGENCY_STOP fades the assistance to zero at the slew rate and holds
it there until RELEASE; both are reported as ``safety/event``.

When the run is over it publishes ``session/control`` STOP_TRIAL and idles until SIGTERM.
Undecodable or non-finite inputs are counted by the subscribers and ignored; a
non-finite command never reaches the wheel (the applied torque is always within the cap).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from schemas import assist_pb2, driver_pb2, safety_pb2, session_pb2, vehicle_pb2

from ..bus import keys
from ..runtime.service import Service, guarded_main, start
from ..errors import InputError
from ..lti import bound_torque
from .params import vehicle_of
from .stepper import FastVehicle, VehicleStepper

SPIN_S = 2e-4


class _Inbox:
    """Latest inputs by step, written by the zenoh callbacks (real-time mode).

    The real-time loop does not need a wake-up: it sleeps and spins to the end of the period
    anyway, then reads what arrived. Plain dict stores are atomic under the GIL.
    """

    def __init__(self, dt: float) -> None:
        self.inv_dt = 1.0 / dt
        self.dt = dt
        self.driver: dict[int, float] = {}
        self.command: dict[int, float] = {}
        self.last_driver = (-1, 0.0)
        self.last_command = (-1, 0.0)
        self.t_cmd = None

    def on_driver(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        k = int(round(msg.header.sim_time / self.dt))
        tq = msg.torque
        self.driver[k] = tq
        if k >= self.last_driver[0]:
            self.last_driver = (k, tq)

    def on_command(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        k = msg.step
        t_cmd = self.t_cmd
        if t_cmd is not None and 0 <= k < t_cmd.size and not t_cmd[k]:
            t_cmd[k] = time.perf_counter_ns()
        tq = msg.torque
        self.command[k] = tq
        if k >= self.last_command[0]:
            self.last_command = (k, tq)

    def forget_before(self, k: int) -> None:
        for d in (self.driver, self.command):
            for old in [s for s in list(d) if s < k]:   # list(d): an atomic copy (callbacks insert)
                d.pop(old, None)


def far_point_time(prof) -> float:
    """The simulated driver's far-point time [s] (``DriverParams.preview_time``, default 0: no far
    point), read from the profile's driver overrides: the vehicle room sits below the driver's."""
    v = dict(prof.driver_overrides).get("preview_time", 0.0)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
        raise InputError(f"profile run.driver_overrides.preview_time must be a number >= 0 s, got {v!r}")
    return float(v)


class _Plant:
    """The vehicle's per-step work (limits, stepping, publishing), in Python floats.

    Used by the lockstep callbacks and the real-time loop alike, so both apply exactly the
    same arithmetic. ``x`` is the state tuple ``[beta, r, psi_L, y_L, delta_d, delta_d_dot]``.
    """

    def __init__(self, svc: Service, prof, n: int, t_pub) -> None:
        track = prof.track_obj()
        vp = vehicle_of(prof)
        self.v, self.dt, self.n = prof.speed, prof.dt, n
        stepper = VehicleStepper(vp, self.v, self.dt)
        self.fast = FastVehicle(stepper)
        self.x = tuple(float(c) for c in stepper.x)
        self.step_lim = prof.torque_slew * self.dt
        self.cap = prof.torque_cap
        self.wind = float(prof.wind)
        far_time = far_point_time(prof)
        far = self.v * far_time
        self.distances = ([far] if far_time else []) + [d for d in prof.preview_distances if d != far]
        # everything known in advance: curvature at each step (k = 0..n), the preview ahead, the forcing
        t = np.arange(n + 1) * self.dt
        self.s = (self.v * t).tolist()
        rho = np.asarray(track.curvature_at(self.v * t), dtype=float)
        self.rho = rho.tolist()
        self.ahead = track.curvature_at(np.add.outer(self.v * t[:n], np.asarray(self.distances, dtype=float))).tolist() \
            if self.distances else [[] for _ in range(n)]
        self.force = self.fast.forcing(self.wind, rho)
        self.t_pub = t_pub
        rig = svc.rig
        self.p_prev = svc.pub(keys.road_preview(rig), vehicle_pb2.RoadPreview)
        self.p_state = svc.pub(keys.vehicle_state(rig), vehicle_pb2.VehicleState)
        self.p_applied = svc.pub(keys.assist_applied(rig), assist_pb2.AssistApplied)
        self.pv = vehicle_pb2.RoadPreview(preview_distances=self.distances)
        self.st = vehicle_pb2.VehicleState(speed=self.v)
        self.ap = assist_pb2.AssistApplied()
        self.a_prev = 0.0
        self.last_applied = None
        self.estop = False     # set from the safety/command callback; read once per step

    def publish_step(self, k: int) -> None:
        """``road/preview`` and ``vehicle/state`` of step ``k``."""
        t = k * self.dt
        s = self.s[k]
        pv = self.pv
        pv.curvature, pv.s = self.rho[k], s
        pv.curvatures_ahead[:] = self.ahead[k]
        self.p_prev.put(pv, sim_time=t)
        x = self.x
        gs, ycg, ay = self.fast.outputs(x, self.wind)
        st = self.st
        st.slip_angle, st.yaw_rate, st.heading_error, st.lateral_offset, st.steering_angle, st.steering_rate = x
        st.lateral_offset_cg, st.lateral_acceleration, st.aligning_torque = ycg, ay, gs
        st.s, st.step = s, k
        t_pub = self.t_pub
        if t_pub is not None and not t_pub[k]:
            t_pub[k] = time.perf_counter_ns()
        self.p_state.put(st, sim_time=t)

    def publish_applied(self, k: int, a: float, cmd: float, mag: bool, rate: bool) -> None:
        ap = self.ap
        ap.torque, ap.requested_torque, ap.magnitude_limited, ap.rate_limited, ap.step = a, cmd, mag, rate, k
        self.p_applied.put(ap, sim_time=k * self.dt)

    def finish(self, k: int, gd: float, cmd: float) -> None:
        """Apply the limits to ``cmd``, publish ``assist/applied`` of step ``k``, step to ``k + 1``."""
        a_prev = self.a_prev
        if not math.isfinite(cmd):  # the subscriber drops NaN; keep the wheel safe regardless
            cmd = a_prev
        requested = cmd
        if self.estop:              # emergency stop: fade to zero at the slew rate, hold zero
            cmd = 0.0
        if not math.isfinite(gd):
            gd = 0.0
        a, rate_lim, mag_lim = bound_torque(cmd, a_prev, self.cap, self.step_lim)
        self.last_applied = (k, a, requested, mag_lim, rate_lim)
        self.publish_applied(k, a, requested, mag_lim, rate_lim)
        self.x = self.fast.step_forced(self.x, gd + a, self.force[k])
        self.a_prev = a


class _Lockstep:
    """Lockstep in the zenoh callbacks: the callback that completes step ``k``'s inputs steps
    the plant and publishes step ``k + 1`` itself (no hand-off to another thread)."""

    def __init__(self, plant: _Plant, stop) -> None:
        self.plant = plant
        self.n = plant.n
        self.dt = plant.dt
        self.lock = threading.Lock()
        self.k = 0
        self.driver: dict[int, float] = {}
        self.command: dict[int, float] = {}
        self.done = threading.Event()
        self.stop = stop
        self.running = False

    def begin(self) -> None:
        with self.lock:
            self.running = True
            self.plant.publish_step(0)

    def on_driver(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        k = int(round(msg.header.sim_time / self.dt))
        with self.lock:
            if k >= self.k:
                self.driver[k] = msg.torque
                self._advance()

    def on_command(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        k = msg.step
        with self.lock:
            if k >= self.k:
                self.command[k] = msg.torque
                self._advance()

    def _advance(self) -> None:
        if not self.running:
            return
        drv, com, plant = self.driver, self.command, self.plant
        while True:
            k = self.k
            if k not in drv or k not in com:
                return
            if self.stop.is_set():
                self.running = False
                self.done.set()
                return
            plant.finish(k, drv.pop(k), com.pop(k))
            self.k = k = k + 1
            if k >= self.n:
                self.running = False
                self.done.set()
                return
            plant.publish_step(k)

    def resend(self) -> None:
        """Re-publish the last applied torque and the current step (a restarted service resynchronises)."""
        with self.lock:
            if not self.running:
                return
            for d in (self.driver, self.command):
                for old in [s for s in d if s < self.k]:
                    del d[old]
            if self.plant.last_applied is not None:
                self.plant.publish_applied(*self.plant.last_applied)
            self.plant.publish_step(self.k)


def run(svc: Service) -> int:
    from ..bus.liveliness import wait_for_services, wait_matching

    prof = svc.profile
    n = prof.steps(prof.track_obj())
    dt = prof.dt
    rig = svc.rig
    realtime = prof.mode == "realtime"

    timing = svc.args.timing
    t_cmd = np.zeros(n, dtype=np.int64) if timing else None   # per-step state published -> command received
    t_pub = np.zeros(n, dtype=np.int64) if timing else None
    plant = _Plant(svc, prof, n, t_pub)
    if realtime:
        inbox = _Inbox(dt)
        inbox.t_cmd = t_cmd
        on_driver, on_command = inbox.on_driver, inbox.on_command
    else:
        lock = _Lockstep(plant, svc.stop)
        on_driver, on_command = lock.on_driver, lock.on_command

        def on_command_timed(msg, key, recv_ns) -> None:
            k = msg.step
            if 0 <= k < n and not t_cmd[k]:
                t_cmd[k] = time.perf_counter_ns()
            lock.on_command(msg, key, recv_ns)

        if timing:
            on_command = on_command_timed
    svc.sub(keys.driver_input(rig), driver_pb2.DriverInput, on_driver)
    svc.sub(keys.assist_command(rig), assist_pb2.AssistCommand, on_command)
    p_event = svc.pub(keys.safety_event(rig), safety_pb2.SafetyEvent)

    def on_safety_command(msg, key, recv_ns) -> None:  # noqa: ARG001
        who = f"{msg.operator or 'operator'} ({msg.header.sender}): {msg.reason}"
        if msg.command == safety_pb2.SafetyCommand.EMERGENCY_STOP:
            plant.estop = True
            p_event.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.EMERGENCY_STOP, reason=who,
                                               source="command"))
        elif msg.command == safety_pb2.SafetyCommand.RELEASE and plant.estop:
            plant.estop = False
            p_event.put(safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.RESUMED, reason=who, source="command"))
        else:
            svc.count("bad_commands")

    svc.sub(keys.safety_command(rig), safety_pb2.SafetyCommand, on_safety_command)
    p_session = svc.pub(keys.session_control(rig), session_pb2.SessionControl)
    svc.ready(f"mode={prof.mode} steps={n} dt={dt}")

    waits = [w for w in prof.wait_for if w != svc.name]
    svc.log.info("waiting for %s", waits)
    while not svc.stop.is_set():
        try:
            wait_for_services(svc.session, rig, waits, timeout=1.0)
            wait_matching(plant.p_state, timeout=1.0)
            break
        except TimeoutError:
            continue
    if svc.stop.is_set():
        return 0

    svc.log.info("running %d steps (%s)", n, prof.mode)
    t_start = time.perf_counter()
    if realtime:
        done = _run_realtime(svc, plant, inbox, n, dt)
    else:
        lock.begin()
        last_k = 0
        while not lock.done.wait(prof.resend_s):
            if svc.stop.is_set():
                break
            if lock.k == last_k:       # no progress for resend_s: re-publish the step
                svc.count("resends")
                lock.resend()
            last_k = lock.k
        with lock.lock:
            lock.running = False
            done = lock.k
    wall = time.perf_counter() - t_start
    svc.extra["steps"] = done
    svc.log.info("run finished: %d steps in %.3f s (%.0f steps/s)", done, wall, done / wall if wall > 0 else 0.0)
    print(f"ecopilot-vehicle done steps={done} wall_s={wall:.6f}", flush=True)
    if timing:
        if realtime and done:     # the last commands may still be on their way (not lost, late)
            end = time.monotonic() + 0.2
            while not t_cmd[done - 1] and time.monotonic() < end:
                time.sleep(0.005)
        np.savez(timing, t_pub=t_pub[:done], t_cmd=t_cmd[:done], late_command=svc.extra.get("late_command", 0),
                 late_driver=svc.extra.get("late_driver", 0), wall_s=wall, steps=done)
    if done == n:
        p_session.put(session_pb2.SessionControl(command=session_pb2.SessionControl.STOP_TRIAL,
                                                 participant=prof.participant, condition=prof.condition,
                                                 trial=prof.trial, operator_note=f"steps={done}"),
                      sim_time=done * dt)
    svc.stop.wait()
    return 0


def _run_realtime(svc: Service, plant: _Plant, inbox: _Inbox, n: int, dt: float) -> int:
    """Wall clock at ``1/dt`` Hz: publish step ``k``, sleep until ~``SPIN_S`` before the end of the
    period (the callbacks store the inputs meanwhile), spin to it, then take what arrived."""
    stop = svc.stop
    monotonic, sleep = time.monotonic, time.sleep
    late_driver = late_command = 0
    done = 0
    t0 = monotonic()
    for k in range(n):
        if stop.is_set():
            break
        plant.publish_step(k)
        deadline = t0 + (k + 1) * dt
        left = deadline - monotonic() - SPIN_S
        if left > 0:
            sleep(left)
        while monotonic() < deadline:
            sleep(0)   # releases the GIL: a command arriving now is taken (and timed) at once
        gd = inbox.driver.get(k)
        if gd is None:
            gd = inbox.last_driver[1]
            late_driver += 1
        cmd = inbox.command.get(k)
        if cmd is None:
            cmd = inbox.last_command[1]
            late_command += 1
        if k & 63 == 0:
            inbox.forget_before(k)
        plant.finish(k, gd, cmd)
        done = k + 1
    svc.extra["late_driver"] = late_driver
    svc.extra["late_command"] = late_command
    return done


def main(argv: list[str] | None = None) -> int:
    def extra(p) -> None:
        p.add_argument("--timing", default=None, help="write per-step state->command timings (.npz) at the end")

    svc = start("vehicle", argv, "Vehicle-road model service, the clock in simulation.", extra)
    guarded_main(svc, run)
    return 0  # not reached


if __name__ == "__main__":
    main()
