"""Versioned JSON model file of an identified feedforward model.

Layout (``kind = "ecopilot.feedforward"``, ``schema_version = 1``)::

    {
      "kind": "ecopilot.feedforward", "schema_version": 1,
      "input": "curvature", "outputs": [names...], "order": n, "sample_time": dt [s],
      "extra_inputs": {input: {"numerators": {name: [...]}, "section_coefficients": {name: [...]}}} | null,
                                                             # further inputs (assist_torque) of a MISO fit
      "denominator": [1, a_1, ..., a_n],                    # highest power first, s-domain
      "numerators": {name: [b_0, ..., b_(n-1)]},             # highest power first (degree n-1)
      "sections": [[a1, a2] | [c], ...],                     # the same denominator as factors
      "section_coefficients": {name: [...]},                 # numerators in the parallel basis
      "covariance": {"parameters": [...], "matrix": [[...]], "method": "newey-west", "lag": L} | null,
      "covariance_naive": [[...]] | null,
      "fit_percent": {name: FIT}, "fit_on": "validation" | "identification",
      "sigma": {name: residual rms}, "provenance": {"source", "sha256", "t_start", "t_end", ...},
      "identification": {settings and diagnostics}
    }

``sections``/``section_coefficients`` are optional on load (derived from the denominator's
roots when absent); when present they must agree with ``denominator``/``numerators``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .oe import OEModel, coeffs_from_numerators, denominator, numerators_from_coeffs, sections_from_denominator

KIND = "ecopilot.feedforward"
SCHEMA_VERSION = 1


class ModelFileError(InputError):
    """A model file that cannot be read; the message names the file, the key and the value."""


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, complex):
        return [x.real, x.imag]
    return x


def model_to_dict(model: OEModel) -> dict:
    """The JSON document of :data:`SCHEMA_VERSION` for ``model``."""
    nums = model.numerators
    cov = None
    if model.cov is not None:
        cov = {"parameters": model.param_names(), "matrix": model.cov,
               "method": "newey-west (Bartlett) sandwich", "lag": model.info.get("nw_lag")}
    extra = None
    if model.extra_inputs:
        n = model.order
        extra = {k: {"numerators": {o: model.input_numerators(k)[i] for i, o in enumerate(model.outputs)},
                     "section_coefficients": {o: np.asarray(model.extra_coeffs)[i, j * n:(j + 1) * n]
                                              for i, o in enumerate(model.outputs)}}
                 for j, k in enumerate(model.extra_inputs)}
    return _jsonable({
        "kind": KIND,
        "schema_version": SCHEMA_VERSION,
        "input": "curvature",
        "extra_inputs": extra,
        "outputs": list(model.outputs),
        "order": model.order,
        "sample_time": model.dt,
        "denominator": model.denominator,
        "numerators": {o: nums[i] for i, o in enumerate(model.outputs)},
        "sections": [list(s) for s in model.sections],
        "section_coefficients": {o: model.coeffs[i] for i, o in enumerate(model.outputs)},
        "covariance": cov,
        "covariance_naive": model.cov_naive,
        "fit_percent": model.fit,
        "fit_identification_percent": model.fit_identification,
        "fit_on": model.info.get("fit_on"),
        "sigma": model.sigma,
        "provenance": model.provenance,
        "identification": model.info,
    })


def save_model(model: OEModel, path: str | Path) -> Path:
    """Write ``model`` as JSON to ``path`` (parents created); returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(model_to_dict(model), indent=1))
    tmp.replace(p)
    return p


def _vector(doc: dict, key: str, where: str, length: int | None = None) -> np.ndarray:
    if key not in doc:
        raise ModelFileError(f"{where}: missing key {key!r}")
    try:
        v = np.asarray(doc[key], float)
    except (TypeError, ValueError):
        raise ModelFileError(f"{where}: {key} must be a list of numbers, got {doc[key]!r:.80}") from None
    if v.ndim != 1 or (length is not None and v.size != length):
        raise ModelFileError(f"{where}: {key} must be a list of {length} numbers, got {doc[key]!r:.80}")
    if not np.all(np.isfinite(v)):
        raise ModelFileError(f"{where}: {key} has a non-finite value: {doc[key]!r:.80}")
    return v


def model_from_dict(doc: Any, where: str = "model") -> OEModel:
    """Build an :class:`OEModel` from a parsed model document (checks kind and version)."""
    if not isinstance(doc, dict):
        raise ModelFileError(f"{where}: expected a JSON object, got {type(doc).__name__}")
    kind = doc.get("kind")
    if kind != KIND:
        raise ModelFileError(f"{where}: kind is {kind!r}, expected {KIND!r} (not a feedforward model file)")
    ver = doc.get("schema_version")
    if not isinstance(ver, int) or isinstance(ver, bool):
        raise ModelFileError(f"{where}: schema_version must be an integer, got {ver!r}")
    if ver != SCHEMA_VERSION:
        newer = " (written by a newer ecopilot)" if ver > SCHEMA_VERSION else ""
        raise ModelFileError(f"{where}: schema_version {ver} is not supported{newer}; this version reads {SCHEMA_VERSION}")
    outputs = doc.get("outputs")
    if not isinstance(outputs, list) or not outputs or not all(isinstance(o, str) for o in outputs):
        raise ModelFileError(f"{where}: outputs must be a non-empty list of names, got {outputs!r:.80}")
    den = _vector(doc, "denominator", where)
    n = den.size - 1
    if not 1 <= n <= 6 or den[0] != 1.0:
        raise ModelFileError(f"{where}: denominator must be monic (leading 1) of order 1..6, got {doc['denominator']!r:.80}")
    if doc.get("order", n) != n:
        raise ModelFileError(f"{where}: order {doc.get('order')!r} does not match the denominator (order {n})")
    dt = doc.get("sample_time")
    if not isinstance(dt, (int, float)) or not (dt > 0 and math.isfinite(dt)):
        raise ModelFileError(f"{where}: sample_time must be a number > 0, got {dt!r}")
    nums_doc = doc.get("numerators")
    if not isinstance(nums_doc, dict):
        raise ModelFileError(f"{where}: numerators must be an object name -> list, got {nums_doc!r:.80}")
    nums = []
    for o in outputs:
        if o not in nums_doc:
            raise ModelFileError(f"{where}: numerators has no entry for output {o!r}")
        nums.append(_vector(nums_doc, o, f"{where}: numerators", n))
    nums = np.array(nums)
    if np.any(np.roots(den).real >= 0):
        raise ModelFileError(f"{where}: denominator {list(den)} is not stable (poles {np.roots(den)})")
    if doc.get("sections") is not None:
        try:
            secs = [np.asarray(s, float) for s in doc["sections"]]
        except (TypeError, ValueError):
            raise ModelFileError(f"{where}: sections must be lists of numbers, got {doc['sections']!r:.80}") from None
        if sum(s.size for s in secs) != n or any(s.size not in (1, 2) for s in secs):
            raise ModelFileError(f"{where}: sections {doc['sections']!r:.80} do not make an order-{n} denominator")
        if not np.allclose(denominator(secs), den, rtol=1e-9, atol=1e-12 * np.max(np.abs(den))):
            raise ModelFileError(f"{where}: sections do not multiply to the denominator")
    else:
        secs = sections_from_denominator(den)
    sc = doc.get("section_coefficients")
    if isinstance(sc, dict) and all(o in sc for o in outputs):
        coeffs = np.array([_vector(sc, o, f"{where}: section_coefficients", n) for o in outputs])
        back = numerators_from_coeffs(secs, coeffs)
        if not np.allclose(back, nums, rtol=1e-7, atol=1e-9 * (np.max(np.abs(nums)) + 1e-300)):
            raise ModelFileError(f"{where}: section_coefficients do not match numerators")
    else:
        coeffs = coeffs_from_numerators(secs, nums)
    extra_names, extra_coeffs = (), None
    edoc = doc.get("extra_inputs")
    if edoc is not None:
        if not isinstance(edoc, dict) or not all(isinstance(k, str) for k in edoc):
            raise ModelFileError(f"{where}: extra_inputs must be an object name -> coefficients, got {edoc!r:.80}")
        blocks = []
        for k, e in edoc.items():
            sc_k = e.get("section_coefficients") if isinstance(e, dict) else None
            if not isinstance(sc_k, dict):
                raise ModelFileError(f"{where}: extra_inputs.{k} has no section_coefficients object")
            blocks.append(np.array([_vector(sc_k, o, f"{where}: extra_inputs.{k}.section_coefficients", n)
                                    for o in outputs]))
        extra_names = tuple(edoc)
        extra_coeffs = np.hstack(blocks) if blocks else None
    cov = None
    cdoc = doc.get("covariance")
    P = n + n * len(outputs) * (1 + len(extra_names))
    if cdoc is not None:
        try:
            cov = np.asarray(cdoc["matrix"], float)
        except (TypeError, ValueError, KeyError):
            raise ModelFileError(f"{where}: covariance.matrix must be a {P}x{P} list of lists") from None
        if cov.shape != (P, P):
            raise ModelFileError(f"{where}: covariance.matrix has shape {cov.shape}, expected ({P}, {P})")
    cov_naive = None
    if doc.get("covariance_naive") is not None:
        cov_naive = np.asarray(doc["covariance_naive"], float)
        if cov_naive.shape != (P, P):
            raise ModelFileError(f"{where}: covariance_naive has shape {cov_naive.shape}, expected ({P}, {P})")
    return OEModel(
        outputs=tuple(outputs), sections=secs, coeffs=coeffs, dt=float(dt), cov=cov, cov_naive=cov_naive,
        fit={k: (float(v) if v is not None else float("nan")) for k, v in (doc.get("fit_percent") or {}).items()},
        fit_identification={k: (float(v) if v is not None else float("nan"))
                            for k, v in (doc.get("fit_identification_percent") or {}).items()},
        sigma={k: float(v) for k, v in (doc.get("sigma") or {}).items() if v is not None},
        info=dict(doc.get("identification") or {}), provenance=dict(doc.get("provenance") or {}),
        extra_inputs=extra_names, extra_coeffs=extra_coeffs,
    )


def load_model(path: str | Path) -> OEModel:
    """Read a model file written by :func:`save_model` (or the model of a :func:`model_ref`).

    Raises
    ------
    ModelFileError
        Missing file, invalid JSON, wrong ``kind``, unsupported ``schema_version``, bad fields.
    """
    if str(path) in _MEMORY:
        return _MEMORY[str(path)]
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ModelFileError(f"{p}: cannot read model file ({exc.strerror or exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{p}: line {exc.lineno}: invalid JSON ({exc.msg})") from None
    return model_from_dict(doc, where=str(p))


def transfer_function(model_or_path: OEModel | str | Path, output: str | None = None):
    """python-control ``TransferFunction`` (one output, or all as a SIMO system)."""
    m = model_or_path if isinstance(model_or_path, OEModel) else load_model(model_or_path)
    return m.tf(output)


def state_space(model_or_path: OEModel | str | Path):
    """python-control ``StateSpace`` (parallel block realisation, input ``curvature``)."""
    m = model_or_path if isinstance(model_or_path, OEModel) else load_model(model_or_path)
    return m.ss()


# --- the model as a typed bus message (ident/model) -------------------------------------------

_PROV_TYPED = ("source", "sha256", "t_start", "t_end", "software_version")


def _matrix(msg, a: np.ndarray | None) -> None:
    if a is not None:
        a = np.asarray(a, float)
        msg.rows, msg.cols = a.shape
        msg.values.extend(a.ravel().tolist())


def to_message(model: OEModel, model_id: str = "", version: int = 0, source: str = ""):
    """The :class:`schemas.ident_pb2.IdentifiedModel` carrying ``model`` whole (no file).

    Lossless: :func:`from_message` gives back the same sections, numerator coefficients (parallel
    basis), sample time, covariances, FIT, sigma, initial conditions, provenance and diagnostics
    (the diagnostics as JSON). The denominator, the numerators (highest power of s first) and the
    pole standard deviations are written too, for readers of the recording.

    Parameters
    ----------
    model : the identified model; m outputs, order n. A model with further inputs (the assistance
        torque) is sent as its curvature channel (:meth:`OEModel.curvature_channel`): the
        message is what the assistance swaps in as its generator; the model file keeps them.
    model_id, version : identifier and version of the message.
    source : where the data came from (default ``model.provenance["source"]``).

    Raises
    ------
    ModelFileError
        A non-finite number in the model (named): subscribers drop such messages.
    """
    from schemas import ident_pb2

    model = model.curvature_channel()   # the message is the feedforward generator: curvature in
    msg = ident_pb2.IdentifiedModel(model_id=model_id, version=int(version), input="curvature",
                                    order=model.order, sample_time=float(model.dt), continuous=True,
                                    source=source or str(model.provenance.get("source", "")))
    msg.denominator.extend(np.asarray(model.denominator, float).tolist())
    for s in model.sections:
        msg.sections.add().coefficients.extend(np.asarray(s, float).tolist())
    nums = model.numerators
    ic = None if model.ic is None else np.asarray(model.ic, float)
    msg.has_initial_conditions = ic is not None
    for i, name in enumerate(model.outputs):
        o = msg.outputs.add(name=name)
        o.numerator.extend(np.asarray(nums[i], float).tolist())
        o.section_coefficients.extend(np.asarray(model.coeffs[i], float).tolist())
        if ic is not None:
            o.initial_conditions.extend(ic[i].tolist())
        if name in model.fit:
            o.fit_percent = float(model.fit[name])
        if name in model.fit_identification:
            o.fit_identification_percent = float(model.fit_identification[name])
        if name in model.sigma:
            o.sigma = float(model.sigma[name])
    if all(o in model.fit for o in model.outputs):
        msg.fits.extend(float(model.fit[o]) for o in model.outputs)
    _matrix(msg.covariance, model.cov)
    _matrix(msg.covariance_naive, model.cov_naive)
    msg.pole_sd.extend(model.pole_sd().ravel().tolist())
    pv = msg.provenance
    typed = {k: v for k, v in model.provenance.items() if k in _PROV_TYPED
             and (isinstance(v, str) if k in ("source", "sha256", "software_version")
                  else isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool))}
    for k, v in typed.items():
        setattr(pv, k, v if isinstance(v, str) else float(v))
    extra = {k: v for k, v in model.provenance.items() if k not in typed}
    pv.extra_json = json.dumps(_jsonable(extra)) if extra else ""
    msg.identification_json = json.dumps(_jsonable(model.info)) if model.info else ""
    from ..bus.typed import non_finite_fields

    bad = non_finite_fields(msg)
    if bad:
        raise ModelFileError(f"model {model_id or '?'}: non-finite {', '.join(bad[:4])} (a bus message "
                             "carries finite numbers only)")
    return msg


def _unmatrix(msg, P: int, where: str) -> np.ndarray | None:
    if msg.rows == 0 and msg.cols == 0 and not msg.values:
        return None
    if (msg.rows, msg.cols) != (P, P) or len(msg.values) != P * P:
        raise ModelFileError(f"{where}: has shape ({msg.rows}, {msg.cols}) with {len(msg.values)} values, "
                             f"expected ({P}, {P})")
    return np.asarray(msg.values, float).reshape(P, P)


def _json_object(text: str, where: str) -> dict:
    if not text:
        return {}
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise ModelFileError(f"{where}: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ModelFileError(f"{where}: must be a JSON object, got {text!r:.60}")
    return doc


def from_message(msg, where: str | None = None) -> OEModel:
    """The :class:`OEModel` an ``IdentifiedModel`` message carries (inverse of :func:`to_message`).

    Raises
    ------
    ModelFileError
        A message without a model, or with a bad field (named, with its value).
    """
    where = where or f"ident/model {msg.model_id!r} v{msg.version}"
    if not msg.outputs:
        raise ModelFileError(f"{where}: carries no model (outputs is empty)")
    if not msg.continuous:
        raise ModelFileError(f"{where}: continuous is false; only s-domain models are supported")
    if msg.input not in ("", "curvature"):
        raise ModelFileError(f"{where}: input {msg.input!r} is not 'curvature'")
    dt = msg.sample_time
    if not (dt > 0 and math.isfinite(dt)):
        raise ModelFileError(f"{where}: sample_time must be a number > 0, got {dt!r}")
    secs = [np.asarray(s.coefficients, float) for s in msg.sections]
    n = sum(s.size for s in secs)
    if not secs or any(s.size not in (1, 2) for s in secs) or not 1 <= n <= 6 or msg.order != n:
        raise ModelFileError(f"{where}: sections {[list(s) for s in secs]} do not make an order-{msg.order} "
                             "denominator (order 1..6, factors of 1 or 2 coefficients)")
    if not all(np.all(np.isfinite(s)) for s in secs) or np.any(np.roots(denominator(secs)).real >= 0):
        raise ModelFileError(f"{where}: sections {[list(s) for s in secs]} are not a stable denominator")
    names = tuple(o.name for o in msg.outputs)
    if len(set(names)) != len(names) or not all(names):
        raise ModelFileError(f"{where}: output names must be distinct and non-empty, got {list(names)}")
    coeffs = np.array([np.asarray(o.section_coefficients, float) for o in msg.outputs]
                      if all(len(o.section_coefficients) == n for o in msg.outputs) else [[np.nan]])
    if coeffs.shape != (len(names), n) or not np.all(np.isfinite(coeffs)):
        bad = next(o for o in msg.outputs if len(o.section_coefficients) != n
                   or not np.all(np.isfinite(o.section_coefficients)))
        raise ModelFileError(f"{where}: output {bad.name!r}: section_coefficients must be {n} finite numbers, "
                             f"got {list(bad.section_coefficients)}")
    ic = None
    if msg.has_initial_conditions:
        lens = {len(o.initial_conditions) for o in msg.outputs}
        if len(lens) != 1:
            raise ModelFileError(f"{where}: initial_conditions have different lengths {sorted(lens)} per output")
        ic = np.array([np.asarray(o.initial_conditions, float) for o in msg.outputs])
    P = n + n * len(names)
    prov = _json_object(msg.provenance.extra_json, f"{where}: provenance.extra_json")
    for k in _PROV_TYPED:
        if msg.provenance.HasField(k):
            prov[k] = getattr(msg.provenance, k)
    return OEModel(
        outputs=names, sections=secs, coeffs=coeffs, dt=float(dt),
        cov=_unmatrix(msg.covariance, P, f"{where}: covariance"),
        cov_naive=_unmatrix(msg.covariance_naive, P, f"{where}: covariance_naive"),
        fit={o.name: o.fit_percent for o in msg.outputs if o.HasField("fit_percent")},
        fit_identification={o.name: o.fit_identification_percent for o in msg.outputs
                            if o.HasField("fit_identification_percent")},
        sigma={o.name: o.sigma for o in msg.outputs if o.HasField("sigma")},
        ic=ic, info=_json_object(msg.identification_json, f"{where}: identification_json"), provenance=prov,
    )


#: models handed over in memory (content reference -> model), see :func:`model_ref`
_MEMORY: dict[str, OEModel] = {}


def model_ref(model: OEModel) -> str:
    """A content reference ``"sha256:<hex>"`` to ``model`` that :func:`load_model` resolves in this
    process (a law option ``model`` takes it like a path; no file is written)."""
    import hashlib

    ref = "sha256:" + hashlib.sha256(to_message(model).SerializeToString(deterministic=True)).hexdigest()
    _MEMORY.setdefault(ref, model)
    return ref
