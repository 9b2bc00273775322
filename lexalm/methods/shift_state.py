"""The state record of :class:`~lexalm.methods.shift.ShiftAware`: frozen, replaced whole at every update and load.

A checkpoint writes and reads it by :mod:`lexalm.records` (its types say what a value must be; ``validate`` what
they cannot: the elastic levels frozen ones, the tables shaped as the state dict's multipliers).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Literal

from torch import Tensor

from ..records import BLOCKS, Invalid
from .stage_state import StagedState

if TYPE_CHECKING:
    from ..checkpoint import Loading

__all__ = ["ShiftState"]


@dataclass(frozen=True)
class ShiftState:
    """:class:`~lexalm.methods.shift.ShiftAware`'s state, replaced whole at every update and load.

    Attributes:
        stages: The stages (the open level, the ends, the evidence and calm window, the calm spreads, and in the
            exact regime the pin and the penalty raise), as :class:`~lexalm.methods.stages.Stages` keeps them.
        exact: Whether the run has switched to the exact regime.
        phase: The open level's phase in the inexact regime: ``"grow"`` (its multipliers updated) or ``"hold"``.
        elastic: The levels frozen in the inexact regime (their constraints :class:`~lexalm.cones.Enlarged`).
        hold: The open level's estimates at its held updates.
        start: The multipliers of the levels above the open one when its stage began.
        freezes: ``(level, outer iteration, why)`` of every freeze: ``"witness"``, ``"hold"``, ``"empty"``,
            ``"exact"``.
    """

    stages: StagedState = field(default_factory=StagedState)
    exact: bool = False
    phase: Literal["grow", "hold"] = "grow"
    elastic: frozenset[int] = frozenset()
    hold: tuple[Annotated[Mapping[str, Tensor], BLOCKS], ...] = ()
    start: Annotated[Mapping[str, Tensor], BLOCKS] = field(default_factory=dict)
    freezes: tuple[tuple[int, int, str], ...] = ()

    def validate(self, context: Loading) -> None:
        """The elastic levels frozen ones (before the stage); the start and hold tables shaped as the state dict's
        multipliers."""
        stage = self.stages.stage
        if any(not 0 <= k < stage for k in self.elastic):
            raise Invalid("elastic", f"levels {sorted(self.elastic)} must be frozen ones (before stage {stage})")
        for what, tables in (("start", [self.start]), ("hold", self.hold)):
            for snap in tables:
                if any(tuple(t.shape) != context.table(n) for n, t in snap.items()):
                    raise Invalid(what, "tables must be shaped as the blocks' multipliers")
