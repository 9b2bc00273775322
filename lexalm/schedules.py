r"""Penalty schedules: plain callables ``i -> gamma_i`` of the outer iteration ``i`` (from 0).

Any callable works as a schedule; the classes here are small, picklable and
readable in a ``repr``. The outer counter lives in :class:`~lexalm.HierarchicalALM`,
never in a schedule, so a checkpoint holds no callable.

The theory (Theorem 1 of the paper, generalized to N levels) asks, on every
level, :math:`\sum_i \gamma_i = \infty`, and between successive levels
:math:`\gamma_{\text{low},i} / \gamma_{\text{high},i} \to 0`.
:func:`check_hierarchy` tests both numerically over a finite horizon.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from ._checks import finite_real

__all__ = [
    "Constant",
    "Geometric",
    "Harmonic",
    "Polynomial",
    "Scaled",
    "Schedule",
    "ScheduleWarning",
    "check_hierarchy",
    "default_schedules",
    "evaluate",
    "leaves",
    "penalty_at",
    "values",
]

HORIZON = 10_000
"""How far the construction-time checks look (outer iterations)."""

Schedule = Callable[[int], float]


class ScheduleWarning(UserWarning):
    r"""The penalty schedules contradict the conditions of the theory.

    Raised as a warning (once per construction) by :class:`~lexalm.HierarchicalALM` when
    :func:`check_hierarchy` finds that :math:`\sum_i\gamma_i` looks
    bounded on a block or that a ratio between successive levels is not falling.

    Example:
        >>> import warnings, torch
        >>> from lexalm import IALM, ConstraintBlock, HierarchicalALM, ScheduleWarning, cones
        >>> x = torch.zeros(1, requires_grad=True)
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     _ = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ...         ConstraintBlock("a", cones.Zero(), priority=0, penalty=15.0),
        ...         ConstraintBlock("b", cones.Zero(), priority=1, penalty=15.0)], method=IALM())
        >>> [w.category is ScheduleWarning for w in caught]
        [True]"""


@dataclass(frozen=True)
class Constant:
    r""":math:`\gamma_i = c`.

    Example:
        >>> from lexalm.schedules import Constant
        >>> Constant(15.0)(100)
        15.0
    """

    value: float

    def __call__(self, i: int) -> float:
        return float(self.value)


@dataclass(frozen=True)
class Harmonic:
    r""":math:`\gamma_i = c / (i + 1)`: the paper's :math:`\gamma_A` with :math:`c = 5`; :math:`\sum\gamma = \infty`.

    Example:
        >>> from lexalm.schedules import Harmonic
        >>> [Harmonic(5.0)(i) for i in range(3)]
        [5.0, 2.5, 1.6666666666666667]
    """

    scale: float

    def __call__(self, i: int) -> float:
        return self.scale / (i + 1)


@dataclass(frozen=True)
class Polynomial:
    r""":math:`\gamma_i = c\,(i + 1)^p`; :math:`\sum\gamma = \infty` iff :math:`p \ge -1`.

    Example:
        >>> from lexalm.schedules import Polynomial
        >>> [Polynomial(15.0, 1)(i) for i in range(3)]
        [15.0, 30.0, 45.0]
    """

    scale: float
    power: float

    def __call__(self, i: int) -> float:
        return self.scale * (i + 1) ** self.power


@dataclass(frozen=True)
class Geometric:
    r""":math:`\gamma_i = c\,r^i`, stopped at ``cap`` (an upper cap for :math:`r > 1`, a floor for :math:`r < 1`).

    With a cap the penalty is eventually constant, so a ratio of two such
    schedules stops falling: the lexicographic limit of Theorem 1 then no
    longer holds exactly.

    Example:
        >>> from lexalm.schedules import Geometric
        >>> [Geometric(1.0, 10.0, cap=500.0)(i) for i in range(4)]
        [1.0, 10.0, 100.0, 500.0]
    """

    scale: float
    ratio: float
    cap: float | None = None

    def __call__(self, i: int) -> float:
        if self.cap is not None:
            log_value = math.log(self.scale) + i * math.log(self.ratio)
            log_cap = math.log(self.cap)
            if (log_value >= log_cap) if self.ratio >= 1 else (log_value <= log_cap):
                return float(self.cap)
        try:
            return self.scale * self.ratio**i
        except OverflowError:
            return math.inf


@dataclass(frozen=True)
class Scaled:
    r""":math:`\gamma_i = f\,s(i)`: another schedule times a constant factor.

    Example:
        >>> from lexalm.schedules import Harmonic, Scaled
        >>> Scaled(Harmonic(5.0), 2.0)(4)
        2.0
    """

    schedule: Schedule
    factor: float

    def __call__(self, i: int) -> float:
        return self.factor * float(self.schedule(i))


def default_schedules(num_levels: int) -> list[Schedule]:
    r"""The default penalty of each level, highest priority first (before :func:`lexalm.weights.level_factors`).

    One level: :math:`\gamma = 15`. With :math:`N \ge 2` levels, level :math:`p < N-1` gets
    :math:`15\,(i+1)^{2(N-1-p)}` and the lowest level :math:`5/(i+1)`: every level has
    :math:`\sum\gamma=\infty`; the ratio of the lowest level's penalty to the one above falls like
    :math:`1/(3(i+1)^3)` and between higher levels like :math:`(i+1)^{-2}`, so that a feasible level above an
    infeasible one keeps a violation of :math:`\nu/(3(i+1)^3)` after :math:`i` outer iterations, not the
    :math:`\nu/(3(i+1))` of the paper's 15 | 5/(i+1). The theory page gives the measurements behind the
    choice (and where it falls short).

    Example:
        >>> from lexalm.schedules import default_schedules
        >>> [s(0) for s in default_schedules(3)], [s(1) for s in default_schedules(3)]
        ([15.0, 15.0, 5.0], [240.0, 60.0, 2.5])
    """
    if num_levels < 1:
        raise ValueError(f"need at least one level, got {num_levels}")
    if num_levels == 1:
        return [Constant(15.0)]
    high: list[Schedule] = [Polynomial(15.0, 2 * (num_levels - 1 - p)) for p in range(num_levels - 1)]
    return [*high, Harmonic(5.0)]


def penalty_at(schedule: Schedule, i: int, name: str = "?") -> float:
    """``schedule(i)`` as a float, checked: a real number (not a string), positive and finite.

    Raises:
        ValueError: naming the block and ``i`` when the schedule raises or its value is not a positive finite
            number.

    Example:
        >>> from lexalm.schedules import Harmonic, penalty_at
        >>> penalty_at(Harmonic(5.0), 4, "total_acc")
        1.0
    """
    try:
        value = schedule(i)
    except Exception as err:
        raise ValueError(f"block {name!r}: penalty schedule failed at i={i}: {type(err).__name__}: {err}") from err
    try:
        number = finite_real(value, "penalty")
    except (TypeError, ValueError):
        number = math.nan
    if not number > 0:
        raise ValueError(
            f"block {name!r}: penalty schedule gives {value!r} at outer iteration i={i}; "
            "penalties must be positive and finite real numbers"
        )
    return number


def values(schedule: Schedule, horizon: int = HORIZON, name: str = "?") -> tuple[float, ...]:
    """``penalty_at(schedule, i)`` for ``i`` in ``[0, horizon)``, checked; computed once per schedule and horizon
    (a schedule that hashes, as every class here does: the checks of many ALMs with the default schedules, a
    :class:`~lexalm.Batch`'s, cost one evaluation).

    Raises:
        ValueError: as :func:`penalty_at`, at the first ``i`` it refuses.

    Example:
        >>> from lexalm.schedules import Harmonic, values
        >>> values(Harmonic(5.0), 3)
        (5.0, 2.5, 1.6666666666666667)
    """
    if isinstance(schedule, Scaled):  # the inner schedule's values, scaled: one evaluation serves every factor
        return tuple(schedule.factor * v for v in values(schedule.schedule, horizon, name))
    try:
        return _cached(schedule, horizon)
    except TypeError:  # (unhashable)
        return _values(schedule, horizon, name)
    except ValueError:  # (refused somewhere: said again, naming the block)
        return _values(schedule, horizon, name)


def _values(schedule: Schedule, horizon: int, name: str) -> tuple[float, ...]:
    return tuple(penalty_at(schedule, i, name) for i in range(horizon))


@functools.lru_cache(maxsize=32)
def _cached(schedule: Schedule, horizon: int) -> tuple[float, ...]:
    return _values(schedule, horizon, "?")


def leaves(schedule: Schedule, dtype: object, horizon: int = HORIZON) -> int | None:
    """The first outer iteration within ``horizon`` at which ``schedule`` leaves what a ``dtype`` (a floating
    ``torch.dtype``) holds (below its smallest normal number or above its largest), or ``None``; once per schedule
    and dtype. A schedule :func:`penalty_at` refuses within the horizon raises ``ValueError``.

    Example:
        >>> import torch
        >>> from lexalm.schedules import Polynomial, leaves
        >>> leaves(Polynomial(15.0, 18), torch.float32), leaves(Polynomial(15.0, 18), torch.float64)
        (118, None)
    """
    try:
        return _leaves(schedule, dtype, horizon)
    except TypeError:  # (unhashable)
        return _leaves.__wrapped__(schedule, dtype, horizon)


@functools.lru_cache(maxsize=32)
def _leaves(schedule: Schedule, dtype: object, horizon: int) -> int | None:
    import torch  # (the schedules module needs no torch otherwise)

    limits = torch.finfo(dtype)  # type: ignore[arg-type]
    return next((i for i, v in enumerate(values(schedule, horizon)) if not limits.tiny <= v <= limits.max), None)


@functools.lru_cache(maxsize=32)
def _sums(schedule: Schedule, horizon: int, tail: int) -> tuple[float, float]:
    v = values(schedule, horizon)
    return math.fsum(v[:tail]), math.fsum(v[tail:])


def _hashable(schedule: Schedule) -> bool:
    try:
        hash(schedule)
    except TypeError:
        return False
    return True


def evaluate(schedule: Schedule, i: int, name: str = "?") -> float:
    """Deprecated name of :func:`penalty_at`."""
    warnings.warn("lexalm.schedules.evaluate is now penalty_at", DeprecationWarning, stacklevel=2)
    return penalty_at(schedule, i, name)


def check_hierarchy(levels: Sequence[Sequence[tuple[str, Schedule]]], horizon: int = HORIZON) -> list[str]:
    r"""Numerical checks of the theory's conditions over ``horizon`` outer iterations.

    Args:
        levels: Per level, highest priority first, the ``(block name, schedule)`` pairs.
        horizon: How far to look.

    Returns:
        One message per condition that looks violated (empty if none):

        * :math:`\sum_i\gamma_i` looks bounded on a block: the sum over
          ``[horizon/10, horizon)`` adds less than 1% to the sum before it;
        * a ratio :math:`\gamma_{\text{low}}/\gamma_{\text{high}}` between
          successive levels (largest penalty below over smallest above) is not
          falling toward 0: over the last decade of the horizon it shrinks by
          less than 1%.
        * a schedule gives a non-positive or non-finite value within the horizon.

    Example:
        >>> from lexalm.schedules import Constant, Harmonic, check_hierarchy
        >>> check_hierarchy([[("high", Constant(15.0))], [("low", Harmonic(5.0))]])
        []
        >>> len(check_hierarchy([[("high", Constant(15.0))], [("low", Constant(15.0))]]))
        1
    """
    msgs: list[str] = []
    tail = max(horizon // 10, 1)
    levels_values: list[list[tuple[float, ...]]] = []
    for level in levels:
        vals = []
        for name, sched in level:
            try:
                v = values(sched, horizon, name)
            except ValueError as err:
                msgs.append(str(err))
                return msgs
            head, rest = _sums(sched, horizon, tail) if _hashable(sched) else (math.fsum(v[:tail]), math.fsum(v[tail:]))
            if rest < 0.01 * head:
                msgs.append(
                    f"block {name!r}: the penalty sum looks bounded (sum over i<{tail}: {head:.4g}, "
                    f"over {tail}<=i<{horizon}: {rest:.4g}); the theory needs sum(gamma) = inf"
                )
            vals.append(v)
        levels_values.append(vals)
    for p in range(len(levels_values) - 1):
        hi = [min(v[i] for v in levels_values[p]) for i in (tail - 1, -1)]  # the smallest penalty above, at two i
        lo = [max(v[i] for v in levels_values[p + 1]) for i in (tail - 1, -1)]  # the largest below
        early, late = lo[0] / hi[0], lo[1] / hi[1]
        if late > 0.99 * early:
            msgs.append(
                f"levels {p} and {p + 1}: the penalty ratio low/high is not falling toward 0 "
                f"({early:.4g} at i={tail - 1}, {late:.4g} at i={horizon - 1}); without that the "
                "limit is not lexicographic, the levels act as one weighted level"
            )
    return msgs
