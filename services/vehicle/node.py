"""Vehicle service: integrates the vehicle-road model and owns the clock in simulation.

``python -m services.vehicle.node --router EP [--rig R] [--profile run.toml]``

Each step ``k`` it publishes ``road/preview`` and ``vehicle/state`` (step ``k``), takes the
driver torque and the assistance command of that step, applies the torque cap and slew
limit (:class:`services.simulation.discrete.Limits`, as the in-process co-simulation does),
publishes ``assist/applied`` and steps :class:`VehicleStepper` with column torque
``Gamma_d + a`` (zero-order held) and curvature/wind first-order held.

* lockstep: waits for both inputs of step ``k`` (re-publishing the step every
  ``run.resend_s`` while they are missing, so a restarted service resynchronises);
* realtime: a wall clock at ``1/dt`` Hz; it sleeps until ~0.2 ms before the deadline, then
  spins; a late input is replaced by the last value received (counted as ``late_*``).

When the run is over it publishes ``session/control`` STOP_TRIAL and idles until SIGTERM.
Undecodable or non-finite inputs are counted by the subscribers and ignored; a
non-finite command never reaches the wheel (the applied torque is always within the cap).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from schemas import assist_pb2, driver_pb2, session_pb2, vehicle_pb2

from ..bus import keys
from ..runtime.service import Service, guarded_main, start
from ..simulation.discrete import Limits
from .stepper import VehicleStepper

SPIN_S = 2e-4


class _Inbox:
    """Latest inputs by step, shared between zenoh callbacks and the loop."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.cond = threading.Condition()
        self.driver: dict[int, float] = {}
        self.command: dict[int, float] = {}
        self.last_driver = (-1, 0.0)
        self.last_command = (-1, 0.0)
        self.t_cmd = None

    def on_driver(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        k = int(round(msg.header.sim_time / self.dt))
        with self.cond:
            self.driver[k] = float(msg.torque)
            if k >= self.last_driver[0]:
                self.last_driver = (k, float(msg.torque))
            self.cond.notify_all()

    def on_command(self, msg, key, recv_ns) -> None:  # noqa: ARG002
        k = int(msg.step)
        if self.t_cmd is not None and 0 <= k < self.t_cmd.size and not self.t_cmd[k]:
            self.t_cmd[k] = time.perf_counter_ns()
        with self.cond:
            self.command[k] = float(msg.torque)
            if k >= self.last_command[0]:
                self.last_command = (k, float(msg.torque))
            self.cond.notify_all()

    def have(self, k: int) -> bool:
        return k in self.driver and k in self.command

    def forget_before(self, k: int) -> None:
        for d in (self.driver, self.command):
            for old in [s for s in d if s < k]:
                del d[old]


def run(svc: Service) -> int:
    from ..bus.liveliness import wait_for_services, wait_matching

    prof = svc.profile
    track = prof.track_obj()
    vp = prof.vehicle_params()
    dp = prof.driver_params()
    v, dt = prof.speed, prof.dt
    n = prof.steps(track)
    stepper = VehicleStepper(vp, v, dt)
    limits = Limits(prof.torque_cap, prof.torque_slew)
    wind = prof.wind
    far = v * dp.preview_time
    distances = ([far] if dp.preview_time else []) + [d for d in prof.preview_distances if d != far]
    rig = svc.rig

    inbox = _Inbox(dt)
    timing = svc.args.timing
    if timing:   # per-step round-trip record: state published -> command received (perf ns)
        inbox.t_cmd = np.zeros(n, dtype=np.int64)
    t_pub = np.zeros(n, dtype=np.int64) if timing else None
    svc.sub(keys.driver_input(rig), driver_pb2.DriverInput, inbox.on_driver)
    svc.sub(keys.assist_command(rig), assist_pb2.AssistCommand, inbox.on_command)
    p_prev = svc.pub(keys.road_preview(rig), vehicle_pb2.RoadPreview)
    p_state = svc.pub(keys.vehicle_state(rig), vehicle_pb2.VehicleState)
    p_applied = svc.pub(keys.assist_applied(rig), assist_pb2.AssistApplied)
    p_session = svc.pub(keys.session_control(rig), session_pb2.SessionControl)
    svc.ready(f"mode={prof.mode} steps={n} dt={dt}")

    waits = [w for w in prof.wait_for if w != svc.name]
    svc.log.info("waiting for %s", waits)
    while not svc.stop.is_set():
        try:
            wait_for_services(svc.session, rig, waits, timeout=1.0)
            wait_matching(p_state, timeout=1.0)
            break
        except TimeoutError:
            continue
    if svc.stop.is_set():
        return 0

    def curvature(s: float) -> float:
        return float(track.curvature_at(s))

    pv = vehicle_pb2.RoadPreview(preview_distances=distances)
    st = vehicle_pb2.VehicleState(speed=v)
    ap = assist_pb2.AssistApplied()

    def publish_step(k: int, t: float, s: float, rho: float) -> None:
        pv.curvature, pv.s = rho, s
        del pv.curvatures_ahead[:]
        pv.curvatures_ahead.extend(float(c) for c in track.curvature_at(s + np.asarray(distances)))
        p_prev.put(pv, sim_time=t)
        out = stepper.outputs(wind)
        x = stepper.x
        st.slip_angle, st.yaw_rate, st.heading_error, st.lateral_offset = x[0], x[1], x[2], x[3]
        st.steering_angle, st.steering_rate = x[4], x[5]
        st.lateral_offset_cg = out["lateral_offset_cg"]
        st.lateral_acceleration = out["lateral_acceleration"]
        st.aligning_torque = out["aligning_torque"]
        st.s, st.step = s, k
        if t_pub is not None and not t_pub[k]:
            t_pub[k] = time.perf_counter_ns()
        p_state.put(st, sim_time=t)

    def publish_applied(k: int, t: float, a: float, cmd: float, mag: bool, rate: bool) -> None:
        ap.torque, ap.requested_torque, ap.magnitude_limited, ap.rate_limited, ap.step = a, cmd, mag, rate, k
        p_applied.put(ap, sim_time=t)

    realtime = prof.mode == "realtime"
    a_prev = 0.0
    gd, cmd = 0.0, 0.0
    last_applied = None
    t_start = time.perf_counter()
    t0 = time.monotonic()
    rho = curvature(0.0)
    svc.log.info("running %d steps (%s)", n, prof.mode)
    done = 0
    for k in range(n):
        if svc.stop.is_set():
            break
        t = k * dt
        s = v * t
        t_next = (k + 1) * dt
        rho_next = curvature(v * t_next)
        publish_step(k, t, s, rho)
        with inbox.cond:
            if realtime:
                deadline = t0 + t_next
                while not inbox.have(k):
                    left = deadline - time.monotonic() - SPIN_S
                    if left <= 0:
                        break
                    inbox.cond.wait(left)
            else:
                while not inbox.have(k) and not svc.stop.is_set():
                    if not inbox.cond.wait(prof.resend_s) and not inbox.have(k):
                        svc.count("resends")
                        inbox.cond.release()
                        try:
                            if last_applied is not None:
                                publish_applied(*last_applied)
                            publish_step(k, t, s, rho)
                        finally:
                            inbox.cond.acquire()
            if k in inbox.driver:
                gd = inbox.driver[k]
            else:
                gd = inbox.last_driver[1]
                svc.count("late_driver")
            if k in inbox.command:
                cmd = inbox.command[k]
            else:
                cmd = inbox.last_command[1]
                svc.count("late_command")
            inbox.forget_before(k)
        if realtime:
            deadline = t0 + t_next
            while time.monotonic() < deadline:
                pass
        if not math.isfinite(cmd):  # the subscriber drops NaN; keep the wheel safe regardless
            cmd = a_prev
        if not math.isfinite(gd):
            gd = 0.0
        a = limits.apply(cmd, a_prev, dt)
        step_lim = limits.slew * dt
        slewed = min(max(cmd, a_prev - step_lim), a_prev + step_lim)
        rate_lim, mag_lim = slewed != cmd, a != slewed
        last_applied = (k, t, a, cmd, mag_lim, rate_lim)
        publish_applied(*last_applied)
        stepper.step(gd + a, wind, rho, wind, rho_next)
        a_prev = a
        rho = rho_next
        done = k + 1
    wall = time.perf_counter() - t_start
    svc.extra["steps"] = done
    svc.log.info("run finished: %d steps in %.3f s (%.0f steps/s)", done, wall, done / wall if wall > 0 else 0.0)
    print(f"ecopilot-vehicle done steps={done} wall_s={wall:.6f}", flush=True)
    if timing:
        np.savez(timing, t_pub=t_pub[:done], t_cmd=inbox.t_cmd[:done], late_command=svc.extra.get("late_command", 0),
                 late_driver=svc.extra.get("late_driver", 0), wall_s=wall, steps=done)
    if done == n:
        p_session.put(session_pb2.SessionControl(command=session_pb2.SessionControl.STOP_TRIAL,
                                                 participant=prof.participant, condition=prof.condition,
                                                 trial=prof.trial, operator_note=f"steps={done}"),
                      sim_time=done * dt)
    svc.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    def extra(p) -> None:
        p.add_argument("--timing", default=None, help="write per-step state->command timings (.npz) at the end")

    svc = start("vehicle", argv, "Vehicle-road model service, the clock in simulation.", extra)
    guarded_main(svc, run)
    return 0  # not reached


if __name__ == "__main__":
    main()
