"""``ecopilot study identify`` reads a trial as ``ecopilot identify --trial`` reads it (one reader:
:func:`services.identification.recording.read_recording`): an assisted trial is fitted with the
applied assistance torque as a second input, with the same safety exclusions, gap rules and
1 kHz decimation, and gives the same model.

The recording: an assisted closed loop (the one-size shared law at 50 %) at 1 kHz, written as a
real-time session's recorder receives it (receive jitter, a 30 ms gap, the ``session`` metadata
record), with a stale assistance faded to 0 for 1 s (``STALE_INPUT`` .. ``RESUMED``: on the
assistance torque alone), a rate-limit instant that left the applied torque at the request, and
an emergency stop 40..42 s (driver torque garbage inside: excluded in every mode).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from test_identification_realtime import Artefacts, write_recording

from services.cli import main as cli_main

STARTS = "2"
# marker lab (make test-lab): a 70 s trial at 1 kHz identified four times takes 2-3 minutes on this
# 2-core machine, which the CI budget (15 minutes) has no room for
pytestmark = pytest.mark.lab


@pytest.fixture(scope="module")
def assisted(tmp_path_factory):
    """The assisted 1 kHz trial in a study folder of its own, indexed: ``(db, recording)``."""
    from services.assistance.laws import make_law
    from services.driver.params import NOMINAL
    from services.road.tracks import builtin_track
    from services.simulation.core import Scenario, simulate
    from services.study.catalog import index

    import services.assistance.laws  # noqa: F401  (registers the laws)

    law = make_law("shared_tuned", alpha_ant=0.5, alpha_comp=0.5, driver=NOMINAL, speed=18.0)
    sig = simulate(Scenario(track=builtin_track("circuit"), speed=18.0, dt=0.001, duration=70.0, delay="exact",
                            scheme="cosim", remnant_rms=0.2, seed=3, assist=law)).signals
    t = sig["t"]
    applied = np.asarray(sig["assist_torque"], float).copy()
    requested = np.asarray(sig["assist_command"], float)
    applied[(t >= 30.0) & (t < 31.0)] = 0.0             # the supervisor faded a stale assistance
    art = Artefacts(start_trial=5.0, stop_trial=65.0, dropped=[(20.0, 20.03)], estop=(40.0, 42.0),
                    stale=(30.0, 31.0), applied=applied, requested=requested, instants=[(50.0, "RATE_LIMIT")],
                    condition="shared50")
    base = tmp_path_factory.mktemp("assist")
    rec = write_recording(base / "study" / "P01" / "2026-12-15_P01_shared50_t03.mcap", sig, art,
                          metadata={"participant": "P01", "condition": "shared50", "trial": 3, "rig": "rt"})
    db = base / "study.duckdb"
    assert index(base / "study", db)["by_status"] == {"ok": 1}
    return db, rec


def _study_model(db, order: str):
    from services.identification.modelfile import load_model
    from services.study.catalog import connect

    con = connect(db)
    status, reason, q, path = con.execute("SELECT status, reason, quality_json, model_path FROM identifications "
                                          "WHERE orders = ?", [order]).fetchone()
    con.close()
    assert status == "ok", (status, reason)
    return load_model(path), json.loads(q)


@pytest.mark.parametrize("assist, order", [("auto", "4"), ("ignore", "2")])
def test_study_identify_gives_the_model_of_ecopilot_identify_trial(assisted, tmp_path, assist, order, capsys):
    """Same inputs, same coefficients, same exclusions and segments as ``ecopilot identify --trial``
    on the same file; ``auto`` fits the assisted trial with the assistance torque as an input,
    ``ignore`` from the curvature alone (the assistance's interventions then excluded: 3 segments,
    which ``identify``'s coherence gate refuses, hence ``--force``; the study has its own gates; and
    order 2: at order 4 the curvature alone puts a pole beyond Nyquist, the study rejects it)."""
    from services.identification.modelfile import load_model

    db, rec = assisted
    mode = [] if assist == "auto" else ["--assist-torque", assist]     # auto: the default
    assert cli_main(["study", "identify", "--db", str(db), "--orders", order, "--starts", STARTS, *mode,
                     "--quiet"]) == 0
    study, q = _study_model(db, order)
    assert cli_main(["identify", str(rec), "--trial", "--order", order, "--starts", STARTS, "--assist-torque", assist,
                     "--model", str(tmp_path / "ref.model.json"), "--json", str(tmp_path / "ref.json"),
                     "--quiet"] + (["--force"] if assist == "ignore" else [])) == 0
    capsys.readouterr()
    ref = load_model(tmp_path / "ref.model.json")
    want = ("assist_torque",) if assist == "auto" else ()
    assert ref.extra_inputs == want and study.extra_inputs == want, (ref.extra_inputs, study.extra_inputs)
    assert study.dt == pytest.approx(0.01) and study.info["samples"] == ref.info["samples"]
    np.testing.assert_allclose(study.denominator, ref.denominator, rtol=1e-6)
    np.testing.assert_allclose(study.all_coeffs(), ref.all_coeffs(), rtol=1e-6,
                               atol=1e-9 * np.abs(ref.all_coeffs()).max())
    sw, rw = study.provenance["window"], ref.provenance["window"]
    assert sw["excluded"] == rw["excluded"] and sw["segments_s"] == rw["segments_s"], (sw, rw)
    kinds = sorted(e["kind"] for e in rw["excluded"])
    # auto: only the emergency stop (the stale fade and the limit are in the input); ignore: the fade too
    assert kinds == (["EMERGENCY_STOP"] if assist == "auto" else ["EMERGENCY_STOP", "LIMITED", "STALE_INPUT"]), kinds
    assert q["assist_torque"] == assist and q["inputs"] == list(want) and q["excluded"] == kinds, q
    assert q["segments"] == len(rw["segments_s"])
    if assist == "ignore":   # resumable per --assist-torque: the same choice skipped, another one fitted again
        from services.study.batch import identify_catalogue

        assert identify_catalogue(db, orders=order, starts=int(STARTS), assist="ignore")["identified"] == 0
        assert identify_catalogue(db, orders=order, starts=int(STARTS))["identified"] == 1
        assert _study_model(db, order)[1]["assist_torque"] == "auto"


def test_study_assist_torque_bad_value_is_one_line(assisted, capsys):
    db, rec = assisted
    for argv in (["study", "identify", "--db", str(db), "--assist-torque", "maybe"],
                 ["identify", str(rec), "--assist-torque", "maybe"]):
        rc = cli_main(argv)
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1, err
        assert "--assist-torque" in err and "'maybe'" in err and "auto, input, ignore" in err, err
