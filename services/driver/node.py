"""Driver service: the virtual participant (cybernetic driver model, exact delay, remnant).

``python -m services.driver.node --router EP [--rig R] [--profile run.toml]``

The driver holds its state at step ``k``. On ``vehicle/state`` of step ``k`` it publishes
``driver/input`` (torque ``C x_d[k] + remnant[k]``, steering angle and rate, ``sim_time = k dt``).
Once it also has ``road/preview`` and ``assist/applied`` of step ``k`` it steps
:class:`DriverStepper` with the inputs held over the step,
``[D_far rho_far[k], theta_near[k], delta_d[k], Gamma_s[k] - a[k]]`` (what the in-process
co-simulation does). Duplicated messages (a vehicle re-publishing a step) are answered with
the same torque; a driver (re)started mid-run joins at the first state it sees; a step whose
preview or applied torque never came is stepped with the last values (zero-order hold).
"""

from __future__ import annotations

import threading

from schemas import assist_pb2, driver_pb2, vehicle_pb2

from ..bus import keys
from ..runtime.service import Service, guarded_main, start
from ..vehicle.params import vehicle_of
from .params import driver_of
from .stepper import DriverStepper, FastDriver, RemnantGenerator

KEEP = 8  # steps of messages kept for late arrivals


class VirtualDriver:
    """The driver's step logic, independent of the bus (``publish(k, torque, angle, rate)``)."""

    def __init__(self, prof, publish) -> None:
        self.dp = driver_of(prof)
        self.vp = vehicle_of(prof)
        self.v, self.dt = prof.speed, prof.dt
        self.stepper = DriverStepper(self.dp, self.v, self.dt, delay=prof.delay)
        self.fast = FastDriver(self.stepper)      # the stepper's update in Python floats
        self.x = tuple(float(c) for c in self.stepper.x)
        self.torque = self.fast.torque(self.x)
        self.D_far = float(self.dp.D_far)
        self.inv_l_s = 1.0 / self.vp.l_s
        self.l_s = float(self.vp.l_s)
        self._far_i = 0
        self.gen = RemnantGenerator(self.dt, prof.remnant_rms, prof.remnant_cutoff_hz, prof.seed) \
            if prof.remnant_rms > 0 else None
        self.gen_at = 0            # step of the generator's next value
        self.far = self.v * self.dp.preview_time
        self.publish = publish
        self.hold_late = prof.mode == "realtime"   # lockstep waits for every input of a step
        self.lock = threading.Lock()
        self.cur: int | None = None
        self.states: dict[int, tuple] = {}
        self.rho_far: dict[int, float] = {}
        self.applied: dict[int, float] = {}
        self.sent: dict[int, float] = {}
        self.last = (0.0, 0.0, 0.0, 0.0)  # last (theta_near, delta, delta_dot, gamma_s)
        self.last_rho_far = 0.0
        self.last_applied = 0.0
        self.held = 0
        self.rem = 0.0

    def _remnant(self, k: int) -> float:
        if self.gen is None:
            return 0.0
        while self.gen_at <= k:        # fast-forward a driver that joined late
            self.rem = self.gen.next()
            self.gen_at += 1
        return self.rem

    def on_state(self, msg) -> None:
        k = msg.step
        theta_near = msg.heading_error + msg.lateral_offset / self.l_s
        with self.lock:
            self.states[k] = (theta_near, msg.steering_angle, msg.steering_rate, msg.aligning_torque)
            if self.cur is None:
                self.cur = k   # join here (remnant fast-forwarded to step k)
            elif k < self.cur or (k == self.cur and k in self.sent):
                if k in self.sent:   # a re-published step: answer it again
                    self.publish(k, self.sent[k], msg.steering_angle, msg.steering_rate)
                return
            self._advance(k)

    def on_preview(self, msg) -> None:
        k = int(round(msg.header.sim_time / self.dt))
        rho = msg.curvature
        if self.dp.preview_time:
            rho = None
            dists, ahead = msg.preview_distances, msg.curvatures_ahead
            i = self._far_i
            if i < len(dists) and i < len(ahead) and dists[i] == self.far:
                rho = ahead[i]       # where the far point was last time (the vehicle's layout is fixed)
            else:
                for i, (d, c) in enumerate(zip(dists, ahead)):
                    if d == self.far:
                        rho, self._far_i = c, i
                        break
            if rho is None:  # far point not published: interpolate what is there
                import numpy as np

                ds = [0.0, *msg.preview_distances]
                cs = [msg.curvature, *msg.curvatures_ahead]
                rho = float(np.interp(self.far, ds, cs))
        with self.lock:
            self.rho_far[k] = rho
            self._advance(None)

    def on_applied(self, msg) -> None:
        with self.lock:
            self.applied[msg.step] = msg.torque
            self._advance(None)

    def _advance(self, newest: int | None) -> None:
        """Publish and step as far as the messages allow (lock held)."""
        if self.cur is None:
            return
        while True:
            k = self.cur
            if k in self.states and k not in self.sent:
                tq = self.torque + self._remnant(k)
                self.sent[k] = tq
                _, delta, ddot, _ = self.states[k]
                self.publish(k, tq, delta, ddot)
            have = k in self.states and k in self.rho_far and k in self.applied
            behind = self.hold_late and newest is not None and newest > k and k in self.sent
            if not (have or behind):
                return
            if not have:
                self.held += 1
            state = self.states.get(k, self.last)
            rho_far = self.rho_far.get(k, self.last_rho_far)
            a = self.applied.get(k, self.last_applied)
            theta_near, delta, _, gamma_s = state
            self.x = x = self.fast.step(self.x, self.D_far * rho_far, theta_near, delta, gamma_s - a)
            self.torque = self.fast.torque(x)
            self.last, self.last_rho_far, self.last_applied = state, rho_far, a
            self.cur = k + 1
            old = k - KEEP - 1
            if k & 255:          # the one step leaving the window
                for d in (self.states, self.rho_far, self.applied, self.sent):
                    d.pop(old, None)
            else:                # and now and then everything older (stragglers)
                for d in (self.states, self.rho_far, self.applied, self.sent):
                    for s in [s for s in d if s <= old]:
                        del d[s]


def run(svc: Service) -> int:
    prof = svc.profile
    rig = svc.rig
    p_in = svc.pub(keys.driver_input(rig), driver_pb2.DriverInput)
    msg = driver_pb2.DriverInput()
    dt = prof.dt

    def publish(k: int, torque: float, angle: float, rate: float) -> None:
        msg.torque, msg.angle, msg.rate = torque, angle, rate
        p_in.put(msg, sim_time=k * dt)

    drv = VirtualDriver(prof, publish)
    svc.sub(keys.road_preview(rig), vehicle_pb2.RoadPreview, lambda m, *_: drv.on_preview(m))
    svc.sub(keys.assist_applied(rig), assist_pb2.AssistApplied, lambda m, *_: drv.on_applied(m))
    svc.sub(keys.vehicle_state(rig), vehicle_pb2.VehicleState, lambda m, *_: drv.on_state(m))
    svc.ready(f"delay={prof.delay} remnant_rms={prof.remnant_rms}")
    svc.stop.wait()
    svc.extra["held_steps"] = drv.held
    svc.extra["step"] = drv.cur or 0
    return 0


def main(argv: list[str] | None = None) -> int:
    svc = start("driver", argv, "Virtual driver service (cybernetic driver model, exact delay).")
    guarded_main(svc, run)
    return 0


if __name__ == "__main__":
    main()
