r"""Problem: what is fixed when an ALM is built — the checked blocks, their levels and given schedules.

Everything here is pure: a :class:`Problem` holds no tables and no counter. It
answers the questions every method asks: which level a block is on, a block's
penalty at outer iteration :math:`i` (checked against its table's dtype), the
factor on a block's term when rows are given by index, and, once every residual
shape is known, the :class:`Settled` weights (the defaults' row factors of
:func:`lexalm.weights.level_factors`, so that no row outweighs a row of the level
above).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

import torch
from torch import Tensor

from . import functional as F
from .block import ConstraintBlock
from .checkpoint import block_record
from .residuals import Residual, Rows, parse
from .schedules import HORIZON, Scaled, Schedule, default_schedules, leaves, penalty_at
from .weights import inversions, level_factors, reference_rows, table_rows, term_scale

__all__ = ["Problem", "Settled"]

Shapes = Mapping[str, "tuple[int, ...] | None"]


class Settled(NamedTuple):
    """What the row counts fix once every residual shape is known (:meth:`Problem.settle`): ``reference``,
    :math:`N`, the most rows of any block; ``schedules``, the given schedules and the defaults times their level's
    factor; ``inverted``, :func:`lexalm.weights.inversions`' messages (levels whose rows the given schedules
    invert); ``factors``, each level's factor (:func:`lexalm.weights.level_factors`)."""

    reference: int
    schedules: dict[str, Schedule]
    inverted: list[str]
    factors: tuple[float, ...] = ()


class Problem:
    r"""The blocks of an ALM, checked, with their levels and schedules.

    Args:
        blocks: The constraint blocks (unique names).
        check_weights: Whether :meth:`settle` looks for inverted levels (``check_schedules``).

    Raises:
        ValueError, TypeError: no block, a block that is not a :class:`~lexalm.ConstraintBlock`, or repeated names.
    """

    def __init__(self, blocks: Iterable[ConstraintBlock], check_weights: bool = True) -> None:
        blocks = tuple(blocks)
        if not blocks:
            raise ValueError("give at least one ConstraintBlock")
        for b in blocks:
            if not isinstance(b, ConstraintBlock):
                raise TypeError(f"blocks must be ConstraintBlock, got {type(b).__name__}")
        names = [b.name for b in blocks]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"block names must be unique; repeated: {sorted(dup)}")
        self.blocks: dict[str, ConstraintBlock] = {b.name: b for b in blocks}
        priorities = sorted({b.priority for b in blocks})
        self.levels: tuple[tuple[str, ...], ...] = tuple(
            tuple(b.name for b in blocks if b.priority == p) for p in priorities
        )
        self.level_of: dict[str, int] = {n: k for k, level in enumerate(self.levels) for n in level}
        defaults = default_schedules(len(self.levels))
        # blocks without a penalty take their level's default, scaled down by the levels' row counts once every shape
        # is known (settle): then no row outweighs a row of the level above
        self.given: dict[str, Schedule] = {
            b.name: b.penalty if b.penalty is not None else defaults[self.level_of[b.name]] for b in blocks
        }
        self.check_weights = check_weights

    def known(self, name: str) -> str:
        """``name``, checked to be a block's."""
        if name not in self.blocks:
            raise KeyError(f"unknown block {name!r}; blocks are {list(self.blocks)}")
        return name

    def reduction(self, name: str) -> F.Reduction:
        """The reduction the functional core applies to a block's rows: ``"uniform"`` averages, then scales."""
        reduction = self.blocks[name].reduction
        return "mean" if reduction == "uniform" else reduction

    def settle(self, shapes: Shapes) -> Settled | None:
        """For these shapes: the most rows of any block, the schedules with the defaults' row factors, and the
        inversions of the levels' weights (``None`` while a shape is unknown)."""
        reference = reference_rows(self.blocks, shapes)
        if reference is None:
            return None
        rows = {n: table_rows(b, shapes[n]) for n, b in self.blocks.items()}  # type: ignore[arg-type]
        factor = level_factors(self.levels, self.blocks, rows)
        schedules = {
            n: Scaled(s, m) if self.blocks[n].penalty is None and (m := factor[self.level_of[n]]) != 1.0 else s
            for n, s in self.given.items()
        }
        check = self.check_weights and len(self.levels) > 1
        inverted = inversions(self.levels, self.blocks, schedules, rows) if check else []
        return Settled(reference, schedules, inverted, tuple(factor))

    def overflows(self, defaults_only: bool = False) -> list[str]:
        """A message naming the blocks whose schedule leaves their table's dtype within
        :data:`lexalm.schedules.HORIZON` outer iterations, and when (every update from then on would be refused);
        none if none does. ``defaults_only``: only the blocks on their level's default (a schedule that raises is
        :func:`~lexalm.schedules.check_hierarchy`'s to report)."""
        found = []
        for name, block in self.blocks.items():
            if defaults_only and block.penalty is not None:
                continue
            try:
                i = leaves(self.given[name], block.dtype)
            except ValueError:
                continue
            if i is not None:
                found.append(f"{name!r} ({self.given[name]!r}, {block.dtype}) at i={i}")
        if not found:
            return []
        return [f"penalties leave their table's dtype within {HORIZON} outer iterations, after which every update "
                f"is refused: {'; '.join(found)}; use dtype=torch.float64 for these blocks, fewer levels, or "
                "penalties of your own"]  # fmt: skip

    def penalties_at(self, i: int, schedules: Mapping[str, Schedule] | None = None) -> dict[str, float]:
        """Every block's penalty at outer iteration ``i`` (``schedules``: the settled ones; default: as given),
        checked against the table's dtype."""
        out = {}
        for name, schedule in (schedules or self.given).items():
            value, dtype = penalty_at(schedule, i, name), self.blocks[name].dtype
            limits = torch.finfo(dtype)
            if not limits.tiny <= value <= limits.max:
                raise ValueError(
                    f"block {name!r}: penalty {value:g} at outer iteration i={i} is outside what the table's dtype "
                    f"{dtype} holds ([{limits.tiny:g}, {limits.max:g}]); nothing was written"
                )
            out[name] = value
        return out

    def records(self, penalties: Mapping[str, float], shapes: Shapes) -> dict[str, dict[str, Any]]:
        """What a checkpoint with ``penalties`` says of each block (:func:`lexalm.checkpoint.block_record`)."""
        return {n: block_record(b, self.level_of[n], shapes[n], penalties[n]) for n, b in self.blocks.items()}

    def scaled(self, name: str, rows: Rows, term: Tensor, reference: int) -> Tensor:
        """A block's term over ``rows`` (as the functional core reduces it) times its
        :func:`lexalm.weights.term_scale`, so that rows given by index estimate the full term."""
        block = self.blocks[name]
        scale = term_scale(block, rows.count, table_rows(block, rows.shape), reference, rows.index is not None)
        return term if scale == 1.0 else term * scale

    def parse(
        self, residuals: Mapping[str, Residual], shapes: Shapes, device: torch.device, require_all: bool = True
    ) -> dict[str, Rows]:
        """Every given block's residual, structurally checked (:func:`lexalm.residuals.parse`); names checked."""
        if not isinstance(residuals, Mapping):
            raise TypeError(f"residuals must be a mapping of block name to residual, got {type(residuals).__name__}")
        unknown = [n for n in residuals if n not in self.blocks]
        if unknown:
            raise KeyError(f"unknown block(s) {unknown}; blocks are {list(self.blocks)}")
        if require_all:
            missing = [n for n in self.blocks if n not in residuals]
            if missing:
                raise KeyError(
                    f"missing block(s) {missing}: give every block (an empty (rows, index) pair for none of its rows)"
                )
        return {n: parse(b, shapes[n], residuals[n], device) for n, b in self.blocks.items() if n in residuals}
