"""How much a row weighs per reduction (hand-computed values), and the warning when levels' weights invert."""

from __future__ import annotations

import pytest
import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones


def alm_of(*blocks):
    x = torch.zeros(1, requires_grad=True)
    return HierarchicalALM(torch.optim.SGD([x], lr=0.1), list(blocks), check_schedules=False)


def test_rows_by_index_estimate_the_full_term_under_every_reduction():
    """Rows 0 and 1 of a 4-row block, c = (1, 3), multipliers 0, penalty 2: each violated row adds (2/2) c^2, so
    the two rows' sum is 10. Their term estimates the full term: sum -> 10 * 4/2, mean -> 10 / 2, uniform ->
    mean * N_b/N (here N = 8, the other block's rows) = 5 * 4/8."""
    idx, c = torch.tensor([0, 1]), torch.tensor([1.0, 3.0])
    other = ConstraintBlock("big", cones.Zero(), shape=(8,), penalty=1.0)
    for reduction, want in (("sum", 20.0), ("mean", 5.0), ("uniform", 2.5)):
        alm = alm_of(ConstraintBlock("b", cones.Nonpositive(), shape=(4,), penalty=2.0, reduction=reduction), other)
        value = alm.lagrangian(
            torch.tensor(0.0), {"b": (c, idx), "big": (torch.zeros(0), torch.zeros(0, dtype=torch.long))}
        )
        assert float(value) == pytest.approx(want), reduction
        full = alm.lagrangian(torch.tensor(0.0), {"b": torch.tensor([1.0, 3.0, 0.0, 0.0]), "big": torch.zeros(8)})
        assert float(full) == pytest.approx({"sum": 10.0, "mean": 2.5, "uniform": 1.25}[reduction])


def test_uniform_weighs_every_row_of_every_block_alike():
    """Two blocks of 201 and 26 rows under 'uniform': a row of either weighs gamma / 201 (sum form / 201)."""
    big = ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(201,), penalty=3.0, reduction="uniform")
    small = ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(26,), penalty=3.0, reduction="uniform")
    alm = alm_of(big, small)
    value = alm.lagrangian(torch.tensor(0.0), {"cap": torch.ones(201), "floor": -torch.ones(26)})
    assert float(value) == pytest.approx((201 + 26) * 0.5 * 3.0 / 201)
