"""Reading TOML files (profiles, parameter sets, weights, plans, channel maps) with errors that
name what the file is, the path and the fault (no heavy imports)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from .errors import InputError


def read_toml(path: str | Path, what: str, error: type[InputError] = InputError) -> dict[str, Any]:
    """The parsed TOML document at ``path``; ``error`` (an InputError subclass) when it does not
    exist, cannot be read or is not valid TOML, e.g. ``"channel map 'x.toml' does not exist"``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{what} {str(p)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{what} {str(p)!r} cannot be read: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what} {str(p)!r} is not valid TOML: {exc}") from None
