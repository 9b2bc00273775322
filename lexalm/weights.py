r"""How much one row of each block weighs in the Lagrangian, and whether the levels' weights keep their order.

The theory compares levels row by row: in the sum form each row of a block with
penalty :math:`\gamma` weighs :math:`\gamma`, and the limit is lexicographic when the
ratio of a row's weight on a level to a row's weight on the level above tends to 0.
A block's ``reduction`` scales its rows (with :math:`N_b` the block's rows and
:math:`N` the most rows of any block of the ALM):

========== ================================ ==========================================
reduction  a row's weight                   for
========== ================================ ==========================================
mean       :math:`\gamma / N_b`             the default: a block averaged on its own (its
                                            rows weigh more the fewer they are; the
                                            default penalties make up for it, see
                                            :func:`level_factors`)
uniform    :math:`\gamma / N`               every row of every block alike, so levels
                                            compare as their schedules say
sum        :math:`\gamma`                   the paper's formula as written
========== ================================ ==========================================

For a single block ``uniform`` and ``mean`` coincide. A block of no rows (shape
``(0, ...)``) weighs nothing and takes no part in the comparisons below. With rows given by index (a
minibatch of :math:`R` of them, a uniform sample of the block's rows), the block's
term is an unbiased estimate of its full term: the mean over the :math:`R` rows
times :math:`N_b/N` under ``uniform``, the mean under ``mean``, the sum times
:math:`N_b/R` under ``sum`` — so that the inner problem has the penalty the
multiplier update uses.

A *dense* residual that is itself estimated from the minibatch is another matter: a
row that is a group's mean over the batch's samples, :math:`\hat c = c + e` with
:math:`\mathbb E\,e = 0`, gives a squared penalty whose expectation is
:math:`\lVert c\rVert^2 + \operatorname{Var} e` where the row is violated: the inner
problem then pushes the constraint further than the full-data one asks (by the
estimate's variance, which falls only like one over the batch's samples of the group)
and the multipliers settle for a different problem. Give such a row its full-data value
(a statistic kept beside the model), or write the constraint per sample and give the
samples' rows by index.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Mapping, Sequence

import torch

from .block import ConstraintBlock
from .schedules import HORIZON, Schedule, values

__all__ = ["inversions", "level_factors", "level_rates", "reference_rows", "row_weight", "table_rows", "term_scale"]


def table_rows(block: ConstraintBlock, shape: tuple[int, ...]) -> int:
    """How many rows (multipliers' rows) a block of full residual ``shape`` has: 1 without a row dim."""
    return shape[0] if block.has_rows(shape) else 1


def reference_rows(blocks: Mapping[str, ConstraintBlock], shapes: Mapping[str, tuple[int, ...] | None]) -> int | None:
    """:math:`N`, the most rows of any block (at least 1); ``None`` while a block's shape is unknown."""
    if any(shapes.get(n) is None for n in blocks):
        return None
    return max(1, *(table_rows(b, shapes[n]) for n, b in blocks.items()))  # type: ignore[arg-type]


def term_scale(block: ConstraintBlock, given: int, rows: int, reference: int, indexed: bool) -> float:
    """The factor on a block's term as the functional core reduces it (the mean of the ``given`` rows for
    ``uniform`` and ``mean``, their sum for ``sum``), so that rows given by index estimate the full term."""
    if block.reduction == "uniform":
        return rows / reference
    if block.reduction == "sum" and indexed:
        return rows / max(given, 1)
    return 1.0


def row_weight(block: ConstraintBlock, penalty: float, rows: int, reference: int) -> float:
    """The weight of one of the block's rows in the Lagrangian (the sum form's penalty of that row)."""
    if block.reduction == "sum":
        return penalty
    return penalty / max(reference if block.reduction == "uniform" else rows, 1)


def level_factors(
    levels: Sequence[Sequence[str]],
    blocks: Mapping[str, ConstraintBlock],
    rows: Mapping[str, int],
) -> list[float]:
    r"""The factor on each level's default penalty that keeps a row from outweighing a row of the level above.

    With :math:`s_b` a row's weight per unit penalty (:func:`row_weight` at penalty 1), the top level gets
    :math:`m_0 = 1` and each level below :math:`m_{p+1} = m_p\min(1, \min_{b\in p} s_b / \max_{b'\in p+1} s_{b'})`:
    then a row's weight on a level over a row's weight on the level above is at most the ratio of their
    schedules, whatever the blocks' row counts. Only lower levels are scaled, and only down: no block ever
    weighs more than its own reduction gives it. Under ``"mean"``, a level of 26 rows below a level of 201 gets
    26/201 of its schedule (its rows then weigh what a row above weighs, times the schedules' ratio).

    Blocks of no rows are left out (a level of none passes its factor on). A level of given penalties passes
    its factor on too (it is not applied there): the levels below it only get lighter, never inverted by it.

    Example:
        >>> from lexalm import ConstraintBlock, cones
        >>> from lexalm.weights import level_factors
        >>> blocks = {"cap": ConstraintBlock("cap", cones.Nonpositive()), "floor": ConstraintBlock("floor",
        ...           cones.Nonnegative(), priority=1)}
        >>> [round(m, 4) for m in level_factors([["cap"], ["floor"]], blocks, {"cap": 201, "floor": 26})]
        [1.0, 0.1294]
    """
    unit = _weights(levels, blocks, dict.fromkeys(rows, 1.0), rows)
    out = [1.0] * len(levels)
    above: tuple[float, float] | None = None  # the nearest level above with rows: its lightest row, its factor
    for p, here in enumerate(unit):
        if above is not None:
            out[p] = above[1] * (min(1.0, above[0] / max(here.values())) if here else 1.0)
        if here:
            above = (min(here.values()), out[p])
    return out


def level_rates(
    levels: Sequence[Sequence[str]],
    blocks: Mapping[str, ConstraintBlock],
    penalties: Mapping[str, float],
    rows: Mapping[str, int],
) -> list[tuple[float, ...]]:
    """Each level's rates (:mod:`lexalm.status`) in an inner loop with ``penalties``.

    A level's rates: the ratio of a row's largest weight on the level below to a row's smallest weight on this one
    (its lag behind the level below) and the same ratio from the level above (the lag of the level above, which
    moves this one's residual), for the neighbours it has among the levels with rows; none for a single level.
    """
    weights = _weights(levels, blocks, penalties, rows)
    live = [k for k, w in enumerate(weights) if w]
    out: list[tuple[float, ...]] = [() for _ in levels]
    for k, j in itertools.pairwise(live):  # a level, and the next one with rows below it
        r = max(weights[j].values()) / min(weights[k].values())
        out[k] = (r, *out[k])  # to the level below first
        out[j] = (*out[j], r)
    return out


def inversions(
    levels: Sequence[Sequence[str]],
    blocks: Mapping[str, ConstraintBlock],
    schedules: Mapping[str, Schedule],
    rows: Mapping[str, int],
    horizon: int = HORIZON,
    allowed: int = 3,
) -> list[str]:
    """Successive levels (among those with rows) whose row weights are inverted (a row below weighs at least as much as
    a row above) at an outer iteration past the first ``allowed`` within ``horizon``; one message per pair, saying which
    blocks and until when.

    Example:
        >>> from lexalm import ConstraintBlock, cones, schedules
        >>> from lexalm.weights import inversions
        >>> cap = ConstraintBlock("cap", cones.Nonpositive(), priority=0, penalty=15.0, reduction="mean")
        >>> floor = ConstraintBlock("floor", cones.Nonnegative(), priority=1, penalty=schedules.Harmonic(5.0),
        ...                         reduction="mean")
        >>> blocks = {"cap": cap, "floor": floor}
        >>> sched = {n: b.penalty for n, b in blocks.items()}
        >>> print(inversions([["cap"], ["floor"]], blocks, sched, {"cap": 201, "floor": 1})[0])  # doctest: +ELLIPSIS
        levels 0 and 1: a row of 'floor' (1 row, reduction 'mean') weighs at least as much as a row of 'cap' ...
    """
    # per level with rows, per outer iteration: its lightest row's weight and block, its heaviest row's and block
    # (ties as min((weight, name)) and max((weight, name)) break them: by the name)
    reference = max(1, *rows.values())
    extremes = []
    for level in levels:
        names = sorted(n for n in level if rows[n] > 0)
        if not names:
            continue
        w = torch.stack([_row_weights(blocks[n], schedules[n], horizon, rows[n], reference) for n in names])
        light, at_light = w.min(dim=0)  # (the first minimal: the smallest name)
        heavy, at_heavy = w.flip(0).max(dim=0)  # (the first maximal of the reversed names: the largest name)
        extremes.append((light, at_light, heavy, at_heavy, names))
    live = [k for k, level in enumerate(levels) if any(rows[n] > 0 for n in level)]
    out = []
    for (p, below), above, under in zip(itertools.pairwise(live), extremes, extremes[1:]):
        where = (under[2] >= above[0]).nonzero()[:, 0]
        if not where.numel() or int(where[-1]) < allowed:
            continue
        first, last = int(where[0]), int(where[-1])
        high, h = float(above[0][first]), above[4][int(above[1][first])]
        low, lo = float(under[2][first]), under[4][-1 - int(under[3][first])]
        until = f"until outer iteration {last + 1}" if last < horizon - 1 else f"for all {horizon} iterations checked"
        out.append(
            f"levels {p} and {below}: a row of {lo!r} ({_rows(rows[lo])}, reduction {blocks[lo].reduction!r}) "
            f"weighs at least as much as a row of {h!r} ({_rows(rows[h])}, reduction {blocks[h].reduction!r}) "
            f"{until} ({low / high:.3g} times as much at first): the lower level is not lighter than the higher "
            "one; use reduction='uniform' or penalties that fall faster below"
        )
    return out


def _row_weights(block: ConstraintBlock, schedule: Schedule, horizon: int, rows: int, reference: int) -> torch.Tensor:
    """:func:`row_weight` at each of the schedule's first ``horizon`` penalties, as a float64 tensor (the same
    divisions, so the same values)."""
    penalty = _penalties(schedule, horizon, block.name)
    if block.reduction == "sum":
        return penalty
    return penalty / max(reference if block.reduction == "uniform" else rows, 1)


def _penalties(schedule: Schedule, horizon: int, name: str) -> torch.Tensor:
    try:
        return _tensor(schedule, horizon)
    except (TypeError, ValueError):  # (unhashable, or refused: said again, naming the block)
        return torch.tensor(values(schedule, horizon, name), dtype=torch.float64)


@functools.lru_cache(maxsize=32)
def _tensor(schedule: Schedule, horizon: int) -> torch.Tensor:
    return torch.tensor(values(schedule, horizon), dtype=torch.float64)


def _weights(
    levels: Sequence[Sequence[str]],
    blocks: Mapping[str, ConstraintBlock],
    penalties: Mapping[str, float],
    rows: Mapping[str, int],
) -> list[dict[str, float]]:
    """Each level's blocks with rows, and the weight of one of their rows at ``penalties``."""
    reference = max(1, *rows.values())
    return [
        {n: row_weight(blocks[n], penalties[n], rows[n], reference) for n in level if rows[n] > 0} for level in levels
    ]


def _rows(n: int) -> str:
    return f"{n} row" if n == 1 else f"{n} rows"
