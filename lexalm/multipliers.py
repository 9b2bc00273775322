"""One block's table of per-row values: its multipliers (or, for :class:`~lexalm.StagedALM`, its shifts).

The table owns its tensor: only its own methods write it. It has the full
residual's shape, stored with a row dim (see :func:`lexalm.residuals.table_shape`),
and is allocated, as zeros, once that shape is known.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .block import ConstraintBlock
from .cones import Cone
from .residuals import Rows, table_shape

__all__ = ["Checked", "MultiplierTable", "put_rows"]


def put_rows(table: Tensor, index: Tensor, rows: Tensor) -> Tensor:
    """``table[index] = rows`` in place (``index`` in range and distinct), returned: a scatter where each row is one
    value (about 3x faster than ``index_copy_`` at 320,000 rows on CPU: ``benchmarks/README.md``), else
    ``index_copy_`` (faster where a row has several values). The same values either way: a copy."""
    if table.ndim == 1:
        return table.scatter_(0, index, rows)
    return table.index_copy_(0, index, rows)


class Checked(NamedTuple):
    """A value checked by :meth:`MultiplierTable.check`, ready for :meth:`MultiplierTable.load`.

    Attributes:
        shape: The block's full residual shape (``None``: not known, the table stays empty).
        values: The table in its internal layout, on the table's device and in its dtype.
    """

    shape: tuple[int, ...] | None
    values: Tensor | None


class MultiplierTable:
    """The per-row values of one block.

    Args:
        block: The block's declaration.
        device: Where the table lives.
        kind: What the values are, for messages (``"multipliers"``, ``"shifts"``, ...). Multipliers are
            checked to lie in :math:`-\\mathcal K^\\circ` (the paper's sign) when loaded.
    """

    def __init__(self, block: ConstraintBlock, device: torch.device | str, kind: str = "multipliers") -> None:
        self.block = block
        self.kind = kind
        self._device = torch.device(device)
        self._shape: tuple[int, ...] | None = None
        self._values: Tensor | None = None  # internal layout (rows, *row)
        if block.shape is not None:
            self.allocate(block.shape)

    # ------------------------------------------------------------------ reading
    @property
    def shape(self) -> tuple[int, ...] | None:
        """The block's full residual shape, once known."""
        return self._shape

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def values(self) -> Tensor | None:
        """The table in its internal layout ``(rows, *row)`` (``None`` until allocated); read it, never write it."""
        return self._values

    @property
    def where(self) -> str:
        return f"block {self.block.name!r}"

    def gather(self, rows: Rows) -> Tensor:
        """The values of ``rows`` (zeros, and nothing allocated, if the table is not allocated yet)."""
        if self._values is None:
            return torch.zeros_like(rows.values)
        return self._values if rows.index is None else self._values.index_select(0, rows.index)

    def external(self) -> Tensor:
        """The table in the block's own shape (a view)."""
        if self._values is None:
            raise RuntimeError(f"{self.where}: its shape is not known yet (no residual given, no shape=)")
        return self._values.reshape(self._shape)  # type: ignore[arg-type]

    def dump(self) -> Tensor | None:
        """A copy in the block's shape, for a state dict (``None`` if not allocated)."""
        return None if self._values is None else self.external().clone()

    # ------------------------------------------------------------------ writing
    def allocate(self, shape: tuple[int, ...]) -> None:
        """Create the zero table once the shape is known (no-op if it exists)."""
        if self._values is None:
            self._shape = tuple(shape)
            internal = table_shape(self.block, self._shape)
            self._values = torch.zeros(internal, dtype=self.block.dtype, device=self._device)

    def write(self, index: Tensor | None, new: Tensor) -> None:
        """Write rows ``index`` with ``new`` (``None``: the whole, allocated, table); the values are copied."""
        if self._values is None:
            raise RuntimeError(f"{self.where}: write to a table that is not allocated")
        if index is None:
            self._values = new.to(dtype=self.block.dtype, copy=True).reshape(self._values.shape)
        else:
            put_rows(self._values, index, new.to(self._values.dtype))

    def clear(self) -> None:
        """Back to the state of a new table: zeros of the declared shape, or nothing if none was declared."""
        self._shape, self._values = None, None
        if self.block.shape is not None:
            self.allocate(self.block.shape)

    def to(self, device: torch.device | str) -> None:
        self._device = torch.device(device)
        if self._values is not None:
            self._values = self._values.to(self._device)

    # ------------------------------------------------------------------ loading
    def check(self, value: object, what: str | None = None, check_sign: bool = False) -> Checked:
        """Check a saved or given value (block-shaped tensor, or ``None`` for an empty table); writes nothing.

        Args:
            value: The values in the block's shape, or ``None``.
            what: How to name it in messages (default: ``"saved <kind>"``).
            check_sign: Also require :math:`\\lambda\\in-\\mathcal K^\\circ` (multipliers of a cone).

        Raises:
            ValueError: naming the block and what is wrong.
        """
        what = what or f"saved {self.kind}"
        if value is None:  # an empty table: only where there never was a residual (StagedALM's estimates: none yet)
            if self._shape is not None and self.kind == "multipliers":
                raise ValueError(f"{self.where}: the {what} are empty but this table has a shape ({self._shape})")
            return Checked(None, None)
        if not isinstance(value, Tensor) or not value.is_floating_point() or value.device.type == "meta":
            raise ValueError(f"{self.where}: {what} must be a real floating-point tensor with data, got {value!r:.80}")
        want = self._shape if self._shape is not None else tuple(value.shape)
        if tuple(value.shape) != want:
            raise ValueError(f"{self.where}: {what} have shape {tuple(value.shape)}, the block has {want}")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{self.where}: {what} contain NaN or Inf (they must be finite)")
        values = value.to(device=self._device, dtype=self.block.dtype)
        if not bool(torch.isfinite(values).all()):
            raise ValueError(f"{self.where}: {what} do not fit the table's dtype {self.block.dtype} (they overflow)")
        cone = self.block.cone
        if (
            check_sign
            and isinstance(cone, Cone)
            and not torch.allclose(cone.project_polar(-values), -values, atol=1e-12, rtol=1e-6)
        ):
            raise ValueError(f"{self.where}: {what} must lie in -K° (the paper's sign) for {cone!r}")
        return Checked(want, values.reshape(table_shape(self.block, want)).clone())

    def load(self, checked: Checked) -> None:
        """Write a value that :meth:`check` accepted (copied if it was made under ``torch.inference_mode``)."""
        if checked.values is None:
            self.clear()
        else:
            values = checked.values.clone() if checked.values.is_inference() else checked.values
            self._shape, self._values = checked.shape, values
