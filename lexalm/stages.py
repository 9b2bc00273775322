"""The old import path of :mod:`lexalm.methods.stages` (and its records and evidence rules)."""

from .methods.evidence import Calm, Notes, calm_window, gradient_norm, largest, row_max_abs
from .methods.stage_state import Capped, Pin, Progress, StagedState
from .methods.stages import MAX_BOOST, PIN_ROUNDOFF, PROGRESS, RISES, STALL_WARNING, Stages

__all__ = [
    "MAX_BOOST",
    "PIN_ROUNDOFF",
    "PROGRESS",
    "RISES",
    "STALL_WARNING",
    "Calm",
    "Capped",
    "Notes",
    "Pin",
    "Progress",
    "StagedState",
    "Stages",
    "calm_window",
    "gradient_norm",
    "largest",
    "row_max_abs",
]
