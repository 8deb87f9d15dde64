"""Result parts: each one is a JSON file under ``docs/results/`` and the function that refreshes it.

A part runs the rooms' own public functions or the ``ecopilot`` commands (in a subprocess, so the
numbers are the ones a user gets) and stores what they return, with the command line that gives
it, the date and the git revision. Nothing here computes a figure itself.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Callable

from ..errors import InputError
from ..jsonio import json_safe

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "results"


def _revision() -> str | None:
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _stamp(command: str, data: dict, load: list[float] | None = None) -> dict:
    """``data`` with the command that made it, the date, the git revision and the load average
    (1, 5, 15 min) when it started: timings on a shared machine depend on it."""
    return {"command": command, "generated_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "revision": _revision(), "load_average_before": load, **data}


def _cli(*args: str, timeout: float = 3600.0) -> None:
    """Run ``python -m services.cli ARGS`` with this tree's code; raise with its stderr on failure."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"ecopilot {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()[-2000:]}")


def _sim(args: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "sim.json"
        _cli("simulate", *args, "--json", str(out))
        return json.loads(out.read_text())


def _livic(shared: Path) -> Path:
    p = shared / "data" / "tracks" / "livic_satory.csv"
    if not p.is_file():
        raise InputError(f"--shared: {shared} has no data/tracks/livic_satory.csv (the LIVIC track)")
    return p


# --------------------------------------------------------------------------- refreshers

def refresh_ident_orders(shared: Path) -> dict:
    from ..identification.experiments import fit_by_order

    rows = fit_by_order(track="circuit", speed=18.0, orders=range(1, 7))
    return _stamp("python -m services.identification.experiments orders 18",
                  {"track": "circuit", "speed": 18.0, "driver": "nominal", "rows": rows})


def refresh_ident_second(shared: Path) -> dict:
    from ..identification.experiments import second_experiment

    return _stamp("python -m services.identification.experiments second", second_experiment(orders=(2, 3, 4)))


def refresh_ident_assisted(shared: Path) -> dict:
    from ..labsim.twin import assisted_identification

    return _stamp("python -c 'from services.labsim.twin import assisted_identification; "
                  "assisted_identification((0.25, 0.5, 0.75), 90.0, 4)'",
                  assisted_identification((0.25, 0.5, 0.75), 90.0, 4))


def refresh_ident_bench(shared: Path) -> dict:
    from ..identification.bench import bench_identification, covariance_check, scaling

    load = _load()
    seeds = [{k: v for k, v in bench_identification(10.0, seed=s, sippy=False).items()
              if k in ("minutes", "samples", "wall_s", "pole_error_percent", "zero_error_percent")} | {"seed": s}
             for s in (0, 1, 2)]
    return _stamp("services.identification.bench: bench_identification(10, seed) for seeds 0-2, "
                  "covariance_check(20), scaling((1, 10, 60))",
                  {"seeds": seeds, "covariance": covariance_check(runs=20), "scaling": scaling((1, 10, 60))}, load)


def refresh_simulate(shared: Path) -> dict:
    livic = str(_livic(shared))
    forms = []
    for label, delay, scheme in (("Pade, monolithic", "pade", "monolithic"),
                                 ("exact delay, monolithic", "exact", "monolithic"),
                                 ("exact delay, cosim", "exact", "cosim")):
        forms.append({"label": label, "delay": delay, "scheme": scheme,
                      "indicators": _sim(["--track", livic, "--speed", "18", "--assist", "none",
                                          "--delay", delay, "--scheme", scheme])})
    circuit = {law: _sim(["--track", "circuit", "--assist", law, "--remnant", "0.2", "--seed", "1"])
               for law in ("none", "shared_tuned")}
    return _stamp("ecopilot simulate --track LIVIC --speed 18 --assist none --delay D --scheme S; "
                  "ecopilot simulate --track circuit --assist none|shared_tuned --remnant 0.2 --seed 1",
                  {"livic_driver_alone": forms, "circuit_remnant_seed1": circuit})


def refresh_assistance(shared: Path) -> dict:
    livic = str(_livic(shared))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "compare.json"
        _cli("compare", "--track", livic, "--json", str(out), "--plots", str(REPO / "docs" / "figures"))
        data = json.loads(out.read_text())
    data["track"] = "livic_satory.csv"
    return _stamp("ecopilot compare --track ../shared/data/tracks/livic_satory.csv "
                  "--json docs/results/assistance_compare.json --plots docs/figures", data)


def _bench(*args: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        _cli("bench", *args, "--json", str(out))
        return json.loads(out.read_text())


def refresh_bench(shared: Path) -> dict:
    load = _load()
    return _stamp("ecopilot bench --json out/bench.json", _bench(), load)


def refresh_bench_rt(shared: Path) -> dict:
    load = _load()
    data = _bench("--rt-priority", "20", "--only", "bench_loop", "bench_lockstep")
    return _stamp("ecopilot bench --rt-priority 20 --only bench_loop bench_lockstep --json out/bench_rt.json", data, load)


def refresh_bench_faults(shared: Path) -> dict:
    load = _load()
    return _stamp("ecopilot bench --only bench_faults --json out/bench_faults.json", _bench("--only", "bench_faults"), load)


def refresh_bench_lab(shared: Path) -> dict:
    """The lab parts of the bench: the three-host namespace lab and a 30-minute 1 kHz soak."""
    load = _load()
    cmd = "ecopilot bench --only bench_multihost bench_soak --soak 30 --json out/bench_lab.json"
    return _stamp(cmd, _bench(*cmd.split()[2:-2]), load)


def refresh_demo(shared: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        _cli("demo", "--out", tmp)
        data = json.loads((Path(tmp) / "summary.json").read_text())
    data.pop("recording", None)   # a path in a temporary directory
    return _stamp("ecopilot demo --out out/demo", data)


def refresh_tuning(shared: Path) -> dict:
    """``ecopilot tune`` on the committed spec: it writes the result JSON itself, and the shipped
    schedules, table and figures (resumes from ``out/tune_studies``)."""
    t = "docs/results/tuning"
    _cli("tune", f"{t}/spec.toml", "--json", f"{t}/result.json", "--schedules", "services/assistance/schedules",
         "--storage", "out/tune_studies", "--table", f"{t}/table.md", "--plots", t, timeout=7200.0)
    return json.loads((REPO / t / "result.json").read_text())


STUDY_SEQUENCE = (
    "ecopilot study simulate --plan deploy/plans/example.toml --participants 12 --out out/study --trial-duration 60",
    "ecopilot study index out/study --db out/study/study.duckdb",
    "ecopilot study identify --db out/study/study.duckdb --orders 2-4 --jobs 2",
    "ecopilot study report --db out/study/study.duckdb --out out/study/report.html "
    "--manifest out/study/virtual_study.json --json out/study/report.json",
)


def refresh_study(shared: Path) -> dict:
    """The README's virtual study, end to end (:data:`STUDY_SEQUENCE`), each command timed."""
    load = _load()
    steps = []
    with tempfile.TemporaryDirectory() as tmp:
        for cmd in STUDY_SEQUENCE:
            args = cmd.replace("out/study", tmp).split()[1:]
            t0 = _dt.datetime.now()
            _cli(*args, timeout=7200.0)
            steps.append({"command": cmd, "wall_s": (_dt.datetime.now() - t0).total_seconds()})
        report = json.loads((Path(tmp) / "report.json").read_text())
    return _stamp(" && ".join(STUDY_SEQUENCE), {"steps": steps, "report": report}, load)


def refresh_study_bench(shared: Path) -> dict:
    load = _load()
    return _stamp("ecopilot bench --only bench_study --json out/bench_study.json", _bench("--only", "bench_study"), load)


#: part name -> (JSON file under docs/results, refresher, rough wall time)
PARTS: dict[str, tuple[str, Callable[[Path], dict], str]] = {
    "ident_orders": ("ident_orders.json", refresh_ident_orders, "1-2 min"),
    "ident_second": ("ident_second.json", refresh_ident_second, "1 min"),
    "ident_bench": ("ident_bench.json", refresh_ident_bench, "1 min"),
    "ident_assisted": ("ident_assisted.json", refresh_ident_assisted, "30 s"),
    "simulate": ("simulate.json", refresh_simulate, "1 min"),
    "assistance": ("assistance_compare.json", refresh_assistance, "3-5 min"),
    "bench": ("bench.json", refresh_bench, "6-10 min"),
    "bench_rt": ("bench_rt.json", refresh_bench_rt, "2-3 min"),
    "bench_faults": ("bench_faults.json", refresh_bench_faults, "3-5 min"),
    "bench_lab": ("bench_lab.json", refresh_bench_lab, "32-35 min"),
    "demo": ("demo_summary.json", refresh_demo, "1 min"),
    "tuning": ("tuning/result.json", refresh_tuning, "10-25 min"),
    "study": ("study/virtual_study_12.json", refresh_study, "10-25 min"),
    "study_bench": ("study/bench_study.json", refresh_study_bench, "3-5 min"),
}


def load(part: str, root: Path = REPO) -> dict:
    """The committed JSON of ``part`` (``InputError`` naming the file when it is missing or unreadable)."""
    path = root / "docs" / "results" / PARTS[part][0]
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: missing; run `ecopilot results render --refresh {part}`") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None


def refresh(part: str, shared: Path, root: Path = REPO) -> Path:
    """Re-run ``part`` and write its JSON under ``root/docs/results``; returns the path."""
    if part not in PARTS:
        raise InputError(f"--refresh: unknown part {part!r}; known: {', '.join(PARTS)}")
    name, fn, _ = PARTS[part]
    data = fn(shared)
    path = root / "docs" / "results" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(data), indent=1) + "\n")
    return path
