"""ConstraintBlock: the declaration of one block of constraints."""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import get_args

import torch

from ._checks import positive_finite
from .cones import ConvexSet
from .functional import Reduction
from .schedules import Constant, Schedule

__all__ = ["ConstraintBlock"]


@dataclass(frozen=True, eq=False)
class ConstraintBlock:
    r"""A block of constraints :math:`C(u) \in \mathcal K` with a priority and a penalty schedule.

    Args:
        name: Unique name; residuals and reports are keyed by it.
        cone: The cone or set :math:`\mathcal K` (see :mod:`lexalm.cones`).
        priority: 0 is the most important; blocks of equal priority form one
            level. Only the order of priorities matters.
        penalty: A positive float (constant) or a callable ``i -> gamma_i`` of
            the outer iteration. ``None`` takes the default of the block's level
            (:func:`lexalm.schedules.default_schedules`).
        shape: Shape of the full residual :math:`C(u)`. Dim 0 indexes rows
            when the shape has more dims than the cone acts on (e.g. ``(n,)``
            for ``Nonpositive``, ``(n, 1 + d)`` for ``SecondOrder``); rows
            can then be given by index, one multiplier per row. ``None``: taken
            from the first full residual given.
        reduction: ``"mean"`` (default) divides the block's term by the number
            of rows given; ``"sum"`` is the paper's formula as written;
            ``"uniform"`` weighs every row of every block alike (see
            :mod:`lexalm.weights`).
        dtype: Dtype of the multiplier table, float32 or float64 (default: the
            default float dtype now). Lower-precision residuals are upcast to it;
            the math of a higher-precision residual is done in its own dtype.

    Example:
        >>> from lexalm import ConstraintBlock, cones, schedules
        >>> b = ConstraintBlock("acc", cones.Nonpositive(), priority=1, penalty=schedules.Harmonic(5), shape=(320,))
        >>> b.has_rows(b.shape), b.reduction
        (True, 'mean')
    """

    name: str
    cone: ConvexSet
    priority: int = 0
    penalty: float | Schedule | None = None
    shape: tuple[int, ...] | None = None
    reduction: Reduction = "mean"
    dtype: torch.dtype | None = field(default=None)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(f"block name must be a non-empty string without '/', got {self.name!r}")
        where = f"block {self.name!r}"
        if not isinstance(self.cone, ConvexSet):
            raise TypeError(f"{where}: cone must be a lexalm.cones.ConvexSet, got {type(self.cone).__name__}")
        if isinstance(self.priority, bool) or not isinstance(self.priority, numbers.Integral):
            raise TypeError(f"{where}: priority must be an int, got {self.priority!r}")
        object.__setattr__(self, "priority", int(self.priority))
        if self.reduction not in get_args(Reduction):
            raise ValueError(f"{where}: reduction must be 'uniform', 'mean' or 'sum', got {self.reduction!r}")
        penalty = self.penalty
        if isinstance(penalty, numbers.Real) and not isinstance(penalty, bool):
            object.__setattr__(self, "penalty", Constant(positive_finite(penalty, f"{where}: penalty")))
        elif penalty is not None and not callable(penalty):
            raise TypeError(f"{where}: penalty must be a float, a callable i -> float, or None")
        if self.shape is not None:
            if not isinstance(self.shape, (tuple, list, torch.Size)) or not all(
                isinstance(s, numbers.Integral) and not isinstance(s, bool) and s >= 0 for s in self.shape
            ):
                raise ValueError(f"{where}: shape must be a tuple of non-negative ints, got {self.shape!r}")
            shape = tuple(int(s) for s in self.shape)
            try:
                self.cone.check_shape(shape)
            except ValueError as err:
                raise ValueError(f"{where}: {err}") from None
            object.__setattr__(self, "shape", shape)
        dtype = torch.get_default_dtype() if self.dtype is None else self.dtype
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"{where}: dtype must be a floating torch.dtype, got {self.dtype!r}")
        if torch.finfo(dtype).bits < 32:
            raise TypeError(
                f"{where}: multiplier tables cannot be {dtype} (the default dtype when dtype=None): they accumulate "
                "increments over many outer updates, which half precision rounds away or overflows; use "
                "dtype=torch.float32 or float64 (half-precision residuals, e.g. under autocast, are upcast to it)"
            )
        object.__setattr__(self, "dtype", dtype)

    def has_rows(self, shape: tuple[int, ...]) -> bool:
        """Whether a residual of ``shape`` has a row dim (more dims than the cone acts on)."""
        return len(shape) > self.cone.event_ndim
