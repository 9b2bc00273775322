"""The outer loop's state: a named record replaced whole at every commit, and the penalties it implies."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .block import ConstraintBlock
from .report import RowStats
from .status import Point

__all__ = ["OuterState", "Penalties"]


@dataclass(frozen=True)
class OuterState:
    r"""Where the outer loop stands (besides the multiplier tables, which their own objects hold).

    Attributes:
        iteration: The outer counter ``i``: how many outer updates were committed.
        figures: Per block, the report figures of the rows given at the last update.
        history: Per level, its figures at past updates, as far as the status rule needs them
            (:func:`lexalm.status.keep`).
        verdicts: Per level, the verdict the status rule reached at an update (``"feasible"`` or
            ``"infeasible"``) while it stands (:func:`lexalm.status.stands`); ``""`` before any and once it
            lapsed.
    """

    iteration: int = 0
    figures: Mapping[str, RowStats] = field(default_factory=dict)
    history: tuple[tuple[Point, ...], ...] = ()
    verdicts: tuple[str, ...] = ()

    def to(self, device: torch.device | str) -> OuterState:
        figures = {n: s.to(device) for n, s in self.figures.items()}
        return OuterState(self.iteration, figures, self.history, self.verdicts)


class Penalties:
    """Every block's penalty :math:`\\gamma_i` at the current outer iteration.

    Held twice: as floats (for reports, checks, messages) and as 0-d tensors on the
    tables' device, filled in place, so that a compiled training step sees the same
    tensors in every outer iteration and never recompiles.
    """

    def __init__(self, blocks: Mapping[str, ConstraintBlock], device: torch.device) -> None:
        self.values: dict[str, float] = {}
        self.tensors: dict[str, Tensor] = {n: torch.zeros((), dtype=b.dtype, device=device) for n, b in blocks.items()}

    def set(self, values: Mapping[str, float]) -> None:
        self.values = dict(values)
        for name, value in values.items():
            self.tensors[name].fill_(value)

    def to(self, device: torch.device | str) -> None:
        self.tensors = {n: t.to(device) for n, t in self.tensors.items()}
