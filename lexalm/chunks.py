"""What an outer update stages: each chunk's evaluation (:class:`ChunkResult`), the chunks of an update
(:class:`Chunks`), their figures, and the warnings (:data:`Note`) a change gives once it is written."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import reduce

from torch import Tensor

from .report import RowStats
from .residuals import Rows

__all__ = ["ChunkResult", "Chunks", "Note", "figures"]

Note = tuple[str, type[Warning]]
"""A warning an outer update gives once it is written: its message and category."""


@dataclass(frozen=True)
class ChunkResult:
    """What the ALM's method computes from one chunk of one block at an outer update (nothing is written yet).

    Attributes:
        index: The chunk's rows (``None``: every row).
        multipliers: Their new multipliers.
        stats: Their report figures.
        estimate: What a variant keeps of the rows besides (:class:`~lexalm.StagedALM`: the stage's shift
            estimate), or ``None``.
        gap: A variant's convergence figure per row of the chunk (:class:`~lexalm.StagedALM`: how far each row's
            shifted constraint or shift estimate is from settled, max abs; ``inf`` for a first estimate), or
            ``None``.
    """

    index: Tensor | None
    multipliers: Tensor
    stats: RowStats
    estimate: Tensor | None = None
    gap: Tensor | None = None


@dataclass
class Chunks:
    """The chunks an outer update has staged: per block, in the order given.

    Attributes:
        shapes: Each block's full residual shape.
        results: Each block's evaluated chunks.
        pending: Under ``torch.distributed``, each block's dense residual, to be averaged over the ranks and
            evaluated at commit (``results`` has none for that block yet).
    """

    shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    results: dict[str, list[ChunkResult]] = field(default_factory=dict)
    pending: dict[str, Rows] = field(default_factory=dict)

    def names(self) -> set[str]:
        return set(self.results) | set(self.pending)


def figures(results: Mapping[str, list[ChunkResult]]) -> dict[str, RowStats]:
    """Each block's figures over every chunk given of it."""
    return {n: reduce(RowStats.merge, (c.stats for c in chunks)) for n, chunks in results.items()}
