"""Real-time-like MCAP recordings for the identification tests, written with the project's own
recorder writer from in-process simulations of the virtual driver (not a test module)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

T0_NS = 1_800_000_000_000_000_000
STATE_FIELDS = ("slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle", "steering_rate")


@dataclass
class Artefacts:
    """What goes wrong in a real-time session (times in seconds of the simulation)."""

    start_trial: float | None = 5.0
    stop_trial: float | None = 100.0
    dropped: list[tuple[float, float]] = field(default_factory=list)   # (from, to): no message
    restart_at: float | None = None       # the publisher's sim_time restarts at 0 here
    restart_outage: float = 0.3           # nothing is received for this long at the restart
    estop: tuple[float, float] | None = None   # EMERGENCY_STOP .. RESUMED; driver torque garbage inside
    after_stop_garbage: bool = True       # after STOP_TRIAL the curvature reads 0 (track reset)
    jitter_s: float = 0.002               # receive latency, uniform in [0, jitter]
    seed: int = 0


def simulate_driver(track, dt: float, duration: float, remnant: float = 0.2, seed: int = 1):
    """The virtual driver alone (exact delay, co-simulation as the services run it)."""
    from services.simulation import Scenario, simulate

    sc = Scenario(track=track, speed=18.0, dt=dt, duration=duration, delay="exact", scheme="cosim",
                  remnant_rms=remnant, seed=seed)
    return simulate(sc).signals


def write_recording(path, sig: dict, art: Artefacts, rig: str = "rt"):
    """Write ``sig`` (simulation signals) as the recorder would receive them in real time."""
    from schemas import driver_pb2, safety_pb2, session_pb2, vehicle_pb2
    from services.bus import keys
    from services.recorder.writer import RecordingWriter

    rng = np.random.default_rng(art.seed)
    t = sig["t"]
    n = t.size
    keep = np.ones(n, bool)
    for a, b in art.dropped:
        keep &= ~((t >= a) & (t < b))
    sim = t.copy()
    if art.restart_at is not None:
        keep &= ~((t >= art.restart_at) & (t < art.restart_at + art.restart_outage))
        after = t >= art.restart_at + art.restart_outage
        sim[after] = t[after] - (art.restart_at + art.restart_outage)
    torque = sig["driver_torque"].copy()
    curv = sig["curvature"].copy()
    if art.estop is not None:
        inside = (t >= art.estop[0]) & (t < art.estop[1])
        torque[inside] = 0.0          # the wheel is held: not the driver's response to the road
    if art.after_stop_garbage and art.stop_trial is not None:
        curv[t > art.stop_trial] = 0.0
    kv, kr, kd = keys.vehicle_state(rig), keys.road_preview(rig), keys.driver_input(rig)
    w = RecordingWriter(path, compression="lz4")
    lat = rng.uniform(0.0, art.jitter_s, (n, 3))
    events = []
    if art.start_trial is not None:
        events.append((art.start_trial, "start"))
    if art.stop_trial is not None:
        events.append((art.stop_trial, "stop"))
    if art.estop is not None:
        events += [(art.estop[0], "estop"), (art.estop[1], "resume")]
    events.sort()
    ev = 0
    seq = 0
    vs, rp, di = vehicle_pb2.VehicleState(), vehicle_pb2.RoadPreview(), driver_pb2.DriverInput()
    for m, s in ((vs, "vehicle"), (rp, "vehicle"), (di, "driver")):
        m.header.sender = s
    for k in range(n):
        while ev < len(events) and events[ev][0] <= t[k]:
            te, what = events[ev]
            ns = T0_NS + int(te * 1e9)
            if what in ("start", "stop"):
                c = session_pb2.SessionControl(
                    command=session_pb2.SessionControl.START_TRIAL if what == "start"
                    else session_pb2.SessionControl.STOP_TRIAL, participant="P01", condition="manual", trial=1)
                c.header.sender = "session"
                w.write(keys.session_control(rig), c.SerializeToString(), ns)
            else:
                e = safety_pb2.SafetyEvent(kind=safety_pb2.SafetyEvent.EMERGENCY_STOP if what == "estop"
                                           else safety_pb2.SafetyEvent.RESUMED, reason=what, source="command")
                e.header.sender = "udp-adapter"
                w.write(keys.safety_event(rig), e.SerializeToString(), ns)
            ev += 1
        if not keep[k]:
            continue
        seq += 1
        base = T0_NS + int(round(t[k] * 1e9))
        for f in STATE_FIELDS:
            setattr(vs, f, float(sig[f][k]))
        vs.header.sim_time = float(sim[k])
        vs.header.seq = seq
        w.write(kv, vs.SerializeToString(), base + int(lat[k, 0] * 1e9))
        rp.curvature = float(curv[k])
        rp.header.sim_time = float(sim[k])
        rp.header.seq = seq
        w.write(kr, rp.SerializeToString(), base + int(lat[k, 1] * 1e9))
        di.torque = float(torque[k])
        di.header.sim_time = float(sim[k])
        di.header.seq = seq
        w.write(kd, di.SerializeToString(), base + int(lat[k, 2] * 1e9))
    w.close()
    return path
