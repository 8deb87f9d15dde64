"""services.assistance.service_core.AssistCore without a bus: the per-step answer (bounded,
repeat-stable), conditions (bumpless authority, exactly 0.0 for manual, the cap), and model
messages (a parameter swap goes in at the next step, a bad model is counted and reported)."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest

from schemas import ident_pb2
from services.assistance.service_core import AssistCore
from services.errors import InputError
from services.runtime.profile import RunProfile
from services.session.conditions import parse_condition

P = ident_pb2.IdentifiedModel.Parameter
FIELDS = ("slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle", "steering_rate")


def _state(k: int, y: float = 0.3):
    return SimpleNamespace(step=k, speed=18.0, header=SimpleNamespace(sim_time=0.01 * k),
                           **{f: (y if f == "lateral_offset" else 0.01) for f in FIELDS})


class Spy:
    def __init__(self):
        self.counts: dict[str, int] = {}
        self.events: list[tuple[str, str]] = []

    def count(self, name):
        self.counts[name] = self.counts.get(name, 0) + 1

    def event(self, source, reason):
        self.events.append((source, reason))


@pytest.fixture(scope="module")
def prof():
    return RunProfile(rig="core", duration=3.0, law="shared", track="circuit", torque_cap=2.0, torque_slew=40.0,
                      swap_time=0.1)


def _core(prof, **kw):
    spy = Spy()
    return AssistCore(prof, count=spy.count, event=spy.event, log=logging.getLogger("t"), **kw), spy


def test_steps_are_bounded_and_a_republished_step_gets_the_same_answer(prof):
    core, spy = _core(prof)
    assert not core.online and core.mode.startswith("track")
    out = [core.step(_state(k, y=2.0)) for k in range(100)]
    a = [o[0] for o in out]
    assert max(abs(x) for x in a) <= prof.torque_cap
    assert max(abs(x - y) for x, y in zip([0.0] + a, a)) <= prof.torque_slew * prof.dt + 1e-12
    assert max(abs(x) for x in a) > 0.3            # the law acts (not a zero stub)
    assert all(o[0] - o[1] == o[2] and o[3] == "law:shared" and o[4] == 0 for o in out)
    assert core.step(_state(99, y=-5.0)) == out[99] and spy.counts["repeats"] == 1
    assert core.step(_state(50)) is None and spy.counts["stale_states"] == 1


def test_a_manual_condition_ramps_bumplessly_to_exactly_zero_and_a_cap_moves_at_the_slew_rate(prof):
    core, spy = _core(prof)
    a = [core.step(_state(k, y=2.0))[0] for k in range(30)]
    assert core.apply_condition("manual/t1", parse_condition({"assistance": False})) is None
    a += [core.step(_state(k, y=2.0))[0] for k in range(30, 80)]
    assert max(abs(x - y) for x, y in zip(a, a[1:])) <= prof.torque_slew * prof.dt + 1e-12
    assert all(str(x) == "0.0" for x in a[-20:]), a[-20:]
    assert spy.counts["conditions"] == 1
    core.apply_condition("capped/t2", parse_condition({"torque_cap": 0.5}))
    b = [core.step(_state(k, y=2.0))[0] for k in range(80, 200)]
    assert max(abs(x) for x in b[-20:]) <= 0.5 and max(abs(x) for x in b[-20:]) > 0.4
    assert core.cond["cap"] == 0.5


def test_a_condition_above_the_run_cap_keeps_the_run_cap(prof):
    core, _ = _core(prof)
    core.apply_condition("big/t1", parse_condition({"torque_cap": 50.0}))
    assert core.cond["cap_target"] == prof.torque_cap


def test_a_parameter_model_goes_in_at_the_next_step_and_a_bad_model_is_reported(prof):
    core, spy = _core(prof)
    for k in range(10):
        core.step(_state(k))
    core.build_model(ident_pb2.IdentifiedModel(model_id="drv", version=2, driver=[P(name="K_a", value=4.0)]))
    assert spy.counts.get("model_swaps") is None and len(core.pending) == 1
    assert core.step(_state(10))[3:] == ("drv", 2) and spy.counts["model_swaps"] == 1
    bad = ident_pb2.IdentifiedModel(model_id="bad", version=3, order=2, sample_time=0.01, continuous=False)
    bad.outputs.add(name="driver_torque")
    core.build_model(bad)
    core.build_model(ident_pb2.IdentifiedModel(model_id="typo", version=4, driver=[P(name="K_nope", value=1.0)]))
    assert spy.counts["bad_models"] == 2 and not core.pending
    assert [s for s, _ in spy.events] == ["ecopilot/core/ident/model"] * 2
    assert "continuous is false" in spy.events[0][1] and "K_nope" in spy.events[1][1]
    assert core.step(_state(11))[3:] == ("drv", 2)


def test_a_live_source_without_a_stepwise_law_or_track_is_an_error_naming_the_key():
    p = RunProfile(rig="core", duration=1.0, law="none", track="", assist_source="live")
    with pytest.raises(InputError, match="run.assist_source = 'live'"):
        AssistCore(p)


def test_an_identified_model_message_becomes_the_law_generator_in_memory(prof, tmp_path, monkeypatch):
    """The typed model is applied without a file: the swapped law runs the message's model (by
    content reference) with a gain synthesised for it; no temporary file is written."""
    import tempfile

    from services.assistance.generator import default_model
    from services.identification.modelfile import from_message, model_ref, to_message

    model = default_model(speed=prof.speed, order=2, cache_dir=tmp_path / "cache")
    msg = ident_pb2.IdentifiedModel.FromString(
        to_message(model, model_id="feedforward-core", version=5).SerializeToString())
    core, spy = _core(prof)
    for k in range(5):
        core.step(_state(k))

    def no_files(*a, **kw):
        raise AssertionError("a temporary file was written")

    monkeypatch.setattr(tempfile, "mkstemp", no_files)
    monkeypatch.setattr(tempfile, "NamedTemporaryFile", no_files)
    core.build_model(msg)
    assert spy.counts.get("bad_models") is None, spy.events
    K_new = core.pending[0][0]
    assert core.step(_state(5))[3:] == ("feedforward-core", 5) and spy.counts["model_swaps"] == 1
    assert not (K_new == core.ev.old[0]).all()         # a gain synthesised for the identified generator
    from services.assistance.laws import make_law

    law = make_law("shared", **{**core._base_options(), "model": model_ref(from_message(msg))})
    assert law.generator.name == f"identified:{model_ref(model)}"


def test_resting_core_runs_the_profiles_law_for_a_trial_without_settings_and_rests_after():
    """``rest``: exactly 0 N m before the first trial; a START_TRIAL that carries no condition
    (a session with no plan) ramps the profile's law in; STOP_TRIAL ramps it back to exactly 0."""
    import logging
    from types import SimpleNamespace

    from services.assistance.service_core import AssistCore
    from services.runtime.profile import RunProfile

    prof = RunProfile(rig="core", duration=3.0, law="shared", track="circuit", torque_cap=2.0, torque_slew=40.0,
                      swap_time=0.1)
    core = AssistCore(prof, count=lambda n: None, event=lambda *a: None, log=logging.getLogger("t"), rest=True)

    def state(k):
        return SimpleNamespace(step=k, speed=18.0, header=SimpleNamespace(sim_time=k * prof.dt), slip_angle=0.0,
                               yaw_rate=0.0, heading_error=0.0, lateral_offset=0.3, steering_angle=0.0,
                               steering_rate=0.0)

    k = 0
    for _ in range(50):
        k += 1
        assert core.step(state(k))[0] == 0.0             # resting: exactly zero
    core.start_trial("label/t1")
    torques = []
    for _ in range(int(0.5 / prof.dt)):
        k += 1
        torques.append(core.step(state(k))[0])
    assert max(abs(x) for x in torques) > 0.01 and all(abs(x) <= prof.torque_cap for x in torques)
    core.end_trial("STOP_TRIAL")
    for _ in range(int(0.5 / prof.dt)):
        k += 1
        last = core.step(state(k))[0]
    assert last == 0.0


def test_a_simulator_stepping_at_another_period_than_run_dt_is_warned_once_and_reported(prof, caplog):
    """The lab profile's ``[run] dt`` must be the simulator's step: a 200 Hz simulator against
    dt = 10 ms (vehicle/state sim_time advancing 5 ms per step) is logged once as a warning that
    names ``run.dt`` and both periods, counted (``dt_mismatch``) and reported on safety/event; a
    simulator at dt (also with dropped steps) is not."""
    core, spy = _core(prof)
    for k in range(200):
        core.step(SimpleNamespace(**{**vars(_state(k)), "header": SimpleNamespace(sim_time=0.01 * k)}))
    assert "dt_mismatch" not in spy.counts and not spy.events
    core, spy = _core(prof)
    with caplog.at_level(logging.WARNING, logger="t"):
        for k in list(range(0, 120)) + list(range(130, 200, 3)):   # with gaps: the period is per step
            core.step(SimpleNamespace(**{**vars(_state(k)), "header": SimpleNamespace(sim_time=0.005 * k)}))
    assert spy.counts.get("dt_mismatch") == 1
    msgs = [r.getMessage() for r in caplog.records if "run.dt" in r.getMessage()]
    assert len(msgs) == 1 and "0.01 s" in msgs[0] and "0.005 s" in msgs[0], msgs
    assert len(spy.events) == 1 and "run.dt" in spy.events[0][1]
