"""Personal assistance: the shared controller designed from one participant's identified model.

``ecopilot study design --participant P07 --from practice`` takes that participant's identified
models of the trials of a condition (``practice``: the practice trials; any condition name
works), keeps the best one (highest mean validation FIT among the accepted identifications),
and designs the shared controller with it as the trajectory generator (the preset
``nominal_tuned`` with ``generator = "model"``): the feedforward torque and the references are
then the participant's own. The gain is re-verified independently
(:func:`services.assistance.synthesis.verify`: closed loop rebuilt with python-control,
stability and the input modulus margin Mm_i >= ``mm_min``) before the gains file is accepted
(written to ``<study>/personal/<participant>.gains.json``, with a ``personal`` section naming the
model, the recording and the verification).

A plan names it for the later conditions of each participant with ``gains = "personal"`` in a
``[[condition]]`` table (the file ``<recordings>/personal/<participant>.gains.json``). The rule
(where the file is, that it must be accepted) belongs to the session room
(:func:`services.session.conditions.personal_design`), which resolves it before START_TRIAL
without importing this room; this module writes where that rule says and
:func:`resolve_condition` (the virtual study's view of a condition: assistance on/off, law,
alpha, gains file, torque cap) calls the same rule.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..session.conditions import PERSONAL, personal_design, personal_gains_path  # noqa: F401 (the session's rule)

PRESET = Path(__file__).resolve().parents[1] / "assistance" / "presets" / "nominal_tuned.toml"
SETTINGS = ("one_size", "personal")


def resolve_condition(cond, participant: str, study_dir: str | Path = ".") -> dict[str, Any]:
    """Effective settings of plan condition ``cond`` for ``participant``.

    Returns ``{"assistance", "law", "alpha", "gains_file", "torque_cap", "assistance_setting"}``;
    ``gains_file`` is the participant's accepted personal gains file when the condition says
    ``gains = "personal"`` (InputError naming the file when it is missing or was not
    accepted), else None (one-size ``shared_tuned``).
    """
    st = cond.settings   # services.session.conditions.ConditionSettings
    setting = "personal" if st.gains == PERSONAL else "one_size"
    cap = st.torque_cap if st.torque_cap is not None else 10.0
    params = {"law": st.law} if st.law else {}
    out = {"assistance": bool(cond.assistance), "law": str(params.get("law", "shared_tuned")) if cond.assistance
           else "none", "alpha": float(cond.sharing), "gains_file": None, "torque_cap": float(cap),
           "assistance_setting": setting if cond.assistance else "off"}
    if cond.assistance and setting == "personal":
        p, _sec = personal_design(study_dir, participant, f"condition {cond.name}")
        out["gains_file"] = str(p)
        out["law"] = "shared"
    return out


def design_personal(con, participant: str, source: str = "practice", study_dir: str | Path = ".",
                    out: str | Path | None = None, mm_min: float | None = None) -> dict:
    """Design, verify and write the participant's personal gains file; returns its report.

    ``con`` is the catalogue's DuckDB connection (:mod:`services.study.catalog`).
    """
    from ..assistance.design import DesignSpec, run_design
    from ..assistance.generator import OUTPUTS as GENERATOR_OUTPUTS
    from ..assistance.synthesis import verify
    from ..driver.params import NOMINAL
    from ..identification.modelfile import load_model

    known = [r[0] for r in con.execute("SELECT DISTINCT participant FROM recordings WHERE participant IS NOT NULL "
                                       "ORDER BY participant").fetchall()]
    if participant not in known:
        raise InputError(f"--participant {participant}: not in the study (no recording of {participant} in the "
                         f"catalogue); known: {', '.join(known) if known else 'none (run `ecopilot study index` first)'}")
    where = "practice" if source == "practice" else "condition"
    sql = ("SELECT r.path, i.model_path, i.mean_fit, i.order_used FROM identifications i JOIN recordings r "
           "ON r.sha256 = i.sha256 WHERE r.participant = ? AND i.status = 'ok' AND r.status = 'ok' AND "
           + ("r.practice" if where == "practice" else "r.condition = ?") + " ORDER BY i.mean_fit DESC")
    args = [participant] if where == "practice" else [participant, source]
    rows = con.execute(sql, args).fetchall()
    if not rows:
        raise InputError(f"--participant {participant}: no accepted identification of a {source!r} trial in the "
                         "catalogue (run `ecopilot study index` and `ecopilot study identify` first)")
    rec_path, model_path, fit, order = rows[0]
    model = load_model(model_path)
    missing = [o for o in GENERATOR_OUTPUTS if o not in model.outputs]
    spec = DesignSpec.from_toml(PRESET).replace(generator="model", model=str(model_path), consistent=bool(missing))
    if mm_min is not None:
        spec = spec.replace(mm_min=float(mm_min))
    design = run_design(spec, dp=NOMINAL)
    ver = verify(design.plant, design.K)
    accepted = bool(ver.stable and ver.input_modulus_margin >= spec.mm_min * (1 - 1e-6))
    doc = design.gains_dict()
    doc["personal"] = {"participant": participant, "from": source, "model": str(model_path),
                       "recording": rec_path, "model_order": order, "model_mean_fit_percent": fit,
                       "verification": {"stable": ver.stable, "input_modulus_margin": ver.input_modulus_margin,
                                        "mm_min": spec.mm_min, "h2_norm": ver.h2_norm,
                                        "spectral_abscissa": ver.spectral_abscissa},
                       "accepted": accepted}
    p = Path(out) if out else personal_gains_path(study_dir, participant)
    if accepted:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        tmp.replace(p)
        con.execute("DELETE FROM personal_designs WHERE participant = ?", [participant])
        con.execute("INSERT INTO personal_designs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [participant, source, str(p), str(model_path), rec_path, bool(ver.stable),
                     float(ver.input_modulus_margin), [float(k) for k in design.K], accepted])
    return {"participant": participant, "gains_file": str(p) if accepted else None, **doc["personal"],
            "K": [float(k) for k in design.K]}
