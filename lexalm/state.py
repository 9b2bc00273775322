"""The outer loop's state: a named record replaced whole by every update and load, and the penalties in force."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .block import ConstraintBlock
from .report import RowStats
from .status import Decision, Point, observe

__all__ = ["Decision", "OuterState", "Penalties"]


@dataclass(frozen=True)
class OuterState:
    r"""Where the outer loop stands (besides the tables, which :class:`~lexalm.tables.Tables` holds).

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

    def advanced(
        self,
        figures: Mapping[str, RowStats],
        levels: Sequence[Sequence[str]],
        rates: Sequence[tuple[float, ...]],
        tol: float,
    ) -> OuterState:
        """The state after an update with ``figures`` (``rates``: each level's in the inner loop that produced
        them): the counter advanced, each level's history extended and its verdict kept while it stands."""
        names = list(figures)
        values = torch.stack([figures[n].values.double() for n in names]).tolist()  # one host sync
        floats = dict(zip(names, (RowStats.floats_of(v) for v in values)))
        i = self.iteration + 1
        history, verdicts = [], []
        for k, level in enumerate(levels):
            given = [floats[n] for n in level if figures[n].rows > 0]  # a level given no rows adds no point
            point = None
            if given:
                point = Point(i, rates[k], max(f.shift_max for f in given), max(f.violation_max for f in given))
            old = self.history[k] if k < len(self.history) else ()
            h, verdict = observe(old, self.verdicts[k] if k < len(self.verdicts) else "", point, tol)
            history.append(h)
            verdicts.append(verdict)
        return OuterState(i, figures, tuple(history), tuple(verdicts))

    def given(self, level: Sequence[str]) -> bool:
        """Whether the last update gave rows of ``level`` (every block of it reported, one with rows)."""
        last = self.figures
        return all(n in last for n in level) and any(last[n].rows > 0 for n in level)


class Penalties:
    """Every block's penalty :math:`\\gamma_i` in force at the current outer iteration.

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
