"""The state record of :class:`~lexalm.methods.shift.ShiftAware`: frozen, replaced whole at every update and load.

A checkpoint writes and reads it by :mod:`lexalm.records` (its types say what a value must be; the ladder's and the
stages' ``validate`` what they cannot).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .ladder_state import LadderState
from .stage_state import StagedState

__all__ = ["ShiftState"]


@dataclass(frozen=True)
class ShiftState:
    """:class:`~lexalm.methods.shift.ShiftAware`'s state, replaced whole at every update and load.

    Attributes:
        stages: The exact regime's stages (the open level, the ends, the evidence and calm window, the calm spreads,
            the pin and the penalty raise), as :class:`~lexalm.methods.stages.Stages` keeps them; in the inexact
            regime only its ``progress`` (the gradients seen, the warnings given).
        exact: Whether the run has switched to the exact regime.
        ladder: The inexact regime's state (:class:`~lexalm.methods.ladder.Ladder`'s).
        freezes: ``(level, outer iteration, why)`` of every freeze of the exact regime (``"exact"``; the inexact
            regime's are the ladder's).
    """

    stages: StagedState = field(default_factory=StagedState)
    exact: bool = False
    ladder: LadderState = field(default_factory=LadderState)
    freezes: tuple[tuple[int, int, str], ...] = ()
