"""Session room: plan files, Latin square and Williams designs, ``ecopilot plan`` and ``ecopilot session``."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.cli import main as cli_main
from services.errors import InputError
from services.session.plan import latin_square, load_plan, parse_plan, williams_design

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "deploy" / "plans" / "example.toml"


def _positions_ok(rows, n):
    for pos in range(n):
        col = Counter(r[pos] for r in rows)
        assert set(col) == set(range(n)) and len(set(col.values())) == 1, (pos, col)
    for r in rows:
        assert sorted(r) == list(range(n))


@given(st.integers(1, 12))
def test_latin_square_each_condition_once_per_position(n):
    rows = latin_square(n)
    assert len(rows) == n
    _positions_ok(rows, n)


@given(st.integers(2, 12))
def test_williams_balances_first_order_carry_over(n):
    rows = williams_design(n)
    assert len(rows) == (n if n % 2 == 0 else 2 * n)
    _positions_ok(rows, n)
    pairs = Counter((a, b) for r in rows for a, b in zip(r, r[1:]))
    expected = 1 if n % 2 == 0 else 2
    assert set(pairs) == {(a, b) for a, b in itertools.permutations(range(n), 2)}
    assert set(pairs.values()) == {expected}


def test_cyclic_latin_square_is_not_carry_over_balanced():
    """The check above can fail: a plain cyclic square repeats (i, i+1) pairs."""
    pairs = Counter((a, b) for r in latin_square(4) for a, b in zip(r, r[1:]))
    assert max(pairs.values()) > 1


def test_example_plan_orders():
    plan = load_plan(EXAMPLE)
    assert [c.name for c in plan.conditions] == ["manual", "shared25", "shared50", "shared75"]
    orders = {p: plan.order(p) for p in ("P01", "P02", "P03", "P04", "P05")}
    for trials in orders.values():
        assert [t.practice for t in trials] == [True, True, False, False, False, False]
        assert trials[0].condition.name == "manual" and trials[0].duration == 60.0
        assert sorted(t.condition.name for t in trials[2:]) == sorted(c.name for c in plan.conditions)
        assert [t.index for t in trials] == list(range(1, 7))
    # participants 1..4 cover the design; 5 starts it again
    firsts = [orders[p][2].condition.name for p in ("P01", "P02", "P03", "P04")]
    assert sorted(firsts) == sorted(c.name for c in plan.conditions)
    assert [t.condition for t in orders["P05"]] == [t.condition for t in orders["P01"]]
    assert plan.condition("shared50").sharing == 0.5 and not plan.condition("manual").assistance


@pytest.mark.parametrize("doc, match", [
    ({}, "at least one"),
    ({"condition": [{"name": "a b"}]}, "name = 'a b'"),
    ({"condition": [{"name": "a"}, {"name": "a"}]}, "used twice"),
    ({"condition": [{"name": "a", "sharing": 1.5}]}, r"sharing = 1.5 must be a number in \[0, 1\]"),
    ({"condition": [{"name": "a", "assistance": False, "sharing": 0.5}]}, "assistance = false"),
    ({"plan": {"counterbalance": "random"}, "condition": [{"name": "a"}]}, "counterbalance = 'random'"),
    ({"plan": {"repetitions": 0}, "condition": [{"name": "a"}]}, "repetitions = 0"),
    ({"practice": {"condition": "zzz"}, "condition": [{"name": "a"}]}, "condition = 'zzz'"),
    ({"bogus": {}, "condition": [{"name": "a"}]}, "'bogus'"),
])
def test_plan_errors_name_field_and_value(doc, match):
    with pytest.raises(InputError, match=match):
        parse_plan(doc, "t.toml")


def test_participants_list_and_ids():
    plan = parse_plan({"plan": {"participants": ["alpha", "beta"], "counterbalance": "latin"},
                       "condition": [{"name": "a"}, {"name": "b"}]})
    assert [t.condition.name for t in plan.order("beta")] == ["b", "a"]
    with pytest.raises(InputError, match="'gamma' not in"):
        plan.order("gamma")
    plan = load_plan(EXAMPLE)
    with pytest.raises(InputError, match="no number"):
        plan.order("Pxx")
    with pytest.raises(InputError, match="pseudonym"):
        plan.order("Jean Dupont")
    with pytest.raises(InputError, match="'nope' not in the plan"):
        plan.condition("nope")


def test_cli_plan(capsys):
    assert cli_main(["plan", str(EXAMPLE), "--participant", "P07", "--json"]) == 0
    trials = json.loads(capsys.readouterr().out)
    assert len(trials) == 6 and trials[2]["condition"] == load_plan(EXAMPLE).order("P07")[2].condition.name
    assert cli_main(["plan", str(EXAMPLE), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 4
    assert cli_main(["plan", str(REPO / "nope.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_lab_profile_is_valid():
    from services.adapters.node import load_tables
    from services.adapters.safety import SafetyConfig
    from services.adapters.wheel import WheelCalibration
    from services.runtime.profile import load_launch_profile as load_profile

    prof = load_profile(REPO / "deploy" / "lab.toml")
    assert "udp-adapter" in [s.name for s in prof.services]
    t = load_tables(str(REPO / "deploy" / "lab.toml"))
    assert SafetyConfig.from_mapping(t["safety"]).torque_cap == 3.0
    WheelCalibration.from_mapping(t["wheel"])


@pytest.mark.slow
def test_session_records_trial_with_metadata_and_shows_indicators(tmp_path):
    from schemas import driver_pb2, metrics_pb2, safety_pb2, session_pb2
    from services.bus import keys
    from services.bus.config import open_session
    from services.bus.liveliness import declare_alive
    from services.runtime.router import spawn_router
    from services.bus.typed import TypedPublisher, TypedSubscriber
    from services.recorder.reader import iter_messages, metadata

    rig = "sessiontest"
    router = spawn_router(rig=rig)
    profile = tmp_path / "lab.toml"
    profile.write_text(f'[profile]\nrig = "{rig}"\n[router]\nembedded = false\nendpoint = "{router.endpoint}"\n'
                       f'[session]\nplan = "{EXAMPLE}"\nout = "{tmp_path / "rec"}"\n')
    s = open_session(router.endpoint)
    got = []
    sub = TypedSubscriber(s, keys.session_control(rig), session_pb2.SessionControl, lambda m, k, n: got.append(m))
    commands = []
    sub_cmd = TypedSubscriber(s, keys.safety_command(rig), safety_pb2.SafetyCommand,
                              lambda m, k, n: commands.append(m))
    live = TypedPublisher(s, keys.metrics_live(rig), metrics_pb2.MetricsLive, sender="metrics")
    drv = TypedPublisher(s, keys.driver_input(rig), driver_pb2.DriverInput, sender="adapter")
    token = declare_alive(s, rig, "assistance")   # the console watches the assistance's liveliness
    stop = threading.Event()

    def feed():
        while not stop.wait(0.05):
            live.put(metrics_pb2.MetricsLive(indicators=metrics_pb2.Indicators(t_co=0.625, p_c=0.5)))
            drv.put(driver_pb2.DriverInput(torque=0.2))

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        p = subprocess.run(
            [sys.executable, "-m", "services.cli", "session", "--participant", "P07", "--condition", "shared50",
             "--trial", "3", "--force", "--profile", str(profile), "--duration", "1.5", "--summary-wait", "0",
             "--operator", "tester"],
            capture_output=True, text=True, timeout=60, cwd=REPO, input="e\nr\n",
            env={**os.environ, "PYTHONPATH": str(REPO)})
    finally:
        stop.set()
        th.join()
    try:
        assert p.returncode == 0, p.stderr
        assert "forced: the next trial of P07 is 1 (manual), not 3" in p.stdout
        assert "trial started: participant P07, condition shared50, assistance on, sharing 0.5" in p.stdout
        assert "T_co 0.62" in p.stdout or "T_co 0.63" in p.stdout
        assert "trial ended (duration)" in p.stdout and "ecopilot-recorder finished" in p.stdout
        cmds = [(m.command, m.participant, m.condition, m.trial) for m in got
                if m.command != session_pb2.SessionControl.NOTE]
        assert cmds == [(session_pb2.SessionControl.START_TRIAL, "P07", "shared50", 3),
                        (session_pb2.SessionControl.STOP_TRIAL, "P07", "shared50", 3)]
        prog = json.loads((tmp_path / "rec" / "P07_sharing-levels_progress.json").read_text())
        path = Path(prog["trials"][0]["path"])
        assert path.is_file() and prog["trials"][0]["status"] == "done"
        meta = json.dumps(metadata(path))
        assert "P07" in meta and "shared50" in meta
        # one machine, no clock service: the recorder measured at START_TRIAL, nobody answered,
        # and the file says so (not an error: the trial ran, rc 0 above)
        clk = metadata(path)["clock_offsets"]
        assert clk["hosts"] == "" and "no offsets measured" in clk["note"] and clk["reference_host"]
        recs = [r for r in iter_messages(path) if r.topic.endswith("session/control")]
        assert [r.message.command for r in recs if r.message.command != session_pb2.SessionControl.NOTE] == \
            [c[0] for c in cmds]
        # operator keys e, r: SafetyCommands on safety/command (not events), recorded with their type
        assert "EMERGENCY STOP sent" in p.stdout and "emergency stop release sent" in p.stdout
        want = [(safety_pb2.SafetyCommand.EMERGENCY_STOP, "tester", "session"),
                (safety_pb2.SafetyCommand.RELEASE, "tester", "session")]
        assert [(c.command, c.operator, c.header.sender) for c in commands] == want
        recs = [r for r in iter_messages(path) if r.topic == keys.safety_command(rig)]
        assert all(isinstance(r.message, safety_pb2.SafetyCommand) for r in recs)
        assert [(r.message.command, r.message.operator, r.message.header.sender) for r in recs] == want
        assert not [r for r in iter_messages(path) if r.topic.startswith(keys.safety_event(rig))]
        # a second run of a trial that is done is refused (--force runs it again, in a new file)
        p2 = subprocess.run(
            [sys.executable, "-m", "services.cli", "session", "--participant", "P07", "--condition", "shared50",
             "--trial", "3", "--profile", str(profile), "--duration", "1"],
            capture_output=True, text=True, timeout=60, cwd=REPO, stdin=subprocess.DEVNULL)
        assert p2.returncode == 2 and "trial 3 of P07 is done already" in p2.stderr
        p3 = subprocess.run(
            [sys.executable, "-m", "services.cli", "session", "--participant", "P07", "--condition", "shared99",
             "--trial", "1", "--profile", str(profile)],
            capture_output=True, text=True, timeout=60, cwd=REPO, stdin=subprocess.DEVNULL)
        assert p3.returncode == 2 and "'shared99' not in the plan" in p3.stderr
    finally:
        token.undeclare()
        sub.undeclare()
        sub_cmd.undeclare()
        s.close()
        router.stop()
