"""Condition settings (pure core): what a plan's ``[[condition]]`` asks of the assistance.

A condition table of a plan (``deploy/plans/*.toml``) takes exactly these keys::

    [[condition]]
    name = "shared50"
    assistance = true         # false: the assistance publishes exactly 0.0 N m in the trial
    sharing = 0.5             # sharing level in [0, 1]
    # optional, each changes the law the assistance runs for this condition:
    law = "shared_tuned"      # a registered law (default: the profile's run.law)
    alpha_ant = 0.5           # law option, feedforward share in [0, 1]
    alpha_comp = 0.5          # law option, compensatory sharing of the design in [0, 1]
    gains = "gains.json"      # gains file / gain schedule (ecopilot design --gains / schedule),
                              # or "personal": each participant's own design (below)
    # optional limits:
    torque_cap = 2.0          # N m, at most the profile's run.torque_cap
    torque_scale = 0.5        # factor on the law's torque in [0, 1]

How the sharing level sets the authority (:attr:`ConditionSettings.scale`):

* no ``law``/``alpha_ant``/``alpha_comp``/``gains``: the profile's law is the full-authority
  law (sharing 1) and its torque is multiplied by ``torque_scale`` (default: ``sharing``);
* with any of them: the assistance rebuilds the law with these options (the law's own alpha
  settings carry the sharing) and ``torque_scale`` defaults to 1;
* ``assistance = false``: scale 0, the assistance publishes exactly 0.0.

Personal assistance: ``gains = "personal"`` names, for each participant, the accepted gains file
``<study>/personal/<participant>.gains.json`` that ``ecopilot study design --participant P07``
writes from that participant's own identified model (the study directory is the recordings
directory unless ``ecopilot session --study`` says otherwise). This room owns the rule (the
study room writes where :func:`personal_gains_path` says, the session resolves it with
:meth:`ConditionSettings.resolved`, without importing the study room): the file must exist and
say ``personal.accepted = true`` (else an InputError naming the participant, the condition and
the command to run); the law is ``shared`` unless the condition names one, and ``alpha_ant``
defaults to the sharing level (as the virtual study runs it).

:func:`parse_condition` validates a table (an unknown or misspelt key is an error naming it and
the valid ones); :meth:`ConditionSettings.to_message` / :func:`from_message` convert to and from
``SessionControl.ConditionSettings`` (START_TRIAL carries the resolved scale).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError

#: keys of a ``[[condition]]`` table
CONDITION_KEYS = ("name", "assistance", "sharing", "law", "alpha_ant", "alpha_comp", "gains", "torque_cap",
                  "torque_scale")
_LAW = re.compile(r"^[A-Za-z0-9_-]+$")
#: the ``gains`` value that names each participant's own accepted personal design
PERSONAL = "personal"
#: folder of the personal designs in a study (recordings) directory
PERSONAL_DIR = "personal"


def personal_gains_path(study_dir: str | Path, participant: str) -> Path:
    """``<study_dir>/personal/<participant>.gains.json`` (the participant checked as a pseudonym)."""
    if not isinstance(participant, str) or not _LAW.match(participant):
        raise InputError(f"participant {participant!r} must be a pseudonym of letters, digits, '_' or '-' (e.g. P07)")
    return Path(study_dir) / PERSONAL_DIR / f"{participant}.gains.json"


def personal_design(study_dir: str | Path, participant: str, where: str = "condition") -> tuple[Path, dict]:
    """The participant's accepted personal gains file and its ``personal`` section (provenance).

    Raises
    ------
    InputError
        One line naming the participant, ``where`` (the condition) and what to run when the file is
        missing, unreadable or was not accepted by the verification.
    """
    import json

    p = personal_gains_path(study_dir, participant)
    run = (f"run `ecopilot study design --db <study>.duckdb --participant {participant} --from practice` "
           f"on {participant}'s identified practice trials")
    if not p.is_file():
        raise InputError(f"participant {participant}, {where}: gains = 'personal' but {participant} has no personal "
                         f"design {str(p)!r} ({run})")
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"participant {participant}, {where}: personal design {str(p)!r} unreadable: "
                         f"{str(exc).splitlines()[0]} ({run})") from None
    sec = doc.get("personal") if isinstance(doc, dict) else None
    if not isinstance(sec, dict) or sec.get("accepted") is not True:
        raise InputError(f"participant {participant}, {where}: personal design {str(p)!r} was not accepted by the "
                         f"verification ({run})")
    return p, sec


@dataclass(frozen=True)
class ConditionSettings:
    """Effective settings of one condition (see module doc).

    Attributes
    ----------
    assistance : bool
        Assistance on.
    sharing : float
        Sharing level in [0, 1] [-].
    law : str
        Registered law name, "" = the profile's.
    alpha_ant, alpha_comp : float or None
        Law options in [0, 1] [-], None = the law's own.
    gains : str
        Gains file or schedule path, "" = none; ``gains_sha256`` its digest (hex) once resolved.
    torque_cap : float or None
        [N m], None = the profile's.
    torque_scale : float or None
        Factor in [0, 1] on the law's torque; None = the default rule (:attr:`scale`).
    """

    assistance: bool = True
    sharing: float = 1.0
    law: str = ""
    alpha_ant: float | None = None
    alpha_comp: float | None = None
    gains: str = ""
    gains_sha256: str = ""
    torque_cap: float | None = None
    torque_scale: float | None = None

    @property
    def personal(self) -> bool:
        """True when ``gains`` names the participant's personal design (not resolved yet)."""
        return self.gains == PERSONAL

    @property
    def rebuilds_law(self) -> bool:
        """True when the condition changes the law (law, alpha settings or gains)."""
        return self.assistance and (bool(self.law) or bool(self.gains) or self.alpha_ant is not None
                                    or self.alpha_comp is not None)

    @property
    def scale(self) -> float:
        """Factor in [0, 1] on the law's torque: 0 without assistance, else ``torque_scale``,
        else 1 when the law is rebuilt, else ``sharing``."""
        if not self.assistance:
            return 0.0
        if self.torque_scale is not None:
            return float(self.torque_scale)
        return 1.0 if self.rebuilds_law else float(self.sharing)

    def law_key(self) -> tuple:
        """Identity of the law this condition runs (``()`` = the profile's law)."""
        if not self.rebuilds_law:
            return ()
        return (self.law, self.alpha_ant, self.alpha_comp, self.gains)

    def law_options(self) -> dict[str, Any]:
        """Options passed to the law factory on top of the profile's ``law_options``."""
        out: dict[str, Any] = {}
        if self.alpha_ant is not None:
            out["alpha_ant"] = float(self.alpha_ant)
        if self.alpha_comp is not None:
            out["alpha_comp"] = float(self.alpha_comp)
        if self.gains:
            out["gains"] = self.gains
        return out

    def resolved(self, base: Path | None = None, *, participant: str | None = None,
                 study_dir: str | Path | None = None, where: str = "condition") -> "ConditionSettings":
        """With ``gains`` made an absolute existing path (tried as given, then under ``base``)
        and its SHA-256, and ``torque_scale`` set to :attr:`scale`.

        ``gains = "personal"`` becomes ``participant``'s accepted personal design under
        ``study_dir`` (:func:`personal_design`; law ``shared`` and ``alpha_ant = sharing``
        unless the condition gives them); InputError without a participant or study directory.
        """
        gains, sha = self.gains, self.gains_sha256
        law, alpha_ant = self.law, self.alpha_ant
        if self.personal and self.assistance:
            if participant is None or study_dir is None:
                raise InputError(f"{where}: gains = 'personal' is resolved per participant (a session or a study "
                                 "names one)")
            p, _sec = personal_design(study_dir, participant, where)
            gains = str(p.resolve())
            law = law or "shared"
            alpha_ant = self.sharing if alpha_ant is None else alpha_ant
        if gains:
            p = Path(gains)
            cands = [p] if p.is_absolute() else [p, *( [Path(base) / p] if base is not None else [])]
            found = next((c for c in cands if c.is_file()), None)
            if found is None:
                raise InputError(f"condition gains = {gains!r}: file not found"
                                 + (f" (also looked in {str(base)!r})" if base is not None else ""))
            gains = str(found.resolve())
            sha = hashlib.sha256(found.read_bytes()).hexdigest()
        out = ConditionSettings(self.assistance, self.sharing, law, alpha_ant, self.alpha_comp, gains, sha,
                                self.torque_cap, self.torque_scale)
        return ConditionSettings(out.assistance, out.sharing, out.law, out.alpha_ant, out.alpha_comp, out.gains,
                                 out.gains_sha256, out.torque_cap, out.scale)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["scale"] = self.scale
        return d

    def describe(self) -> str:
        """One line for the console."""
        if not self.assistance:
            return "assistance off (0 N m)"
        parts = [f"sharing {self.sharing:g}", f"torque scale {self.scale:g}"]
        if self.law:
            parts.append(f"law {self.law}")
        for k in ("alpha_ant", "alpha_comp", "torque_cap"):
            v = getattr(self, k)
            if v is not None:
                parts.append(f"{k} {v:g}")
        if self.gains:
            parts.append(f"gains {Path(self.gains).name}")
        return "assistance on, " + ", ".join(parts)

    def to_message(self, msg=None):
        """Fill (or create) a ``SessionControl.ConditionSettings`` with the resolved scale."""
        from schemas import session_pb2

        m = msg if msg is not None else session_pb2.SessionControl.ConditionSettings()
        m.assistance = bool(self.assistance)
        m.sharing = float(self.sharing)
        m.law = self.law
        for k in ("alpha_ant", "alpha_comp", "torque_cap"):
            v = getattr(self, k)
            if v is None:
                m.ClearField(k)
            else:
                setattr(m, k, float(v))
        m.gains = self.gains
        m.gains_sha256 = self.gains_sha256
        m.torque_scale = self.scale
        return m


def from_message(m) -> ConditionSettings:
    """:class:`ConditionSettings` from a ``SessionControl.ConditionSettings``, validated
    (InputError naming the field and value)."""
    def opt(k):
        return getattr(m, k) if m.HasField(k) else None

    table = {"assistance": bool(m.assistance), "sharing": float(m.sharing), "torque_scale": float(m.torque_scale)}
    for k in ("alpha_ant", "alpha_comp", "torque_cap"):
        if opt(k) is not None:
            table[k] = opt(k)
    if m.law:
        table["law"] = m.law
    if m.gains:
        table["gains"] = m.gains
    c = parse_condition(table, "START_TRIAL settings")
    return ConditionSettings(c.assistance, c.sharing, c.law, c.alpha_ant, c.alpha_comp, c.gains, m.gains_sha256,
                             c.torque_cap, c.torque_scale)


def _unit(where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
        raise InputError(f"{where}: {key} = {v!r} must be a number in [0, 1]")
    return float(v)


def parse_condition(table: dict[str, Any], where: str = "condition") -> ConditionSettings:
    """Validate a condition table (keys :data:`CONDITION_KEYS`, ``name`` is not checked here).

    Raises
    ------
    InputError
        Naming an unknown key (and the valid ones) or a bad field and its value.
    """
    if not isinstance(table, dict):
        raise InputError(f"{where}: must be a table, got {table!r}")
    unknown = sorted(set(table) - set(CONDITION_KEYS))
    if unknown:
        raise InputError(f"{where}: unknown condition setting(s) {', '.join(map(repr, unknown))}; valid: "
                         f"{', '.join(CONDITION_KEYS)}")
    assist = table.get("assistance", True)
    if not isinstance(assist, bool):
        raise InputError(f"{where}: assistance = {assist!r} must be true or false")
    sharing = _unit(where, "sharing", table.get("sharing", 1.0 if assist else 0.0))
    law = table.get("law", "")
    if not isinstance(law, str) or (law and not _LAW.match(law)):
        raise InputError(f"{where}: law = {law!r} must be a registered law name")
    gains = table.get("gains", "")
    if not isinstance(gains, str):
        raise InputError(f"{where}: gains = {gains!r} must be a file path or 'personal'")
    alpha = {k: (_unit(where, k, table[k]) if k in table else None) for k in ("alpha_ant", "alpha_comp")}
    cap = table.get("torque_cap")
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, (int, float)) or not math.isfinite(cap)
                            or cap <= 0):
        raise InputError(f"{where}: torque_cap = {cap!r} must be a number > 0 [N m]")
    scale = _unit(where, "torque_scale", table["torque_scale"]) if "torque_scale" in table else None
    if not assist:
        if sharing != 0.0:
            raise InputError(f"{where}: sharing = {sharing} with assistance = false")
        extra = [k for k in ("law", "gains", "alpha_ant", "alpha_comp") if table.get(k) not in (None, "")]
        if scale:
            extra.append("torque_scale")
        if extra:
            raise InputError(f"{where}: {', '.join(extra)} given with assistance = false (no assistance to set)")
    out = ConditionSettings(assist, sharing, law, alpha["alpha_ant"], alpha["alpha_comp"], gains, "",
                            float(cap) if cap is not None else None, scale)
    if law:    # the law and the options the condition gives it (the profile's law: checked by the session)
        from ..laws import check_law, parse_law_options

        parse_law_options(check_law(law, f"{where}: law"), out.law_options(), where)
    return out


__all__ = ["CONDITION_KEYS", "PERSONAL", "PERSONAL_DIR", "ConditionSettings", "from_message", "parse_condition",
           "personal_design", "personal_gains_path"]
