"""Laws: registered without an import circle, typed options, a misspelt option an error everywhere."""

from __future__ import annotations

import ast
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.errors import InputError
from services.laws import LAW_OPTIONS, SharedOptions, check_run_law, law_names, parse_law_options

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    """Modules a file imports (relative imports resolved, importlib.import_module("...") literals too)."""
    mod = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    pkg = mod.rsplit(".", 1)[0] if path.name != "__init__.py" else mod.removesuffix(".__init__")
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = pkg.split(".")
            if node.level:
                base = base[:len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            out.add(name)
            out.update(f"{name}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant)):
            out.add(node.args[0].value)
    return {m for m in out if m and m.startswith("services")}


def test_no_import_circle_through_the_laws():
    """From the law interface and the simulator, nothing reaches the assistance room (by any import,
    also by name), so assistance -> simulation/laws is one-way."""
    files = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
             for p in (ROOT / "services").rglob("*.py")}
    graph = {m: {i for i in _imports(p) if i in files} for m, p in files.items()}
    for start in ("services.laws", "services.simulation.core", "services.simulation"):
        seen, todo = set(), [start]
        while todo:
            m = todo.pop()
            if m not in seen:
                seen.add(m)
                todo.extend(graph.get(m, ()))
        assert not any(m.startswith("services.assistance") for m in seen), (start, sorted(seen))
    assert graph["services.laws"] <= {"services.errors"}
    assert not (ROOT / "services/simulation/laws.py").exists()


def test_builders_and_option_records_name_the_same_laws():
    from services.assistance.laws import BUILDERS

    assert sorted(BUILDERS) == law_names() == sorted(
        ["none", "shared", "shared_tuned", "feedforward", "feedback", "rajamani", "tuned"])
    for cls in LAW_OPTIONS.values():
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen


def test_misspelt_option_names_it_and_the_valid_ones():
    with pytest.raises(InputError, match=r"unknown option\(s\) 'alpah_ant' of law 'shared'; valid: alpha_ant, "
                                         r"alpha_comp, gains, model, design"):
        parse_law_options("shared", {"alpah_ant": 0.3})
    with pytest.raises(InputError, match=r"'alpha_ant' of law 'tuned'; valid: gains"):
        parse_law_options("tuned", {"alpha_ant": 0.3})
    with pytest.raises(InputError, match=r"'gains' of law 'none'; valid: \(none\)"):
        parse_law_options("none", {"gains": "g.json"})
    with pytest.raises(InputError, match=r"unknown law 'sharde'; known: feedback, feedforward, none"):
        parse_law_options("sharde", {})
    with pytest.raises(InputError, match=r"alpha_ant = 1.5 must be a number in \[0, 1\]"):
        parse_law_options("shared", {"alpha_ant": 1.5})
    with pytest.raises(InputError, match=r"alpha_comp = 'x'"):
        SharedOptions(alpha_comp="x")
    assert parse_law_options("shared", {"alpha_ant": 1}) == SharedOptions(alpha_ant=1.0)


def test_make_law_rejects_an_unknown_option():
    from services.assistance.laws import make_law

    with pytest.raises(InputError, match=r"unknown option\(s\) 'unknown_option' of law 'feedback'"):
        make_law("feedback", speed=18.0, unknown_option=1)


def test_profile_and_plan_reject_a_misspelt_option(tmp_path):
    from services.runtime.profile import from_mapping
    from services.session.conditions import parse_condition

    with pytest.raises(InputError, match=r"profile run.law_options: unknown option\(s\) 'alpha_an' of law 'shared'"):
        from_mapping({"law": "shared", "law_options": {"alpha_an": 0.4}})
    with pytest.raises(InputError, match=r"profile run.law: unknown law 'shard'"):
        from_mapping({"law": "shard"})
    assert from_mapping({"law": "shared", "law_options": {"alpha_ant": 0.4}}).law_options == {"alpha_ant": 0.4}
    with pytest.raises(InputError, match=r"c1: unknown option\(s\) 'alpha_ant' of law 'tuned'; valid: gains"):
        parse_condition({"law": "tuned", "alpha_ant": 0.5}, "c1")
    with pytest.raises(InputError, match=r"c1: law: unknown law 'tunde'"):
        parse_condition({"law": "tunde"}, "c1")
    check_run_law({"law": "tuned", "law_options": {"gains": "x.json"}})


def test_simulate_cli_rejects_a_misspelt_law_option(capsys):
    from services.cli import main

    rc = main(["simulate", "--track", "straight", "--duration", "0.1", "--assist", "shared",
               "--law-option", "desing=x.toml"])
    err = capsys.readouterr().err
    assert rc != 0 and "'desing' of law 'shared'" in err and "valid: alpha_ant, alpha_comp, gains, model, design" in err
    rc = main(["simulate", "--track", "straight", "--duration", "0.1", "--assist", "tuned", "--alpha-ant", "0.3"])
    assert rc != 0 and "'alpha_ant' of law 'tuned'; valid: gains" in capsys.readouterr().err


def test_up_with_a_misspelt_law_option_fails_at_start_up(tmp_path):
    text = (ROOT / "deploy/sim.toml").read_text().replace('law = "shared"\n',
                                                           'law = "shared"\nlaw_options = {alpha_antt = 0.3}\n', 1)
    assert "alpha_antt" in text
    prof = tmp_path / "p.toml"
    prof.write_text(text)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--profile", str(prof), "--log-dir",
                        str(tmp_path / "logs")], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode != 0, r.stdout + r.stderr
    assert len(lines) == 1 and "alpha_antt" in lines[0] and "valid: alpha_ant, alpha_comp" in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "logs").exists()
