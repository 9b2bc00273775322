"""Tables: every per-row table of an ALM in one store, and the writes that change them.

A table (:class:`~lexalm.multipliers.MultiplierTable`) holds one block's per-row values of one
*kind*: ``"multipliers"``, and whatever a method keeps per row (:class:`~lexalm.StagedALM`'s
``"shifts"`` and ``"estimates"``). Nothing writes a table but :meth:`Tables.apply`, and
nothing calls that but the ALM's one :meth:`~lexalm.HierarchicalALM._apply` of a checked
plan: a write is a :class:`Write` record first. A method that needs the tables as an update
would leave them (to decide what to write next) reads a :meth:`Tables.preview`, which applies
pending writes to copies, lazily, and never to the tables.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from .block import ConstraintBlock
from .multipliers import Checked, MultiplierTable, put_rows
from .residuals import Rows, table_shape

__all__ = ["Tables", "TablesView", "Write", "check_fit", "memory"]

MULTIPLIERS = "multipliers"


@dataclass(frozen=True)
class Write:
    """One write of one table: allocate it (zeros of ``shape``, if it has none), write rows (``index``; ``None``:
    the whole table) with ``values``, or load a :class:`~lexalm.multipliers.Checked` value (``None`` values: back to a
    new table's state).

    Example:
        >>> import torch
        >>> from lexalm.tables import Write
        >>> Write.rows("multipliers", "cap", None, torch.zeros(3)).op
        'rows'
    """

    op: Literal["allocate", "rows", "load"]
    kind: str
    name: str
    index: Tensor | None = None
    values: Tensor | None = None
    shape: tuple[int, ...] | None = None
    checked: Checked | None = None

    @classmethod
    def allocate(cls, kind: str, name: str, shape: tuple[int, ...]) -> Write:
        return cls("allocate", kind, name, shape=tuple(shape))

    @classmethod
    def rows(cls, kind: str, name: str, index: Tensor | None, values: Tensor) -> Write:
        return cls("rows", kind, name, index=index, values=values)

    @classmethod
    def load(cls, kind: str, name: str, checked: Checked) -> Write:
        return cls("load", kind, name, checked=checked)


class TablesView:
    """The tables as they would be after ``writes``, read-only: each touched table is copied and written once,
    when first read."""

    def __init__(self, tables: Tables, writes: Sequence[Write] = (), cache: Mapping | None = None) -> None:
        self._tables, self._writes = tables, tuple(writes)
        self._cache: dict[tuple[str, str], tuple[tuple[int, ...] | None, Tensor | None]] = dict(cache or {})

    def then(self, writes: Iterable[Write]) -> TablesView:
        """The view after these writes too (the tables it has read and these do not write are not read again)."""
        writes = tuple(writes)
        touched = {(w.kind, w.name) for w in writes}
        kept = {key: v for key, v in self._cache.items() if key not in touched}
        return TablesView(self._tables, (*self._writes, *writes), kept)

    def _table(self, kind: str, name: str) -> tuple[tuple[int, ...] | None, Tensor | None]:
        key = (kind, name)
        if key not in self._cache:
            table = self._tables.table(kind, name)
            shape, values = table.shape, table.values
            for w in self._writes:
                if (w.kind, w.name) == key:
                    shape, values = _written(table, shape, values, w)
            self._cache[key] = (shape, values)
        return self._cache[key]

    def shape(self, name: str, kind: str = MULTIPLIERS) -> tuple[int, ...] | None:
        """The block's shape as the table of ``kind`` would know it (its values are not read: no copy)."""
        key = (kind, name)
        if key in self._cache:
            return self._cache[key][0]
        table = self._tables.table(kind, name)
        shape, allocated = table.shape, table.values is not None
        for w in self._writes:
            if (w.kind, w.name) == key and w.op != "rows":
                shape, allocated = _shape_after(table, shape, allocated, w)
        return shape

    def values(self, kind: str, name: str) -> Tensor | None:
        """The table in its internal layout ``(rows, *row)`` (``None``: not allocated); read it, never write it."""
        return self._table(kind, name)[1]

    def gather(self, kind: str, name: str, rows: Rows) -> Tensor:
        """The values of ``rows`` (zeros if the table is not allocated)."""
        values = self.values(kind, name)
        if values is None:
            return torch.zeros_like(rows.values)
        return values if rows.index is None else values.index_select(0, rows.index)

    def external(self, kind: str, name: str) -> Tensor:
        """The table in the block's own shape (a view)."""
        shape, values = self._table(kind, name)
        if values is None:
            raise RuntimeError(f"block {name!r}: its shape is not known yet (no residual given, no shape=)")
        return values.reshape(shape)  # type: ignore[arg-type]


def _shape_after(
    table: MultiplierTable, shape: tuple[int, ...] | None, allocated: bool, w: Write
) -> tuple[tuple[int, ...] | None, bool]:
    """``(shape, allocated)`` after an ``allocate`` or a ``load`` write, as :func:`_written` leaves them."""
    if w.op == "allocate":
        return (shape, True) if allocated else (w.shape, True)
    assert w.checked is not None
    if w.checked.values is not None:
        return w.checked.shape, True
    return table.block.shape, table.block.shape is not None


def _written(
    table: MultiplierTable, shape: tuple[int, ...] | None, values: Tensor | None, w: Write
) -> tuple[tuple[int, ...] | None, Tensor | None]:
    """``(shape, values)`` after ``w``, on copies: what :meth:`MultiplierTable` would hold."""
    block = table.block
    if w.op == "allocate":
        if values is None:
            shape = w.shape
            values = torch.zeros(table_shape(block, shape), dtype=block.dtype, device=table.device)  # type: ignore
        return shape, values
    if w.op == "load":
        assert w.checked is not None
        if w.checked.values is not None:
            return w.checked.shape, w.checked.values
        if block.shape is None:
            return None, None
        return block.shape, torch.zeros(table_shape(block, block.shape), dtype=block.dtype, device=table.device)
    assert values is not None and w.values is not None, f"block {w.name!r}: write to a table that is not allocated"
    if w.index is None:
        return shape, w.values.to(dtype=block.dtype, copy=True).reshape(values.shape)
    return shape, put_rows(values.clone(), w.index, w.values.to(values.dtype))


class Tables:
    """Every block's table of every kind.

    Args:
        blocks: The blocks, by name.
        device: Where the tables live.
        kinds: The kinds of table (``"multipliers"`` first; a method's own after it).
    """

    def __init__(self, blocks: Mapping[str, ConstraintBlock], device: torch.device, kinds: Sequence[str]) -> None:
        check_fit(blocks, device, len(kinds))
        self._tables = {kind: {n: MultiplierTable(b, device, kind) for n, b in blocks.items()} for kind in kinds}

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(self._tables)

    def table(self, kind: str, name: str) -> MultiplierTable:
        """One table, to read (its write methods are :meth:`apply`'s)."""
        return self._tables[kind][name]

    def shapes(self, kind: str = MULTIPLIERS) -> dict[str, tuple[int, ...] | None]:
        """Each block's full residual shape as the tables of ``kind`` know it."""
        return {n: t.shape for n, t in self._tables[kind].items()}

    def preview(self, writes: Sequence[Write] = ()) -> TablesView:
        """The tables after ``writes`` (none: as they are), read-only: how a method reads them (:class:`TablesView`)."""
        return TablesView(self, writes)

    def dump(self, kind: str) -> dict[str, Tensor | None]:
        """Copies of every table of ``kind`` in the blocks' shapes, for a state dict (``None``: not allocated)."""
        return {n: t.dump() for n, t in self._tables[kind].items()}

    def check(self, kind: str, saved: object, what: str | None = None, check_sign: bool = False) -> dict[str, Checked]:
        """A state dict's tables of ``kind`` (one per block, by name), checked; writes nothing.

        Raises:
            ValueError: another set of block names, or a value :meth:`MultiplierTable.check` refuses.
        """
        tables = self._tables[kind]
        if not isinstance(saved, Mapping) or set(saved) != set(tables):
            given = sorted(saved) if isinstance(saved, Mapping) else type(saved).__name__
            raise ValueError(f"state dict has {what or kind} of blocks {given}, this ALM has {sorted(tables)}")
        return {n: tables[n].check(v, check_sign=check_sign) for n, v in saved.items()}

    def initial(self, multipliers: Mapping[str, Tensor]) -> tuple[Write, ...]:
        """The loads of initial multipliers (of blocks with a declared shape), checked.

        Raises:
            KeyError, ValueError: an unknown block, a block without a declared shape, a tensor of another shape, or
                multipliers that :meth:`MultiplierTable.check` refuses.
        """
        writes = []
        for n, lam in multipliers.items():
            if n not in self._tables[MULTIPLIERS]:
                raise KeyError(f"unknown block {n!r}; blocks are {list(self._tables[MULTIPLIERS])}")
            table = self._tables[MULTIPLIERS][n]
            if table.shape is None:
                raise ValueError(f"block {n!r}: initial multipliers need a declared shape=")
            if not isinstance(lam, Tensor) or tuple(lam.shape) != table.shape:
                raise ValueError(f"block {n!r}: initial multipliers must be a tensor of shape {table.shape}")
            writes.append(Write.load(MULTIPLIERS, n, table.check(lam, "initial multipliers", check_sign=True)))
        return tuple(writes)

    def check_shapes(self, shapes: Mapping[str, tuple[int, ...]]) -> None:
        """An update's residuals have the shapes the tables have (a first :meth:`~lexalm.HierarchicalALM.lagrangian`
        may have set one since the update began)."""
        for name, shape in shapes.items():
            known = self._tables[MULTIPLIERS][name].shape
            if known is not None and tuple(shape) != known:
                raise ValueError(
                    f"block {name!r}: this outer update's residual has shape {tuple(shape)}, the block's is {known} "
                    "(set by a residual given since the update began); nothing was written"
                )

    def current(self, name: str, shape: tuple[int, ...]) -> Tensor:
        """A block's multipliers as they stand, zeros of ``shape`` where there are none yet."""
        table = self._tables[MULTIPLIERS][name]
        if table.values is not None:
            return table.values
        return torch.zeros(table_shape(table.block, shape), dtype=table.block.dtype, device=table.device)

    def norm(self, name: str) -> float:
        """:math:`\\lVert\\lambda\\rVert_2` of a block's multipliers (0 before any)."""
        values = self._tables[MULTIPLIERS][name].values
        return 0.0 if values is None else float(values.norm())

    def apply(self, writes: Iterable[Write]) -> None:
        """Write, in order (only :meth:`lexalm.HierarchicalALM._apply` calls this, with a checked plan's writes,
        outside ``torch.inference_mode``: every value is copied into the tables, so that none is an inference tensor,
        which a training step could not use)."""
        for w in writes:
            table = self._tables[w.kind][w.name]
            if w.op == "allocate":
                table.allocate(w.shape)  # type: ignore[arg-type]
            elif w.op == "load":
                table.load(w.checked)  # type: ignore[arg-type]
            else:
                table.write(w.index, w.values)  # type: ignore[arg-type]

    def to(self, device: torch.device) -> None:
        for tables in self._tables.values():
            for table in tables.values():
                table.to(device)


def memory(device: torch.device) -> int | None:
    """The memory of ``device`` in bytes: physical memory for the CPU, the card's for CUDA; ``None``: not known."""
    if device.type == "cpu" and hasattr(os, "sysconf"):
        try:
            return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            return None
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[1]
    return None


def check_fit(blocks: Mapping[str, ConstraintBlock], device: torch.device, kinds: int) -> None:
    """Refuse, before anything is allocated, a declared shape whose tables (``kinds`` of them, in the block's dtype)
    would not fit in the device's memory (where it is known).

    Raises:
        ValueError: naming the block, its shape and the bytes its tables would take.
    """
    total = memory(device)
    if total is None:
        return
    for name, block in blocks.items():
        if block.shape is None:
            continue
        size = kinds * math.prod(block.shape) * torch.empty(0, dtype=block.dtype).element_size()
        if size > total:
            raise ValueError(
                f"block {name!r}: shape {block.shape} takes {size:.4g} bytes in its {kinds} per-row table(s) of "
                f"{block.dtype} ({size / 2**30:.4g} GiB), more than the {total / 2**30:.4g} GiB of {device}; "
                "nothing was allocated (is the shape the number of rows you meant?)"
            )
