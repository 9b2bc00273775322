"""A chunked outer update: chunks of residuals are checked and evaluated as they come, then committed at once.

:class:`OuterUpdate` only stages: it checks each chunk (values, rows given twice)
and keeps what the ALM's method computes from it (a :class:`ChunkResult`); it writes no
state of the ALM. :meth:`OuterUpdate.commit` hands the whole update (its :class:`Chunks`)
to the ALM, which checks it into a :class:`~lexalm.plan.Plan` and applies that (the one
place where an ALM's state is written); the update's warnings (a :data:`Note` each) come
after the writes.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from functools import reduce
from typing import Any

import torch
from torch import Tensor

from ._checks import caller_level
from .block import ConstraintBlock
from .report import RowStats
from .residuals import Residual, Rows, check_values, table_shape

__all__ = ["ChunkResult", "Chunks", "Note", "OuterUpdate", "figures"]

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


class OuterUpdate:
    """A staged outer update, committed as one outer iteration (see :meth:`HierarchicalALM.outer_update`).

    Example:
        >>> import torch
        >>> from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones
        >>> x = torch.zeros(1, requires_grad=True)
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ...     ConstraintBlock("r", cones.Nonpositive(), shape=(4,), penalty=1.0, reduction="sum")], method=IALM())
        >>> with alm.outer_update() as update:
        ...     update.add({"r": (torch.tensor([1.0, 2.0]), torch.tensor([0, 1]))})
        ...     update.add({"r": (torch.tensor([3.0, -1.0]), torch.tensor([2, 3]))})
        >>> alm.outer_iteration, alm.multipliers("r").tolist()
        (1, [-1.0, -2.0, -3.0, -0.0])
    """

    def __init__(
        self,
        blocks: Mapping[str, ConstraintBlock],
        parse: Callable[[Mapping[str, Residual]], dict[str, Rows]],
        evaluate: Callable[[str, Rows], ChunkResult],
        plan: Callable[[Chunks], Any],
        apply: Callable[[Any], list[Note]],
        defer_dense: bool = False,
        version: Callable[[], object] = lambda: None,
        context: Callable[[], str] | None = None,
    ) -> None:
        """Made by :meth:`HierarchicalALM.outer_update`, which passes its parsing, evaluation, ``plan`` (every check
        of a commit, into a :class:`~lexalm.plan.Plan`), ``apply`` (its writes, which return the warnings to give),
        ``version``: what identifies the ALM's state (it changes with every commit and load), and ``context``: what a
        non-finite residual's message adds."""
        self._blocks = blocks
        self._parse, self._evaluate, self._plan, self._apply = parse, evaluate, plan, apply
        self._version, self._began = version, version()
        self._defer_dense = defer_dense  # dense residuals wait for their average over the ranks
        self._context = context
        self._open = True
        self._staged = Chunks()
        self._seen: dict[str, Tensor] = {}  # rows given so far, built from a block's second chunk on

    def add(self, residuals: Mapping[str, Residual]) -> None:
        """Validate and stage one chunk: residuals of some blocks, some rows each."""
        if not self._open:
            raise RuntimeError("this outer update is closed; start another with alm.outer_update()")
        self._check_current()
        staged, blocks = self._staged, self._blocks
        # the indices copied: a buffer the caller refills for the next chunk must not move these rows
        parsed = {
            n: r if r.index is None else replace(r, index=r.index.clone()) for n, r in self._parse(residuals).items()
        }
        masks: dict[str, Tensor] = {}
        for name, rows in parsed.items():
            if name in staged.shapes and rows.shape != staged.shapes[name]:
                earlier = staged.shapes[name]
                raise ValueError(f"block {name!r}: shape {rows.shape} differs from an earlier chunk's {earlier}")
            check_values(blocks[name], rows, self._context)
            if name in staged.names():  # a later chunk of this block: its rows must be new
                mask = self._seen.get(name)
                if mask is None:  # built on the second chunk only: one chunk costs no O(rows) mask
                    n = table_shape(blocks[name], rows.shape)[0]
                    mask = torch.zeros(n, dtype=torch.bool, device=rows.values.device)
                    for earlier in self._given(name):
                        mask[slice(None) if earlier is None else earlier] = True
                hit = mask if rows.index is None else mask[rows.index]
                if bool(hit.any()):
                    first = int(hit.nonzero()[0, 0]) if rows.index is None else int(rows.index[hit][0])
                    raise ValueError(f"block {name!r}: row {first} was already given in this outer update")
                masks[name] = mask
        results = {  # every block of the chunk evaluated (an overflow raises here) before any is staged
            n: self._evaluate(n, rows) for n, rows in parsed.items() if not (self._defer_dense and rows.index is None)
        }
        for name, rows in parsed.items():
            if name in results:
                staged.results.setdefault(name, []).append(results[name])
            else:  # under a process group a dense residual waits for its average over the ranks
                staged.pending[name] = rows.with_values(rows.values.detach().clone())
            staged.shapes[name] = rows.shape
            if name in masks:
                masks[name][slice(None) if rows.index is None else rows.index] = True
                self._seen[name] = masks[name]

    def _given(self, name: str) -> list[Tensor | None]:
        """The indices of the chunks staged for ``name`` (``None`` for a dense one)."""
        given: list[Tensor | None] = [r.index for r in self._staged.results.get(name, [])]
        return given + ([None] if name in self._staged.pending else [])

    def commit(self) -> None:
        """Commit every staged chunk as one outer iteration (see :meth:`HierarchicalALM.outer_update`); the warnings
        of the update come after its writes."""
        for message, category in self.prepare()():
            warnings.warn(message, category, stacklevel=caller_level())

    def prepare(self) -> Callable[[], list[Note]]:
        """Every check of :meth:`commit`, nothing written; closes the update and returns its writes, which raise
        only where the ALM changed in between (another update or a load, or a residual of another shape), before
        writing anything, and return the warnings the update has to give (:class:`lexalm.Batch` checks all its
        problems' updates, then writes them all, then warns)."""
        if not self._open:
            raise RuntimeError("this outer update is closed")
        self._open = False
        self._check_current()
        plan = self._plan(self._staged)

        def checked() -> list[Note]:
            self._check_current()
            return self._apply(plan)

        return checked

    def _check_current(self) -> None:
        if self._version() != self._began:
            self._open = False
            raise RuntimeError(
                "the ALM changed since this outer update began (another update was committed, or a state dict "
                "loaded): its chunks were evaluated on the old multipliers; nothing was written, start a new one"
            )

    def __enter__(self) -> OuterUpdate:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None and self._open:  # (already committed if commit() was called inside the block)
            self.commit()
        self._open = False
