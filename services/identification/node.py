"""Identification service: the queryable ``ident/run`` and the publisher of ``ident/model``.

``python -m services.identification.node --router EP [--rig R] [--profile run.toml] [--models DIR]``

A query on ``ecopilot/<rig>/ident/run`` carries an ``IdentRequest`` (payload): a recording
path, or ``last_seconds`` of the live buffer (this node keeps the last ``--buffer-s`` seconds of
``road/preview``, ``vehicle/state`` and ``driver/input`` joined by step). It identifies the
curvature-to-``[Gamma_d, beta, r, psi_L, y_L, delta_d, delta_d_dot]`` feedforward model with the
identification room's :func:`services.identification.oe.identify`, saves it as a model file in
``--models`` (a record for the lab), replies an ``IdentReply`` and, if ``publish`` is set,
publishes the model itself on ``ident/model`` as a typed ``IdentifiedModel``
(:func:`services.identification.modelfile.to_message`: sections, numerators, FIT, pole sd,
provenance with the data's source, SHA-256, time range and the software version), which the
assistance service swaps in. Queries run one at a time on a worker thread (a fit takes seconds);
a bad request is answered with ``ok = false`` and the error, never a crash.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from schemas import driver_pb2, ident_pb2, vehicle_pb2

from ..bus import keys
from ..errors import InputError
from ..runtime.service import Service, guarded_main, start
from .dataset import OUTPUT_NAMES, sha256_file

STATE_FIELDS = OUTPUT_NAMES[1:]


class LiveBuffer:
    """The last ``capacity`` steps of curvature, states and driver torque, joined by step."""

    def __init__(self, dt: float, seconds: float) -> None:
        self.dt = dt
        self.capacity = max(int(round(seconds / dt)), 10)
        self.rows: OrderedDict[int, dict] = OrderedDict()
        self.lock = threading.Lock()

    def add(self, step: int, **values: float) -> None:
        with self.lock:
            row = self.rows.get(step)
            if row is None:
                row = self.rows[step] = {}
                while len(self.rows) > self.capacity:
                    self.rows.popitem(last=False)
            row.update(values)

    def arrays(self, seconds: float) -> tuple[np.ndarray, dict[str, np.ndarray], tuple[float, float]]:
        """Curvature (N,), outputs and the time range [s] of the last ``seconds`` of complete,
        consecutive steps."""
        need = {"curvature", *OUTPUT_NAMES}
        with self.lock:
            steps = [k for k, r in self.rows.items() if need <= set(r)]
            if not steps:
                raise InputError("last_seconds: the live buffer holds no complete step yet")
            n = max(int(round(seconds / self.dt)), 1)
            steps = sorted(steps)[-n:]
            # keep the last consecutive run
            cut = 0
            for i in range(len(steps) - 1, 0, -1):
                if steps[i] - steps[i - 1] != 1:
                    cut = i
                    break
            steps = steps[cut:]
            rho = np.array([self.rows[k]["curvature"] for k in steps])
            outs = {o: np.array([self.rows[k][o] for k in steps]) for o in OUTPUT_NAMES}
        return rho, outs, (steps[0] * self.dt, steps[-1] * self.dt)


def recording_arrays(path: str) -> tuple[np.ndarray, dict[str, np.ndarray], float, tuple[float, float]]:
    """Curvature, outputs, dt and the time range [s] of the loop in a recording, joined by step."""
    from ..recorder.reader import topic_arrays

    p = Path(path)
    if not p.is_file():
        raise InputError(f"recording: {path!r} does not exist")
    st = topic_arrays(p, "vehicle/state", ["step", "header.sim_time", *STATE_FIELDS])
    pv = topic_arrays(p, "road/preview", ["header.sim_time", "curvature"])
    dr = topic_arrays(p, "driver/input", ["header.sim_time", "torque"])
    if "step" not in st or st["step"].size < 10:
        raise InputError(f"recording {path!r}: fewer than 10 vehicle/state messages")
    s_step = st["step"].astype(np.int64)
    dts = np.diff(st["header.sim_time"]) / np.maximum(np.diff(s_step), 1)
    dt = float(np.median(dts))
    if not dt > 0:
        raise InputError(f"recording {path!r}: cannot infer dt from sim_time")
    table: dict[int, dict] = {}
    for i, k in enumerate(s_step):
        table.setdefault(int(k), {}).update({f: float(st[f][i]) for f in STATE_FIELDS})
    for t, c in zip(pv.get("header.sim_time", []), pv.get("curvature", [])):
        table.setdefault(int(round(t / dt)), {})["curvature"] = float(c)
    for t, q in zip(dr.get("header.sim_time", []), dr.get("torque", [])):
        table.setdefault(int(round(t / dt)), {})["driver_torque"] = float(q)
    need = {"curvature", *OUTPUT_NAMES}
    steps = sorted(k for k, r in table.items() if need <= set(r))
    if len(steps) < 10:
        raise InputError(f"recording {path!r}: fewer than 10 steps with curvature, state and driver torque")
    rho = np.array([table[k]["curvature"] for k in steps])
    outs = {o: np.array([table[k][o] for k in steps]) for o in OUTPUT_NAMES}
    return rho, outs, dt, (steps[0] * dt, steps[-1] * dt)


def run(svc: Service) -> int:
    from .. import __version__
    from ..identification.modelfile import save_model, to_message
    from ..identification.oe import identify

    prof = svc.profile
    rig, dt = svc.rig, prof.dt
    models = Path(svc.args.models)
    buf = LiveBuffer(dt, svc.args.buffer_s)
    p_model = svc.pub(keys.ident_model(rig), ident_pb2.IdentifiedModel)
    version = {"n": 0}
    jobs: list = []
    cond = threading.Condition()

    svc.sub(keys.vehicle_state(rig), vehicle_pb2.VehicleState,
            lambda m, *_: buf.add(int(m.step), **{f: getattr(m, f) for f in STATE_FIELDS}))
    svc.sub(keys.road_preview(rig), vehicle_pb2.RoadPreview,
            lambda m, *_: buf.add(int(round(m.header.sim_time / dt)), curvature=m.curvature))
    svc.sub(keys.driver_input(rig), driver_pb2.DriverInput,
            lambda m, *_: buf.add(int(round(m.header.sim_time / dt)), driver_torque=m.torque))

    def handle(req: ident_pb2.IdentRequest) -> ident_pb2.IdentReply:
        try:
            if req.structure not in ("", "feedforward"):
                raise InputError(f"structure: {req.structure!r} is not supported (only 'feedforward')")
            if req.recording:
                rho, outs, ddt, span = recording_arrays(req.recording)
                prov = {"source": req.recording, "sha256": sha256_file(req.recording)}
            else:
                if not (req.last_seconds > 0):
                    raise InputError(f"last_seconds: {req.last_seconds!r} must be > 0 when no recording is given")
                rho, outs, span = buf.arrays(req.last_seconds)
                ddt = dt
                prov = {"source": f"last {req.last_seconds:g} s"}
            source = prov["source"]
            prov.update(t_start=span[0], t_end=span[1], software_version=f"ecopilot {__version__}")
            model = identify(rho, outs, ddt, order=svc.args.order, provenance=prov)
            version["n"] += 1
            save_model(model, models / f"feedforward_{rig}_v{version['n']}.json")
            im = to_message(model, model_id=f"feedforward-{rig}", version=version["n"], source=source)
            if req.publish:
                p_model.put(im)
            svc.count("fits")
            return ident_pb2.IdentReply(ok=True, model=im)
        except InputError as exc:
            svc.count("bad_requests")
            return ident_pb2.IdentReply(ok=False, error=str(exc)[:500])
        except Exception as exc:  # never let a fit kill the service
            svc.count("failed_fits")
            svc.log.exception("identification failed")
            return ident_pb2.IdentReply(ok=False, error=f"identification failed: {exc}"[:500])

    def worker() -> None:
        from ..bus.typed import DecodeFailure, decode, encoding_of

        reply_key = keys.ident_run(rig)
        while True:
            with cond:
                while not jobs and not svc.stop.is_set():
                    cond.wait(0.5)
                if svc.stop.is_set():
                    return
                query = jobs.pop(0)
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                try:
                    req = decode(ident_pb2.IdentRequest, payload, strict=False)
                except DecodeFailure as exc:
                    svc.count("decode_errors")
                    rep = ident_pb2.IdentReply(ok=False, error=f"request: {exc}")
                else:
                    rep = handle(req)
                rep.header.seq = version["n"]
                rep.header.sender = svc.name
                query.reply(reply_key, rep.SerializeToString(), encoding=encoding_of(ident_pb2.IdentReply))
            except Exception:
                svc.log.exception("cannot answer a query")
            finally:
                try:
                    query.drop()
                except Exception:
                    pass

    def on_query(query) -> None:
        with cond:
            jobs.append(query)
            cond.notify()

    qable = svc.session.declare_queryable(keys.ident_run(rig), on_query)
    threading.Thread(target=worker, name="ident-worker", daemon=True).start()
    svc.ready(f"models={models}")
    svc.stop.wait()
    qable.undeclare()
    return 0


def _args(p) -> None:
    p.add_argument("--models", default="out/models", help="directory of identified model files")
    p.add_argument("--buffer-s", type=float, default=300.0, help="live buffer length [s]")
    p.add_argument("--order", type=int, default=2, help="denominator order (1..6)")


def main(argv: list[str] | None = None) -> int:
    svc = start("identification", argv, "Identification service (queryable ident/run).", _args)
    guarded_main(svc, run)
    return 0


if __name__ == "__main__":
    main()
