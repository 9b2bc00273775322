"""How much a row weighs per reduction (hand-computed values), and the warning when levels' weights invert."""

from __future__ import annotations

import warnings

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, ScheduleWarning, cones, schedules


def alm_of(*blocks):
    x = torch.zeros(1, requires_grad=True)
    return HierarchicalALM(torch.optim.SGD([x], lr=0.1), list(blocks), check_schedules=False, method=IALM())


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


def _row_weights(alm, shapes, i):
    """d lagrangian / d c for a violated row (c = 1, multipliers 0) of every block at outer iteration i."""
    while alm.outer_iteration < i:  # feasible rows (c = -1) keep the multipliers at 0
        alm.update_multipliers({n: -torch.ones(s) for n, s in shapes.items()})
    c = {n: torch.ones(s, requires_grad=True) for n, s in shapes.items()}
    alm.lagrangian(torch.tensor(0.0), c).backward()
    return {n: float(t.grad.reshape(-1)[0]) for n, t in c.items()}


@pytest.mark.parametrize("reduction", ["mean", "sum", "uniform"])
@pytest.mark.parametrize("high, low", [(201, 1), (1, 201), (10**6, 1), (1, 10**6), (26, 201), (201, 26)])
def test_default_weights_never_invert_levels_whatever_the_row_counts(high, low, reduction):
    """A row of the lower level weighs at most the schedules' ratio times a row of the level above, by the
    Lagrangian's own gradient, for row counts from 1 to 10^6 (the default 15 (i+1)^2 | 5/(i+1))."""
    shapes = {"high": (high,), "low": (low,)}
    alm = alm_of(
        ConstraintBlock("high", cones.Nonpositive(), priority=0, shape=(high,), reduction=reduction),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(low,), reduction=reduction),
    )
    hi, lo = schedules.default_schedules(2)
    for i in (0, 1, 5):
        w = _row_weights(alm, shapes, i)
        assert w["low"] / w["high"] <= lo(i) / hi(i) * (1 + 1e-6), (i, w)
        if reduction in ("sum", "uniform") or low <= high:  # else (mean, more rows below) they weigh less yet
            assert w["low"] / w["high"] == pytest.approx(lo(i) / hi(i), rel=1e-6)


def test_minibatch_rows_weigh_as_the_full_residual_on_average():
    """Indexed rows: the expected gradient over random minibatches equals the full residual's (mean and sum)."""
    for reduction in ("mean", "sum"):
        block = ConstraintBlock("b", cones.Nonpositive(), shape=(100,), penalty=2.0, reduction=reduction)
        alm = alm_of(block)
        full = torch.ones(100, requires_grad=True)
        alm.lagrangian(torch.tensor(0.0), {"b": full}).backward()
        g = torch.Generator().manual_seed(0)
        total = torch.zeros(100)
        draws = 2000
        for _ in range(draws):
            idx = torch.randperm(100, generator=g)[:10]
            rows = torch.ones(10, requires_grad=True)
            alm.lagrangian(torch.tensor(0.0), {"b": (rows, idx)}).backward()
            total.index_add_(0, idx, rows.grad)
        assert float(total.sum() / draws) == pytest.approx(float(full.grad.sum()), rel=1e-5), reduction  # exact
        assert torch.allclose(total / draws, full.grad, rtol=0.3), reduction  # per row, up to sampling noise


def test_given_penalties_that_invert_levels_get_a_warning_that_says_until_when():
    """15 | 5/(i+1) under 'mean' with 201 rows over 1 row: a low row weighs 5/(i+1) against 15/201 above, more
    until 5/(i+1) < 15/201, i.e. until outer iteration 67."""
    cap = ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(201,), penalty=15.0)
    eq = ConstraintBlock("eq", cones.Zero(), priority=1, shape=(1,), penalty=schedules.Harmonic(5.0))
    with pytest.warns(
        ScheduleWarning, match=r"levels 0 and 1.*'eq' \(1 row.*'cap' \(201 rows.*until outer iteration 67"
    ):
        HierarchicalALM(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1), [cap, eq], method=IALM())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the defaults, and 'sum', never warn
        alm_of(ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(201,)),
               ConstraintBlock("eq", cones.Zero(), priority=1, shape=(1,)))  # fmt: skip
        HierarchicalALM(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1), [
            ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(201,), reduction="sum"),
            ConstraintBlock("eq", cones.Zero(), priority=1, shape=(1,), reduction="sum")], method=IALM())  # fmt: skip


def test_an_undeclared_shape_settles_the_factors_at_the_first_lagrangian():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("cap", cones.Nonpositive(), priority=0),
                          ConstraintBlock("eq", cones.Zero(), priority=1, shape=(1,))], method=IALM())  # fmt: skip
    assert alm.penalty("eq") == 5.0  # the cap's rows are not known yet
    alm.lagrangian(torch.tensor(0.0), {"cap": torch.zeros(201), "eq": torch.zeros(1)})
    assert alm.penalty("eq") == pytest.approx(5.0 / 201)


def test_a_block_of_no_rows_weighs_nothing_in_the_defaults():
    """Level 0: 10 rows, level 1: 1000 rows (its rows weigh less under 'mean': factor 1, penalty 5). A block of
    shape (0,) on level 1 has no row to weigh; before, it weighed gamma (as one row) and cut level 1's default
    penalty to 0.5 (the factor (1/10) / 1)."""

    def alm(*extra):
        return alm_of(ConstraintBlock("high", cones.Nonpositive(), priority=0, shape=(10,)),
                      ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(1000,)), *extra)  # fmt: skip

    assert alm().penalty("low") == pytest.approx(5.0)
    with_empty = alm(ConstraintBlock("none", cones.Nonpositive(), priority=1, shape=(0,)))
    assert with_empty.penalty("low") == pytest.approx(5.0) and with_empty.penalty("none") == pytest.approx(5.0)
