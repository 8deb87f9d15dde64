"""In-process closed loop (vehicle-road + driver + assistance); the discretisation is services.lti's.

The names below are imported lazily, so that ``ecopilot --help`` does not pay for
python-control and scipy.
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "Scenario": "core", "SimResult": "core", "simulate": "core",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
