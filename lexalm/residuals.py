"""What a user gives for a block, checked: a full residual tensor, or rows by index.

:func:`parse` does the structural checks that need no host synchronization (the
hot path of :meth:`~lexalm.HierarchicalALM.lagrangian`); :func:`check_values`
does the value checks that do (every outer update). Neither changes anything.

A block's residual has the full shape of its table. Inside, every table has a
row dim: a block without one (a single cone, a scalar) is one row, shape
``(1, *shape)``, and is shown in its own shape.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .block import ConstraintBlock
from .functional import all_finite

__all__ = ["Residual", "Rows", "check_values", "parse", "table_shape"]

Residual = Tensor | tuple[Tensor, Tensor]
"""A full residual tensor of the block's shape, or a pair ``(rows, index)``."""


@dataclass(frozen=True)
class Rows:
    """Parsed residual rows of one block.

    Attributes:
        values: Shape ``(R, *row)``; in the wider of the residual's and the table's dtypes (a bfloat16 residual
            of a float32 block is upcast; a float64 one is neither rounded nor overflowed before the math).
        index: The rows' numbers in the table (1-D int64), or ``None`` for all rows.
        shape: The block's full (external) residual shape.
    """

    values: Tensor
    index: Tensor | None
    shape: tuple[int, ...]

    @property
    def count(self) -> int:
        """How many rows are given."""
        return self.values.shape[0]

    def with_values(self, values: Tensor) -> Rows:
        """The same rows with other values (e.g. averaged over ranks)."""
        return Rows(values, self.index, self.shape)


def table_shape(block: ConstraintBlock, shape: tuple[int, ...]) -> tuple[int, ...]:
    """The table's internal shape for a residual of ``shape``: with a row dim, added if the block has none."""
    return shape if block.has_rows(shape) else (1, *shape)


def parse(block: ConstraintBlock, shape: tuple[int, ...] | None, value: object, device: torch.device) -> Rows:
    """Structural checks that need no host synchronization; changes nothing.

    Args:
        block: The block's declaration.
        shape: The block's full residual shape if known (declared, or taken from an earlier residual).
        value: What the user gave: a tensor, or a pair ``(rows, index)``.
        device: Where the block's multipliers live.

    Raises:
        TypeError, ValueError: naming the block and what is wrong.
    """
    where = f"block {block.name!r}"
    if isinstance(value, Tensor):
        c, index = value, None
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        c, index = value
    else:
        raise TypeError(f"{where}: give a residual tensor or a pair (rows, index), got {type(value).__name__}")
    if not isinstance(c, Tensor) or not c.is_floating_point():
        raise TypeError(f"{where}: the residual must be a floating-point tensor, got {_describe(c)}")
    if c.device != device:
        raise ValueError(
            f"{where}: residual is on {c.device} but the multipliers are on {device} (move one with .to(device))"
        )
    if index is None:
        full = tuple(c.shape)
        c = _full(block, shape, c, where)
    else:
        _check_rows(block, shape, c, index, device, where)
        full = shape
    return Rows(c.to(torch.promote_types(c.dtype, block.dtype)), index, full)


def _full(block: ConstraintBlock, shape: tuple[int, ...] | None, c: Tensor, where: str) -> Tensor:
    """A full residual checked against the block's shape (or its cone, the first time), with a row dim."""
    full = tuple(c.shape)
    if shape is None:
        try:
            block.cone.check_shape(full)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
    elif full != shape:
        raise ValueError(f"{where}: residual has shape {full}, the block's shape is {shape}{_hint(block, full, shape)}")
    return c if block.has_rows(full) else c.unsqueeze(0)


def _check_rows(
    block: ConstraintBlock, shape: tuple[int, ...] | None, c: Tensor, index: object, device: torch.device, where: str
) -> None:
    """Rows by index checked against the block's declared shape: a row dim, a cone the same on every row, a 1-D
    int64 index on the multipliers' device, one row per index."""
    if shape is None:
        raise ValueError(f"{where}: rows by index need a declared shape= (the number of rows)")
    if not block.has_rows(shape):
        raise ValueError(
            f"{where}: shape {shape} has no row dim for {block.cone!r}; give the full residual, not (rows, index)"
        )
    if not block.cone.indexable(shape):
        raise ValueError(f"{where}: {block.cone!r} differs from row to row: give the full residual, not rows by index")
    if not isinstance(index, Tensor) or index.dtype != torch.long or index.ndim != 1:
        raise TypeError(f"{where}: index must be a 1-D int64 (torch.long) tensor, got {_describe(index)}")
    if index.device != device:
        raise ValueError(f"{where}: index is on {index.device}, the multipliers on {device}")
    want = (index.shape[0], *shape[1:])
    if tuple(c.shape) != want:
        raise ValueError(
            f"{where}: rows have shape {tuple(c.shape)}, expected {want} "
            f"({index.shape[0]} indices, row shape {shape[1:]})"
        )


def check_values(block: ConstraintBlock, rows: Rows, context: Callable[[], str] | None = None) -> None:
    """Value checks (these synchronize): finite residuals, indices in range and distinct.

    Args:
        block, rows: The block and its parsed rows.
        context: What to add to a non-finite residual's message (an outer update: the iteration and the penalties
            in force, where an inner loop may have diverged).

    Raises:
        ValueError: naming the block and the offending value.
    """
    where = f"block {block.name!r}"
    if not all_finite(rows.values):
        finite = torch.isfinite(rows.values)
        bad = (~finite).reshape(finite.shape[0], -1).any(dim=1).nonzero()[:, 0]
        at = bad if rows.index is None else rows.index[bad]
        more = f"; {context()}" if context is not None else ""
        raise ValueError(f"{where}: residual has NaN or Inf in {bad.numel()} row(s), first at row {int(at[0])}{more}")
    if rows.index is None or rows.index.numel() == 0:
        return
    n = table_shape(block, rows.shape)[0]
    lo, hi = torch.stack(torch.aminmax(rows.index)).tolist()  # one pass, one sync
    if lo < 0 or hi >= n:
        raise ValueError(f"{where}: index out of range [0, {n}): min {lo}, max {hi}")
    # rows given twice: a chunk of a few rows costs its own size (sorted), never the block's; a large part of the
    # block one pass over it (counted), which is as much
    if 4 * rows.index.numel() >= n:
        counts = torch.bincount(rows.index, minlength=n)
        repeated = (counts > 1).nonzero()[:, 0] if int(counts.amax()) > 1 else None
    else:
        ordered = rows.index.sort().values
        repeated = ordered[1:][ordered[1:] == ordered[:-1]]
    if repeated is not None and repeated.numel():
        dup = int(repeated[0])
        raise ValueError(f"{where}: index has duplicates (row {dup} appears {int((rows.index == dup).sum())} times)")


def _hint(block: ConstraintBlock, given: tuple[int, ...], shape: tuple[int, ...]) -> str:
    """What to do where a residual of fewer rows than the block's comes without its index (a minibatch's)."""
    if block.has_rows(shape) and len(given) == len(shape) and given[1:] == shape[1:] and given[0] < shape[0]:
        return (f"; for {given[0]} of its {shape[0]} rows (a minibatch's) give the pair (rows, index), index the "
                "rows' numbers in the block (a 1-D int64 tensor)")  # fmt: skip
    return ""


def _describe(x: object) -> str:
    if isinstance(x, Tensor):
        return f"tensor of dtype {x.dtype} and shape {tuple(x.shape)}"
    return type(x).__name__
