"""Metrics service: live indicators per window and the per-trial summary.

``python -m services.metrics.node --router EP [--rig R] [--profile run.toml]``

Listens to ``vehicle/state`` (y_CG), ``driver/input`` (Gamma_d) and ``assist/applied`` (Gamma_a),
joins them by step (:class:`services.metrics.live.LiveIndicators`) and publishes
``metrics/live`` for every complete window of ``run.metrics_window`` seconds. On
``session/control`` STOP_TRIAL (the vehicle sends it at the end of a run; its note carries
``steps=N``) it waits briefly for the last samples and publishes ``metrics/trial``; START_TRIAL
starts a new trial. On SIGTERM an unpublished trial is summarised before leaving.
"""

from __future__ import annotations

import queue
import threading
import time

from schemas import assist_pb2, driver_pb2, metrics_pb2, session_pb2, vehicle_pb2

from ..bus import keys
from ..runtime.service import Service, guarded_main, start
from .live import LiveIndicators, fill


def run(svc: Service) -> int:
    prof = svc.profile
    rig, dt = svc.rig, prof.dt
    p_live = svc.pub(keys.metrics_live(rig), metrics_pb2.MetricsLive)
    p_trial = svc.pub(keys.metrics_trial(rig), metrics_pb2.TrialSummary)
    lock = threading.Lock()
    state = {"live": LiveIndicators(dt, prof.metrics_window), "published": False,
             "participant": prof.participant, "condition": prof.condition, "trial": prof.trial}
    work: queue.Queue = queue.Queue()

    def add(step: int, name: str, value: float) -> None:
        with lock:
            windows = state["live"].add(step, name, value)
        for w in windows:
            m = metrics_pb2.MetricsLive(window_start=w["start"], window_end=w["end"], samples=w["samples"])
            fill(m.indicators, w["indicators"])
            p_live.put(m, sim_time=w["end"])
            svc.count("windows")

    def publish_trial() -> None:
        with lock:
            summ = state["live"].summary()
            if summ is None or state["published"]:
                return
            state["published"] = True
            state["live"].drop_summary()   # the rest until the next START_TRIAL is no trial
        m = metrics_pb2.TrialSummary(start_time=summ["start"], end_time=summ["end"], samples=summ["samples"],
                                     participant=state["participant"], condition=state["condition"],
                                     trial=int(state["trial"]))
        fill(m.indicators, summ["indicators"])
        p_trial.put(m, sim_time=summ["end"])
        svc.count("trials")
        svc.log.info("trial %s summary over %d samples: %s", state["trial"], summ["samples"], summ["indicators"])

    def on_session(msg, key, recv_ns) -> None:  # noqa: ARG001
        work.put(msg)

    svc.sub(keys.vehicle_state(rig), vehicle_pb2.VehicleState,
            lambda m, *_: add(int(m.step), "lateral_offset_cg", m.lateral_offset_cg))
    svc.sub(keys.driver_input(rig), driver_pb2.DriverInput,
            lambda m, *_: add(int(round(m.header.sim_time / dt)), "driver_torque", m.torque))
    svc.sub(keys.assist_applied(rig), assist_pb2.AssistApplied,
            lambda m, *_: add(int(m.step), "assist_torque", m.torque))
    svc.sub(keys.session_control(rig), session_pb2.SessionControl, on_session)
    svc.ready(f"window={prof.metrics_window}s")

    while not svc.stop.is_set():
        try:
            msg = work.get(timeout=0.2)
        except queue.Empty:
            continue
        C = session_pb2.SessionControl
        if msg.command == C.START_TRIAL:
            if state.get("started"):   # what came before the first START_TRIAL is no trial
                publish_trial()
            with lock:
                state.update(live=LiveIndicators(dt, prof.metrics_window), published=False, started=True,
                             participant=msg.participant, condition=msg.condition, trial=msg.trial)
        elif msg.command in (C.STOP_TRIAL, C.SHUTDOWN):
            want = None
            note = dict(p.split("=", 1) for p in msg.operator_note.split() if "=" in p)
            if note.get("steps", "").isdigit():
                want = int(note["steps"])
            deadline = time.monotonic() + 2.0
            while want is not None and time.monotonic() < deadline:
                with lock:
                    if state["live"].joined >= want:
                        break
                time.sleep(0.005)   # bounded wait for the last in-flight samples
            publish_trial()
    publish_trial()
    return 0


def main(argv: list[str] | None = None) -> int:
    svc = start("metrics", argv, "Metrics service: live indicators per window and per trial.")
    guarded_main(svc, run)
    return 0


if __name__ == "__main__":
    main()
