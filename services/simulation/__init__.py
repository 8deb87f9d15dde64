"""In-process closed loop (vehicle-road + driver + assistance) and its discretisation."""

from .core import Scenario, SimResult, simulate
from .laws import AffineLaw, LawContext, NoAssist, make_law, register_law

__all__ = ["Scenario", "SimResult", "simulate", "AffineLaw", "LawContext", "NoAssist", "make_law", "register_law"]
