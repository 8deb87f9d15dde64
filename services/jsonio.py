"""JSON helpers shared by every room: NaN-free output and versioned files (no heavy imports)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from .errors import InputError


def json_safe(obj: Any) -> Any:
    """A copy that ``json.dumps`` writes as strict JSON: NaN/inf become ``None`` (undefined
    indicators such as P_c without assistance), numpy scalars and arrays become Python values."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):   # numpy scalar or array
        return json_safe(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``json_safe(obj)`` indented, creating the parent folder."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(json_safe(obj), indent=2) + "\n")
    return p


def load_versioned(path: str | Path, kind: str, version: int, what: str) -> dict:
    """Read a JSON file whose ``kind`` and ``version`` must match; InputError naming ``what`` and the file."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"{what} {p}: not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{what} {p}: not JSON ({exc})") from None
    got = data.get("kind") if isinstance(data, dict) else data
    if not isinstance(data, dict) or got != kind:
        raise InputError(f"{what} {p}: kind must be {kind!r}, got {got!r}")
    if data.get("version") != version:
        raise InputError(f"{what} {p}: version must be {version}, got {data.get('version')!r}")
    return data
