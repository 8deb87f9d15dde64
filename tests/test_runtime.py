"""Runtime: profile, live indicators, and the service processes over a real zenoh router.

Process tests start the real nodes through the infra launcher (embedded router on a free port
``tcp/127.0.0.1:0``), wait on liveliness tokens and on messages (never fixed sleeps), and
always stop what they start.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.errors import InputError
from services.metrics.indicators import lateral_error, sharing_indicators
from services.metrics.live import LiveIndicators
from services.runtime.harness import RunHarness as Run
from services.runtime.profile import RunProfile, load_profile
from services.assistance.laws import law_of, scenario_of
from services.driver.params import driver_of


# ---------------------------------------------------------------- pure parts
def test_profile_roundtrip(tmp_path):
    p = RunProfile(duration=3.0, law="none", driver_overrides={"K_a": 3.0}, wait_for=("driver",), seed=4)
    f = tmp_path / "run.toml"
    f.write_text(p.to_toml())
    q = load_profile(f)
    assert q == p
    assert q.steps() == 300
    assert driver_of(q).K_a == 3.0



def test_vehicle_far_point_is_the_drivers():
    """The vehicle node reads the driver's far-point time from the profile (it does not import the
    driver room); it must be the one the driver node builds, by default and overridden."""
    from services.vehicle.node import far_point_time

    for over in ({}, {"preview_time": 0.3}, {"K_a": 3.0}):
        run = RunProfile(driver_overrides=over)
        assert far_point_time(run) == driver_of(run).preview_time
    with pytest.raises(InputError, match="preview_time"):
        far_point_time(RunProfile(driver_overrides={"preview_time": "soon"}))

@pytest.mark.parametrize("changes, field", [
    ({"speed": -1.0}, "speed"), ({"dt": 0.2}, "dt"), ({"mode": "fast"}, "mode"),
    ({"torque_cap": float("nan")}, "torque_cap"), ({"rig": "a/b"}, "rig"), ({"bogus": 1}, "bogus"),
    ({"assist_source": "map"}, "assist_source"),
])
def test_profile_rejects_bad_values(tmp_path, changes, field):
    body = RunProfile().to_mapping() | changes
    with pytest.raises(InputError, match=field):
        from services.runtime.profile import from_mapping

        from_mapping(body)


def test_all_finite_agrees_with_non_finite_fields():
    from schemas import vehicle_pb2

    from services.bus.typed import all_finite, non_finite_fields

    big = 1e308   # finite values whose sum overflows: the fast path must not call them non-finite
    cases = [vehicle_pb2.RoadPreview(curvature=0.01, curvatures_ahead=[0.0, 0.02]),
             vehicle_pb2.RoadPreview(curvature=big, curvatures_ahead=[big, big]),
             vehicle_pb2.RoadPreview(curvature=float("nan")),
             vehicle_pb2.RoadPreview(curvatures_ahead=[0.0, float("-inf")]),
             vehicle_pb2.VehicleState(slip_angle=big, yaw_rate=big),
             vehicle_pb2.VehicleState(speed=float("inf"))]
    s = vehicle_pb2.VehicleState(speed=18.0)
    s.header.sim_time = float("nan")
    cases.append(s)
    for m in cases:
        assert all_finite(m) == (not non_finite_fields(m)), m


def test_sched_options_parse_and_apply_reports():
    from services.runtime import sched

    assert sched.parse_cpus("0,1") == [0, 1] and sched.parse_cpus("0-1") == [0, 1] and sched.parse_cpus("") is None
    with pytest.raises(InputError, match="cpus"):
        sched.parse_cpus("a")
    with pytest.raises(InputError, match="rt-priority"):
        sched.apply(rt_priority=200)
    assert sched.apply() == "default"


def test_live_indicators_windows_match_batch():
    rng = np.random.default_rng(1)
    n, dt = 250, 0.01
    y, gd, ga = rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n)
    live = LiveIndicators(dt, 1.0)
    windows = []
    order = np.arange(3 * n)  # reordered within blocks of 60 samples (20 steps, 0.2 s)
    for b in range(0, 3 * n, 60):
        order[b:b + 60] = rng.permutation(order[b:b + 60])
    names = ("lateral_offset_cg", "driver_torque", "assist_torque")
    for i in order:
        k, j = divmod(int(i), 3)
        windows += live.add(k, names[j], (y, gd, ga)[j][k])
    assert len(windows) == 2  # two complete 100-step windows, the third is partial
    w = windows[1]
    ref = sharing_indicators(ga[100:200], gd[100:200])
    assert w["samples"] == 100 and w["start"] == pytest.approx(1.0)
    assert w["indicators"]["p_c"] == pytest.approx(ref["P_c"], abs=1e-12)
    assert w["indicators"]["t_co"] == pytest.approx(ref["T_co"])
    assert w["indicators"]["lateral_error_max"] == pytest.approx(lateral_error(y[100:200])["lateral_error_max_m"])
    s = live.summary()
    assert s["samples"] == n and s["indicators"]["p_m"] == pytest.approx(float(ga @ ga / (gd @ gd)))
    assert live.add(3, "driver_torque", float("nan")) == [] and live.rejected == 1


# ---------------------------------------------------------------- assistance, live source (pure parts)
def test_preview_curvature_interpolates_and_clamps():
    from services.assistance.service_core import preview_curvature

    # points (0, 1), (10, 2), (20, 4); unsorted and a non-finite pair are tolerated
    d, c = [20.0, float("nan"), 10.0], [4.0, 9.0, 2.0]
    assert preview_curvature(1.0, d, c, 0.0) == (1.0, False)
    assert preview_curvature(1.0, d, c, 5.0) == (pytest.approx(1.5), False)
    assert preview_curvature(1.0, d, c, 15.0) == (pytest.approx(3.0), False)
    assert preview_curvature(1.0, d, c, 20.0) == (pytest.approx(4.0), False)
    assert preview_curvature(1.0, d, c, 25.0) == (4.0, True)            # beyond: clamped, and said so
    assert preview_curvature(1.0, [], [], 3.0) == (1.0, True)            # nothing ahead published


def test_online_evaluator_reproduces_the_precomputed_law_on_exact_curvature():
    """Fed the simulated states and the exact previewed curvature, the online path gives the
    simulator's torque to rounding (one generator + K arithmetic), also with ref_preview != preview;
    fed the curvature interpolated in a 10/20 m preview it differs (what the live test bounds)."""
    from services.assistance.controller import SharedController
    from services.assistance.service_core import OnlineEvaluator, preview_curvature
    from services.simulation import simulate
    from services.lti import Limits
    from services.vehicle.model import STATES

    base = RunProfile(duration=8.0, law="shared_tuned", track="circuit")
    tuned = law_of(base)
    two = SharedController(tuned.K, tuned.generator, tuned.alpha_ant, preview=0.7, ref_preview=0.3,
                           cap=base.torque_cap, slew=base.torque_slew, name="two_previews")
    tr = base.track_obj()
    for law in (tuned, two):
        import dataclasses

        sig = simulate(dataclasses.replace(scenario_of(base), assist=law)).signals
        X = np.column_stack([sig[nm] for nm in STATES])
        lim = Limits(base.torque_cap, base.torque_slew)
        for how in ("exact", "interp"):
            import copy

            ev = OnlineEvaluator(copy.copy(law), base.dt, "t")
            prev, out = 0.0, []
            for k in range(X.shape[0]):
                s = base.speed * k * base.dt
                if how == "exact":
                    rp, rr = (float(tr.curvature_at(s + base.speed * T)) for T in (law.preview, law.ref_preview))
                else:
                    ahead = tr.curvature_at(s + np.array([10.0, 20.0]))
                    rp, rr = (preview_curvature(float(tr.curvature_at(s)), [10.0, 20.0], ahead,
                                                base.speed * T)[0] for T in (law.preview, law.ref_preview))
                c, _ = ev(X[k], rp, rr, prev)
                prev = lim.apply(c, prev, base.dt)
                out.append(prev)
            err = float(np.max(np.abs(np.array(out) - sig["assist_torque"])))
            peak = float(np.max(np.abs(sig["assist_torque"])))
            assert peak > 0.1, peak
            if how == "exact":
                assert err <= 1e-9, (law.name, err)
            else:
                assert 1e-4 < err < 0.2 * peak, (law.name, err, peak)


def test_online_swap_warm_starts_the_new_generator():
    """Swapping in the same law mid-run changes nothing (the new generator is warm-started on the
    curvature history, so its reference is the one it would have had); a cold one would jump."""
    import copy

    from services.assistance.service_core import OnlineEvaluator

    run = RunProfile(duration=8.0, law="shared_tuned", track="bend")
    law = law_of(run)
    tr = run.track_obj()
    n = run.steps()
    rng = np.random.default_rng(3)
    X = 1e-3 * rng.standard_normal((n, 6))
    rho = [float(tr.curvature_at(run.speed * (k * run.dt + law.preview))) for k in range(n)]

    def drive(swap_at, warm):
        ev = OnlineEvaluator(copy.copy(law), run.dt, "a")
        prev, out = 0.0, []
        for k in range(n):
            if k == swap_at:
                new = copy.copy(law)
                fed = ev.warm(new, ev.snapshot() if warm else [])
                ev.swap(new, fed if warm else 10 ** 9, "b", 1, steps=round(run.swap_time / run.dt))
            a, _ = ev(X[k], rho[k], rho[k], prev)
            prev = a
            out.append(a)
        return np.array(out)

    same = drive(None, True)
    assert np.max(np.abs(same)) > 0.1
    np.testing.assert_allclose(drive(500, True), same, atol=1e-12)
    assert np.max(np.abs(drive(500, False) - same)) > 1e-3


# ---------------------------------------------------------------- processes
@pytest.fixture
def shared_law():
    from services.laws import law_names

    return "shared" if "shared" in law_names() else "none"


def test_lockstep_processes_reproduce_cosim(tmp_path, shared_law):
    """router + vehicle + driver + assistance + recorder in lockstep == simulate(cosim, exact) to 1e-9."""
    from services.metrics.recording import loop_signals
    from services.simulation import simulate

    run = RunProfile(rig="lockeq", duration=12.0, law=shared_law, torque_cap=0.04, torque_slew=0.5,
                     remnant_rms=0.3, seed=7, delay="exact",
                     wait_for=("driver", "assistance", "recorder", "tester"))
    n = run.steps()
    r = Run(tmp_path, run, ["assistance", "driver", "vehicle"])
    try:
        assert r.col.wait_applied(n, 120), f"only {len(r.col.applied)} of {n} steps"
    finally:
        codes = r.close()
    assert all(c == 0 for c in codes.values()), sorted(codes.items())
    sim = simulate(scenario_of(run))
    rec = loop_signals(r.rec)
    assert rec["step"].size == n and rec["step"][-1] == n - 1
    for name in ("lateral_offset_cg", "driver_torque", "assist_torque"):
        err = float(np.max(np.abs(rec[name] - sim[name])))
        assert err <= 1e-9, (name, err)
    # the test exercises the limits and the assistance (otherwise it proves little)
    assert np.max(np.abs(sim["assist_torque"])) > 0.01 or shared_law == "none"
    assert np.any(sim["assist_limited"] > 0) or shared_law == "none"
    assert np.max(np.abs(sim["driver_remnant"])) > 0.05


def _garbage_payloads(rig):
    """(key, bytes) fault injections: garbage, wrong type, NaN fields, on every loop topic."""
    from schemas import assist_pb2, driver_pb2, session_pb2, vehicle_pb2
    from services.bus import keys
    from services.bus.typed import make_header_fields

    nan = float("nan")
    out = []
    topics = {
        keys.vehicle_state(rig): vehicle_pb2.VehicleState(lateral_offset_cg=nan, step=3, slip_angle=nan),
        keys.road_preview(rig): vehicle_pb2.RoadPreview(curvature=nan),
        keys.driver_input(rig): driver_pb2.DriverInput(torque=nan),
        keys.assist_command(rig): assist_pb2.AssistCommand(torque=nan, step=5),
        keys.assist_applied(rig): assist_pb2.AssistApplied(torque=float("inf"), step=5),
        keys.session_control(rig): session_pb2.SessionControl(command=99),
    }
    wrong = vehicle_pb2.VehicleState(slip_angle=1.0, steering_rate=2.0, step=9)
    make_header_fields(wrong, seq=1, sender="fault")
    for key, msg in topics.items():
        make_header_fields(msg, seq=1, sender="fault")
        out.append((key, b"\xff\x00garbage\x13\x37" * 3))
        out.append((key, msg.SerializeToString()))
        if "vehicle/state" not in key:
            out.append((key, wrong.SerializeToString()))
    # a huge but finite command: must be capped
    big = assist_pb2.AssistCommand(torque=1e6, step=10**9)
    make_header_fields(big, seq=2, sender="fault")
    out.append((keys.assist_command(rig), big.SerializeToString()))
    return out


def test_faults_garbage_nan_wrong_type_are_counted_and_torque_stays_bounded(tmp_path, shared_law):
    from schemas import health_pb2
    from services.bus import keys
    from services.bus.typed import TypedSubscriber

    run = RunProfile(rig="faults", duration=6.0, law=shared_law, torque_cap=0.5,
                     wait_for=("driver", "assistance", "metrics", "recorder", "tester"))
    n = run.steps()
    r = Run(tmp_path, run, ["metrics", "assistance", "driver", "vehicle"])
    health: dict[str, object] = {}
    cond = threading.Condition()

    def on_health(msg, key, recv_ns):  # noqa: ARG001
        with cond:
            health[msg.service] = msg
            cond.notify_all()

    try:
        hs = TypedSubscriber(r.session, f"ecopilot/{run.rig}/health/*", health_pb2.ServiceHealth, on_health)
        pubs = {}
        faults = _garbage_payloads(run.rig)
        for key, _ in faults:
            if key not in pubs:
                pubs[key] = r.session.declare_publisher(key)
        rounds = 0
        while len(r.col.applied) < n and rounds < 200:   # inject while the loop runs
            for key, payload in faults:
                pubs[key].put(payload)
            rounds += 1
            with r.col.cond:
                r.col.cond.wait(0.02)
        assert r.col.wait_applied(n, 120), f"only {len(r.col.applied)} of {n} steps with faults"
        services = ("vehicle", "driver", "assistance", "metrics")
        deadline = time.monotonic() + 10
        with cond:
            while time.monotonic() < deadline and not all(
                    s in health and health[s].decode_errors > 0 and health[s].non_finite > 0 for s in services):
                cond.wait(0.2)
        hs.undeclare()
        snap = dict(health)
    finally:
        codes = r.close()
    for s in ("vehicle", "driver", "assistance", "metrics"):
        assert s in snap, f"no health from {s}"
        assert snap[s].decode_errors > 0, (s, snap[s])
        assert snap[s].non_finite > 0, (s, snap[s])
    assert all(c == 0 for c in codes.values()), sorted(codes.items())
    applied = np.array([r.col.applied[k].torque for k in range(n)])
    commands = np.array([m.torque for m in r.col.command.values()])
    assert np.all(np.isfinite(applied)) and np.max(np.abs(applied)) <= run.torque_cap
    assert np.all(np.abs(commands[np.isfinite(commands)]) <= 1e6)  # the fake 1e6 is seen on the bus ...
    real = [m.torque for m in r.col.command.values() if m.header.sender == "assistance"]
    assert max(abs(x) for x in real) <= run.torque_cap            # ... the assistance's own stay capped
    # the recorder kept the undecodable payloads on raw channels
    from services.recorder.reader import topics

    raw = {t: c for t, c in topics(r.rec).items() if t.endswith("/raw")}
    assert any("driver/input" in t for t in raw), raw


@pytest.mark.realtime
def test_identification_queryable_and_model_swap(tmp_path, shared_law):
    """ident/run answers (errors named), and a model on ident/model is swapped in bumplessly."""
    from schemas import health_pb2, ident_pb2
    from services.bus import keys
    from services.bus.typed import TypedPublisher, TypedSubscriber

    run = RunProfile(rig="ident", duration=8.0, law=shared_law, swap_time=0.5, mode="realtime",
                     wait_for=("driver", "assistance", "identification", "tester"))
    n = run.steps()
    r = Run(tmp_path, run, ["identification", "assistance", "driver", "vehicle"], recorder=False,
            extra_args={"identification": ["--models", str(tmp_path / "models")]})
    health: dict[str, object] = {}
    cond = threading.Condition()

    def on_health(msg, key, recv_ns):  # noqa: ARG001
        with cond:
            health[msg.service] = msg
            cond.notify_all()

    try:
        hs = TypedSubscriber(r.session, f"ecopilot/{run.rig}/health/assistance", health_pb2.ServiceHealth, on_health)
        pm = TypedPublisher(r.session, keys.ident_model(run.rig), ident_pb2.IdentifiedModel, sender="tester")
        from services.bus.liveliness import wait_matching

        wait_matching(pm, 10)
        # swap during the run, not before it: wait until the assistance has answered some steps
        deadline = time.monotonic() + 60
        while len(r.col.command) < 50:
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.01)
        bad = ident_pb2.IdentifiedModel(model_id="bad", version=1, order=2, sample_time=0.01, continuous=False)
        bad.outputs.add(name="driver_torque")
        pm.put(bad)   # a model that is not s-domain: rejected, named
        drv = ident_pb2.IdentifiedModel(model_id="drv", version=2)
        drv.driver.add(name="K_a", value=4.0)   # a driver-parameter update, no model
        pm.put(drv)
        assert r.col.wait_applied(n, 120)

        def ask(req: ident_pb2.IdentRequest):
            replies = list(r.session.get(keys.ident_run(run.rig), payload=req.SerializeToString(), timeout=60.0))
            oks = [x.ok for x in replies if x.ok is not None]
            assert len(oks) == 1, replies
            return ident_pb2.IdentReply.FromString(oks[0].payload.to_bytes())

        rep = ask(ident_pb2.IdentRequest(recording=str(tmp_path / "nope.mcap")))
        assert not rep.ok and "nope.mcap" in rep.error
        rep = ask(ident_pb2.IdentRequest(last_seconds=10.0, publish=False))
        assert rep.ok or rep.error, rep   # a fit on 10 s may be refused, but with a reason
        if rep.ok:   # the model itself, typed, with its provenance (no file path)
            from services.identification.modelfile import from_message

            assert from_message(rep.model).order == 2 and rep.model.provenance.source == "last 10 s"
            assert rep.model.provenance.software_version.startswith("ecopilot ")
        deadline = time.monotonic() + 10
        with cond:
            while time.monotonic() < deadline and not (
                    "assistance" in health and "model_swaps=1" in health["assistance"].detail
                    and "bad_models=1" in health["assistance"].detail):
                cond.wait(0.2)
        detail = health.get("assistance").detail if "assistance" in health else ""
        hs.undeclare()
    finally:
        r.close()
    assert "model_swaps=1" in detail and "bad_models=1" in detail, detail
    versions = {m.model_version for m in r.col.command.values()}
    assert versions == {0, 2}, versions
    a = np.array([r.col.applied[k].torque for k in range(n)])
    assert np.max(np.abs(np.diff(a))) <= run.torque_slew * run.dt + 1e-12   # bumpless within the slew bound


def test_emergency_stop_in_a_simulation_only_rig(tmp_path, shared_law):
    """With no adapter, the vehicle obeys safety/command: a stop holds the applied torque at zero
    whatever the assistance commands, a release hands it back (slew-limited), both are reported."""
    from schemas import safety_pb2
    from services.bus import keys
    from services.bus.liveliness import declare_alive, wait_matching
    from services.bus.typed import TypedPublisher

    run = RunProfile(rig="estop", track="bend", duration=20.0, law=shared_law,
                     wait_for=("driver", "assistance", "tester", "operator"))
    n = run.steps()
    r = Run(tmp_path, run, ["assistance", "driver", "vehicle"], recorder=False)
    operator = None
    try:
        pub = TypedPublisher(r.session, keys.safety_command(run.rig), safety_pb2.SafetyCommand, sender="session")
        wait_matching(pub, 20)
        pub.put(safety_pb2.SafetyCommand(command=safety_pb2.SafetyCommand.EMERGENCY_STOP, reason="test",
                                         operator="op"))
        deadline = time.monotonic() + 20
        while not any(e.kind == safety_pb2.SafetyEvent.EMERGENCY_STOP for e in list(r.col.events)):
            assert time.monotonic() < deadline, "the vehicle did not report the stop"
            time.sleep(0.01)
        operator = declare_alive(r.session, run.rig, "operator")   # the run starts now, stopped
        # release once the bend has begun (the commands are then far from zero)
        k_release = int(12.0 / run.dt)
        deadline = time.monotonic() + 60
        while k_release not in r.col.applied:
            assert time.monotonic() < deadline, "the run did not reach the release step"
            time.sleep(0.002)
        pub.put(safety_pb2.SafetyCommand(command=safety_pb2.SafetyCommand.RELEASE, reason="test", operator="op"))
        assert r.col.wait_applied(n, 120)
    finally:
        if operator is not None:
            operator.undeclare()
        r.close()
    cmd = np.array([r.col.applied[k].requested_torque for k in range(n)])
    a = np.array([r.col.applied[k].torque for k in range(n)])
    assert np.max(np.abs(cmd[:k_release])) > 0.05           # the assistance did ask for torque
    assert np.all(a[:k_release] == 0.0)                     # and got none while stopped
    assert np.max(np.abs(np.diff(a))) <= run.torque_slew * run.dt + 1e-12
    np.testing.assert_allclose(a[-100:], cmd[-100:], atol=1e-12)   # handed back after the release
    kinds = [e.kind for e in r.col.events]
    assert safety_pb2.SafetyEvent.EMERGENCY_STOP in kinds and safety_pb2.SafetyEvent.RESUMED in kinds


def _health_watch(session, rig, service="assistance"):
    """(latest ServiceHealth holder, condition, subscriber) for ``service``."""
    from schemas import health_pb2
    from services.bus.typed import TypedSubscriber

    box: dict[str, object] = {}
    cond = threading.Condition()

    def on_health(msg, key, recv_ns):  # noqa: ARG001
        with cond:
            box["h"] = msg
            cond.notify_all()

    return box, cond, TypedSubscriber(session, f"ecopilot/{rig}/health/{service}", health_pb2.ServiceHealth,
                                      on_health)


def _wait_detail(box, cond, needles, timeout):
    deadline = time.monotonic() + timeout
    with cond:
        while time.monotonic() < deadline and not ("h" in box and all(x in box["h"].detail for x in needles)):
            cond.wait(0.2)
        return box["h"].detail if "h" in box else ""


def test_live_source_in_lockstep_is_close_to_the_precomputed_law(tmp_path):
    """assist_source = "live": the assistance runs its generator online on road/preview (the vehicle
    node publishes the curvature now and at 10 m and 20 m). The law (shared_tuned) reads 0.7 s =
    12.6 m ahead, which the node interpolates linearly between 10 m and 20 m, where the precomputed
    law (== simulate(cosim), see test_lockstep_processes_reproduce_cosim) reads the track exactly:
    so the torques are close, not equal. Tolerance: max |difference| <= 15 % of the peak torque
    and RMS <= 5 % of it (measured ~7.5 % and ~1.6 %); below 1e-6 would mean the preview was not used."""
    from services.simulation import simulate

    run = RunProfile(rig="livels", track="circuit", duration=12.0, law="shared_tuned", assist_source="live",
                     wait_for=("driver", "assistance", "tester"))
    n = run.steps()
    r = Run(tmp_path, run, ["assistance", "driver", "vehicle"], recorder=False)
    try:
        assert r.col.wait_applied(n, 120), f"only {len(r.col.applied)} of {n} steps"
    finally:
        codes = r.close()
    assert all(c == 0 for c in codes.values()), sorted(codes.items())
    a = np.array([r.col.applied[k].torque for k in range(n)])
    ff = np.array([r.col.command[k].feedforward_torque for k in range(n)])
    fb = np.array([r.col.command[k].feedback_torque for k in range(n)])
    tq = np.array([r.col.command[k].torque for k in range(n)])
    sim = simulate(scenario_of(run))
    ref = sim["assist_torque"]
    peak = float(np.max(np.abs(ref)))
    err = np.abs(a - ref)
    print(f"live vs precomputed: max {err.max():.4g} N m, rms {np.sqrt(np.mean(err ** 2)):.4g} N m, peak {peak:.4g}")
    assert peak > 0.1, peak                               # the law does assist on this track
    assert 1e-6 < err.max() <= 0.15 * peak, (err.max(), peak)
    assert float(np.sqrt(np.mean(err ** 2))) <= 0.05 * peak
    assert np.max(np.abs(a)) <= run.torque_cap and np.max(np.abs(np.diff(a))) <= run.torque_slew * run.dt + 1e-12
    np.testing.assert_allclose(ff + fb, tq, atol=1e-12)  # the parts add up
    assert np.max(np.abs(ff)) > 0.05                     # and the feedforward is there
    assert {r.col.command[k].model_id for k in range(n)} == {"law:shared_tuned"}


@pytest.mark.realtime
def test_live_source_model_swap_from_identification(tmp_path):
    """assist_source = "live": an identified feedforward model (typed IdentifiedModel) on
    ident/model replaces the generator (and the law's gain synthesised for it) bumplessly: the torque
    stays within the slew bound, the feedforward has no jump at the swap, and health counts the swap,
    the bad model and the preview horizon clamped once (12.6 m needed, 10 m published)."""

    from schemas import ident_pb2
    from services.assistance.generator import default_model
    from services.bus import keys
    from services.bus.liveliness import wait_matching
    from services.bus.typed import TypedPublisher
    from services.identification.modelfile import to_message

    good = to_message(default_model(speed=18.0, order=2, cache_dir=tmp_path / "cache"),
                      model_id="feedforward-liveswap", version=2)
    wrong = ident_pb2.IdentifiedModel(model_id="wrong", version=1, order=1, sample_time=0.01, continuous=True)
    wrong.sections.add().coefficients.append(-1.0)   # an unstable denominator: rejected
    wrong.outputs.add(name="driver_torque").section_coefficients.append(1.0)
    run = RunProfile(rig="liveswap", track="circuit", duration=16.0, law="shared_tuned", assist_source="live",
                     swap_time=0.5, mode="realtime", preview_distances=(5.0, 10.0),
                     wait_for=("driver", "assistance", "tester"))
    n = run.steps()
    r = Run(tmp_path, run, ["assistance", "driver", "vehicle"], recorder=False)
    try:
        box, cond, hs = _health_watch(r.session, run.rig)
        pm = TypedPublisher(r.session, keys.ident_model(run.rig), ident_pb2.IdentifiedModel, sender="tester")
        wait_matching(pm, 10)
        deadline = time.monotonic() + 60
        while 550 not in r.col.command:   # 5.5 s: the swap (build ~1-3 s) falls in the bend after 6 s
            assert time.monotonic() < deadline, "the run did not start"
            time.sleep(0.005)
        pm.put(wrong)
        pm.put(good)
        detail = _wait_detail(box, cond, ["model_swaps=1", "bad_models=1"], 60)
        assert r.col.wait_applied(n, 120), f"only {len(r.col.applied)} of {n} steps"
        detail = _wait_detail(box, cond, ["model_swaps=1", "bad_models=1", "preview_clamped=1"], 10)
        hs.undeclare()
    finally:
        codes = r.close()
    assert all(c == 0 for c in codes.values()), sorted(codes.items())
    assert "model_swaps=1" in detail and "bad_models=1" in detail and "preview_clamped=1" in detail, detail
    steps = sorted(r.col.command)
    ver = np.array([r.col.command[k].model_version for k in steps])
    assert set(ver.tolist()) == {0, 2}, set(ver.tolist())
    k_swap = steps[int(np.argmax(ver == 2))]
    assert k_swap < n - round(run.swap_time / run.dt), "swapped too late to see the blend"
    assert all(r.col.command[k].model_version == 2 for k in steps if k >= k_swap)
    a = np.array([r.col.applied[k].torque for k in range(n)])
    assert np.max(np.abs(a)) <= run.torque_cap
    assert np.max(np.abs(np.diff(a))) <= run.torque_slew * run.dt + 1e-12     # bumpless within the slew bound
    cmd = np.array([r.col.command[k].torque for k in steps])
    assert np.max(np.abs(np.diff(cmd))) <= run.torque_slew * run.dt + 1e-12
    # no jump in the reference: the feedforward step at the swap is like the steps before it
    ff = {k: r.col.command[k].feedforward_torque for k in steps}
    dff = {k: abs(ff[k] - ff[k - 1]) for k in steps if k - 1 in ff}
    before = max(v for k, v in dff.items() if k < k_swap)
    around = max(v for k, v in dff.items() if k_swap <= k < k_swap + 5)
    print(f"swap at step {k_swap}: feedforward {ff[k_swap]:.3g} N m, max |d feedforward| {around:.3g} N m "
          f"at the swap, {before:.3g} before")
    assert abs(ff[k_swap]) > 0.02, ("swap out of the bend, the check below would prove nothing", ff[k_swap])
    assert around <= 3.0 * before + 1e-6, (around, before)


def test_harness_builds_the_process_graph_from_the_profile_file(tmp_path):
    """The harness starts the [[service]] commands of a profile file (deploy/sim.toml by default), not
    a list in code: a command changed in the file is the command started; {profile} is the run's
    own [run] table; an unknown service is an error naming the file."""
    from services.errors import InputError
    from services.runtime.harness import SIM_PROFILE, launcher_profile, service_command
    from services.runtime.profile import load_launch_profile, load_profile

    base = tmp_path / "graph.toml"
    base.write_text('[[service]]\nname = "driver"\n'
                    'command = ["{python}", "-m", "services.driver.node", "--router", "{router}", '
                    '"--profile", "{profile}", "--marker"]\nnice = 7\n'
                    '[[service]]\nname = "vehicle"\ncommand = ["{python}", "-m", "services.vehicle.node"]\n')
    run = RunProfile(rig="graph", speed=12.5)
    prof = launcher_profile(run, tmp_path / "out", ["vehicle", "driver"], base=base, extra_args={"vehicle": ["--y"]})
    assert [s.name for s in prof.services] == ["driver", "vehicle"]        # the file's order
    drv, veh = prof.services
    run_file = str(tmp_path / "out" / "run.toml")
    assert drv.command[-3:] == ("--profile", run_file, "--marker") and drv.nice == 7
    assert veh.command[-1] == "--y"
    assert load_profile(run_file).speed == 12.5
    with pytest.raises(InputError, match="graph.toml.*'labsim'"):
        launcher_profile(run, tmp_path / "out", ["labsim"], base=base)
    # the default graph is deploy/sim.toml's; the recorder's command line is written only there
    sim = {s.name: s.command for s in load_launch_profile(SIM_PROFILE).services}
    assert set(sim) >= {"recorder", "metrics", "identification", "assistance", "driver", "vehicle"}
    cmd = service_command("recorder", "r1", "tcp/127.0.0.1:1", "--path", "x.mcap")
    assert cmd[1:3] == ["-m", "services.recorder.node"] and cmd[-2:] == ["--path", "x.mcap"]
    assert len(cmd) == len(sim["recorder"]) + 2 and "{" not in " ".join(cmd)


_HANDLER_UNDER_LOCK = r"""
import os, signal, sys, threading
from services.runtime.service import StopFlag
ev = threading.Event() if sys.argv[1] == "event" else StopFlag()
signal.signal(signal.SIGTERM, lambda s, f: ev.set())
signal.signal(signal.SIGALRM, lambda s, f: os._exit(7))   # still blocked after 2 s: deadlocked
signal.setitimer(signal.ITIMER_REAL, 2.0)
lock = getattr(ev, "_cond", threading.Lock())   # what Event.wait holds while it enters and leaves
with lock:
    os.kill(os.getpid(), signal.SIGTERM)
    x = [i for i in range(10)]                  # the handler runs here, in this thread
os._exit(0 if ev.is_set() and ev.wait(0.5) else 3)
"""


@pytest.mark.realtime
def test_a_stop_set_by_a_signal_handler_cannot_deadlock_the_process():
    """The stop event of every process is set from SIGTERM/SIGINT handlers. A threading.Event
    there deadlocks when the handler runs while the main thread holds the event's condition lock
    (inside Event.wait): the process then ignores SIGTERM for good (shown here: exit 7 from the
    alarm). services.runtime.service.StopFlag takes no lock: the same sequence exits 0."""
    import subprocess
    import sys

    from _proc import env

    ev = subprocess.run([sys.executable, "-c", _HANDLER_UNDER_LOCK, "event"], env=env(), timeout=30)
    assert ev.returncode == 7, "threading.Event no longer deadlocks here: the hazard this guards against changed"
    flag = subprocess.run([sys.executable, "-c", _HANDLER_UNDER_LOCK, "flag"], env=env(), timeout=30)
    assert flag.returncode == 0


@pytest.mark.realtime
def test_stop_flag_wait_returns_within_a_poll_slice_of_a_set_from_another_thread():
    import threading
    import time

    from services.runtime.service import StopFlag

    f = StopFlag()
    t0 = time.monotonic()
    assert f.wait(0.05) is False and time.monotonic() - t0 >= 0.05
    threading.Timer(0.1, f.set).start()
    t0 = time.monotonic()
    assert f.wait(10.0) is True and time.monotonic() - t0 < 5.0
    f.clear()
    assert not f.is_set()
