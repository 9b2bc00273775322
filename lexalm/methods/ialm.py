"""The paper's method: Algorithm 1 of Andrews, Carpentier & Sathya, for any number of levels."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from .. import functional as F
from ..chunks import ChunkResult
from ..method import Advance, Method, View
from ..problem import Problem
from ..report import RowStats
from ..residuals import Rows

__all__ = ["IALM"]


class IALM(Method[None]):
    r"""Algorithm 1 of the paper, for any number of levels: each block's penalty from its schedule, and

    .. math:: \lambda^{i+1} = -\gamma_i\,\bigl(z - P_{\mathcal K}(z)\bigr), \qquad z = C(u^{i+1}) - \lambda^i/\gamma_i;

    the levels' statuses from the history of their figures (:mod:`lexalm.status`). No state of its own: every other
    member is :class:`~lexalm.method.Method`'s default.

    Example:
        >>> from lexalm.methods import IALM
        >>> IALM().initial(None) is None, IALM().tables, IALM().settings()
        (True, (), None)
    """

    name = "IALM"

    def initial(self, problem: Problem) -> None:
        return None

    def term(self, view: View, state: None, name: str, rows: Rows) -> Tensor:
        lam = view.tables.gather("multipliers", name, rows)
        gamma, block = view.penalties.tensors[name], view.problem.blocks[name]
        return F.penalty_term(rows.values, lam, gamma, block.cone, view.problem.reduction(name))

    def evaluate(self, view: View, state: None, name: str, rows: Rows) -> ChunkResult:
        block, gamma = view.problem.blocks[name], view.penalties.tensors[name]
        with torch.no_grad():
            c = rows.values.detach()
            new, shift = F.multiplier_step(c, view.tables.gather("multipliers", name, rows), gamma, block.cone)
            stats = RowStats.of(block.cone.displacement(c), shift)
        return ChunkResult(rows.index, new.to(block.dtype), stats)

    def advance(
        self, view: View, state: None, results: Mapping[str, list[ChunkResult]], gradient: Tensor | None
    ) -> Advance[None]:
        return Advance(None)

    def __repr__(self) -> str:
        return "IALM()"
