"""Plan: everything one change of an ALM's state writes, checked before any of it is written.

An outer update, a load, the first :meth:`~lexalm.HierarchicalALM.lagrangian`'s settling of the
weights, the initial multipliers and a move to another device are each planned first: every
check runs and every value is computed (a method's own writes included) into a frozen
:class:`Plan`. Then :meth:`HierarchicalALM._apply <lexalm.HierarchicalALM._apply>`, the only code
that writes an ALM's state, writes it in one order. An error while planning leaves the ALM as
it was; applying raises only where the ALM changed since the plan was made (its ``version``,
or a table's shape set since by a :meth:`~lexalm.HierarchicalALM.lagrangian`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from .problem import Settled
from .state import OuterState
from .tables import Write
from .update import Note

__all__ = ["KEEP", "Plan"]

KEEP: Any = type("Keep", (), {"__repr__": lambda self: "KEEP"})()
"""A plan's ``method`` when it leaves the method's state as it is (``None`` is a state)."""


@dataclass(frozen=True)
class Plan:
    """What one change writes, in the order :meth:`HierarchicalALM._apply <lexalm.HierarchicalALM._apply>` writes it.

    Attributes:
        version: The ALM's version the plan was checked against (an update or a load advances it).
        shapes: Residual shapes the tables must still have (a chunked update's; empty: none).
        optimizer: A base-optimizer state dict to load (a load's), first.
        device: Where to move the tables and penalties (``to``).
        settled: The weights to settle on, if they are not settled yet.
        writes: The tables' writes, in order (the update's multipliers, then the method's).
        outer: The new outer state (``None``: unchanged); an update, a load and a move give one.
        method: The method's new state (:data:`KEEP`: unchanged).
        penalties: The penalties in force from now on (``None``: unchanged).
        inner: Whether a new inner loop begins (an update or a load): the steps' gradient is forgotten.
        notes: The warnings to give once it is written.
    """

    version: int
    shapes: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    optimizer: Mapping[str, Any] | None = None
    device: torch.device | None = None
    settled: Settled | None = None
    writes: tuple[Write, ...] = ()
    outer: OuterState | None = None
    method: Any = KEEP
    penalties: Mapping[str, float] | None = None
    inner: bool = False
    notes: tuple[Note, ...] = ()
