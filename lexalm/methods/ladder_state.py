"""The state record of :class:`~lexalm.methods.ladder.Ladder`: frozen, replaced whole at every update and load."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from ..records import Invalid

if TYPE_CHECKING:
    from ..checkpoint import Loading

__all__ = ["LadderState", "LevelState"]


@dataclass(frozen=True)
class LevelState:
    """One level's evidence and phase under :class:`~lexalm.methods.ladder.Ladder`.

    Attributes:
        phase: ``"open"`` (an ALM constraint on its set, its multipliers updated) or ``"hold"`` (certified
            infeasible on its set, its multipliers held while the levels above catch up).
        shifted: Whether its set is its cones enlarged by its frozen shift (a feasible constraint, once certified;
            certified again, its shift grows by what the enlarged set still missed).
        norms: Its shift estimate's norm at its last updates with enough of its rows seen (open: the calm window;
            held: every held update's).
        kappas: Its stationarity ratio (:mod:`lexalm.methods.certificate`) at its last probes.
        held: How many updates it has been held.
        spread: Shifted: how far its estimate's norm moved at its hold's last update (part of its uncertainty).
    """

    phase: Literal["open", "hold"] = "open"
    shifted: bool = False
    norms: tuple[float, ...] = ()
    kappas: tuple[float, ...] = ()
    held: int = 0
    spread: float = 0.0


@dataclass(frozen=True)
class LadderState:
    """:class:`~lexalm.methods.ladder.Ladder`'s state: each level's, and every freeze ``(level, outer iteration,
    why)``."""

    levels: tuple[LevelState, ...] = ()
    freezes: tuple[tuple[int, int, str], ...] = ()

    def level(self, k: int) -> LevelState:
        """Level ``k``'s state (a fresh one past the end: a state of fewer levels is refused on a load)."""
        return self.levels[k] if k < len(self.levels) else LevelState()

    def validate(self, context: Loading) -> None:
        """One state per level of the loading problem (none: a run not started)."""
        levels = len(context.view.problem.levels)
        if self.levels and len(self.levels) != levels:
            raise Invalid("levels", f"must give one state per level ({levels}), got {len(self.levels)}")
