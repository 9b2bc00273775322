"""Multiplier tables and the validation of residual input.

A block's multipliers live in one table of the full residual's shape. Inside,
every table has a row dim: a block without one (a single cone, a scalar) is
stored as one row, shape ``(1, *shape)``, and shown in its own shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .block import ConstraintBlock

__all__ = ["MultiplierTable", "Residual", "Rows"]

Residual = Tensor | tuple[Tensor, Tensor]
"""A full residual tensor of the block's shape, or a pair ``(rows, index)``."""


@dataclass(frozen=True)
class Rows:
    """Parsed residual rows of one block.

    Attributes:
        c: Shape ``(R, *row)``, in the table's dtype.
        index: The rows' numbers in the table (1-D int64), or ``None`` for all rows.
        shape: The block's full (external) residual shape.
    """

    c: Tensor
    index: Tensor | None
    shape: tuple[int, ...]


class MultiplierTable:
    """The multipliers of one block, with the checks of what is given for it.

    Args:
        block: The block's declaration.
        device: Where the table lives.
    """

    def __init__(self, block: ConstraintBlock, device: torch.device) -> None:
        self.block = block
        self.device = torch.device(device)
        self.shape: tuple[int, ...] | None = None
        self.values: Tensor | None = None  # internal layout (n_rows, *row)
        if block.shape is not None:
            self.allocate(block.shape)

    @property
    def where(self) -> str:
        return f"block {self.block.name!r}"

    @property
    def has_rows(self) -> bool:
        return self.shape is not None and self.block.has_rows(self.shape)

    def internal_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        return shape if self.block.has_rows(shape) else (1, *shape)

    def allocate(self, shape: tuple[int, ...]) -> None:
        """Create the zero table once the shape is known (no-op if it exists)."""
        if self.values is None:
            self.shape = tuple(shape)
            self.values = torch.zeros(self.internal_shape(self.shape), dtype=self.block.dtype, device=self.device)

    def external(self, values: Tensor | None = None) -> Tensor:
        """``values`` (default: the table) in the block's own shape."""
        v = self.values if values is None else values
        if v is None:
            raise RuntimeError(f"{self.where}: its shape is not known yet (no residual given, no shape=)")
        return v.reshape(self.shape)

    def gather(self, rows: Rows) -> Tensor:
        """The multipliers of ``rows`` (zeros if the table is not allocated yet)."""
        if self.values is None:
            return torch.zeros_like(rows.c)
        return self.values if rows.index is None else self.values.index_select(0, rows.index)

    def parse(self, value: Residual) -> Rows:
        """Structural checks that need no host synchronization; changes nothing.

        Raises:
            TypeError, ValueError: naming the block and what is wrong.
        """
        if isinstance(value, Tensor):
            c, index = value, None
        elif isinstance(value, (tuple, list)) and len(value) == 2:
            c, index = value
        else:
            raise TypeError(f"{self.where}: give a residual tensor or a pair (rows, index), got {type(value).__name__}")
        if not isinstance(c, Tensor) or not c.is_floating_point():
            raise TypeError(f"{self.where}: the residual must be a floating-point tensor, got {_describe(c)}")
        if c.device != self.device:
            raise ValueError(
                f"{self.where}: residual is on {c.device} but the multipliers are on {self.device} "
                "(move one with .to(device))"
            )
        if index is None:
            shape = tuple(c.shape)
            if self.shape is None:
                try:
                    self.block.cone.check_shape(shape)
                except ValueError as err:
                    raise ValueError(f"{self.where}: {err}") from None
            elif shape != self.shape:
                raise ValueError(f"{self.where}: residual has shape {shape}, the block's shape is {self.shape}")
            c = c if self.block.has_rows(shape) else c.unsqueeze(0)
        else:
            if self.shape is None:
                raise ValueError(f"{self.where}: rows by index need a declared shape= (the number of rows)")
            if not self.has_rows:
                raise ValueError(
                    f"{self.where}: shape {self.shape} has no row dim for {self.block.cone!r}; "
                    "give the full residual, not (rows, index)"
                )
            if not isinstance(index, Tensor) or index.dtype != torch.long or index.ndim != 1:
                raise TypeError(f"{self.where}: index must be a 1-D int64 (torch.long) tensor, got {_describe(index)}")
            if index.device != self.device:
                raise ValueError(f"{self.where}: index is on {index.device}, the multipliers on {self.device}")
            want = (index.shape[0], *self.shape[1:])
            if tuple(c.shape) != want:
                raise ValueError(
                    f"{self.where}: rows have shape {tuple(c.shape)}, expected {want} "
                    f"({index.shape[0]} indices, row shape {self.shape[1:]})"
                )
            shape = self.shape
        return Rows(c.to(self.block.dtype), index, shape)

    def check_values(self, rows: Rows) -> None:
        """Value checks (these synchronize): finite residuals, indices in range and distinct.

        Raises:
            ValueError: naming the block and the offending value.
        """
        finite = torch.isfinite(rows.c)
        if not bool(finite.all()):
            bad = (~finite).reshape(finite.shape[0], -1).any(dim=1).nonzero()[:, 0]
            at = bad if rows.index is None else rows.index[bad]
            raise ValueError(
                f"{self.where}: residual has NaN or Inf in {bad.numel()} row(s), first at row {int(at[0])}"
            )
        if rows.index is None or rows.index.numel() == 0:
            return
        n = self.internal_shape(rows.shape)[0]
        lo, hi = int(rows.index.min()), int(rows.index.max())
        if lo < 0 or hi >= n:
            raise ValueError(f"{self.where}: index out of range [0, {n}): min {lo}, max {hi}")
        counts = torch.bincount(rows.index, minlength=n)
        if bool((counts > 1).any()):
            dup = int((counts > 1).nonzero()[0, 0])
            raise ValueError(f"{self.where}: index has duplicates (row {dup} appears {int(counts[dup])} times)")


def _describe(x: object) -> str:
    if isinstance(x, Tensor):
        return f"tensor of dtype {x.dtype} and shape {tuple(x.shape)}"
    return type(x).__name__
