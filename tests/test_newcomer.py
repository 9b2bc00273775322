"""A newcomer's first mistakes get errors that name the block, what was given and the fix, and reports that explain
themselves (issue: a newcomer's first hour)."""

from __future__ import annotations

import warnings

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, StagedALM, cones
from lexalm.report import BlockReport, LevelReport, Report


def _box_alm(rows: int = 2000) -> HierarchicalALM:
    w = torch.zeros(3, requires_grad=True)
    return HierarchicalALM(
        torch.optim.Adam([w], lr=0.01), [ConstraintBlock("box", cones.Box(-1.0, 1.0), shape=(rows,))]
    )


def test_a_minibatch_residual_without_its_index_is_told_to_give_its_index():
    alm = _box_alm()
    with pytest.raises(ValueError, match=r"block 'box': residual has shape \(100,\).*\(2000,\).*pair \(rows, index\)"):
        alm.lagrangian(torch.zeros(()), {"box": torch.zeros(100)})
    assert alm.outer_iteration == 0
    alm.lagrangian(torch.zeros(()), {"box": (torch.zeros(100), torch.arange(100))})  # the fix works


def test_a_residual_of_another_shape_gets_no_minibatch_hint():
    alm = _box_alm(10)
    with pytest.raises(ValueError, match=r"shape \(12,\), the block's shape is \(10,\)$"):  # more rows: no minibatch
        alm.lagrangian(torch.zeros(()), {"box": torch.zeros(12)})


def test_staged_alm_refuses_a_method_naming_the_fix():
    x = torch.zeros(1, requires_grad=True)
    with pytest.raises(TypeError, match=r"StagedALM takes no method=.*HierarchicalALM\(optimizer, blocks"):
        StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), shape=(1,))], method=IALM())


def test_a_table_that_cannot_fit_is_refused_before_allocation_with_its_size():
    x = torch.zeros(1, requires_grad=True)
    block = ConstraintBlock("box", cones.Box(-1.0, 1.0), shape=(10**12,))
    # 10^12 rows x 4 bytes x 4 tables (the default's multipliers, shifts, estimates and rows seen) = 1.6e13 bytes
    with pytest.raises(ValueError, match=r"block 'box': shape \(1000000000000,\) takes 1\.6e\+13 bytes"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block])
    with pytest.raises(ValueError, match=r"takes 4e\+12 bytes in its 1 per-row table"):  # the paper's: multipliers only
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block], method=IALM())


def _level(status: str, error: float) -> LevelReport:
    b = BlockReport("cap", 0, 0, 150.0, 3, 0.5, 0.4, 0.3, 0.2, 1.0)
    return LevelReport(0, 0, (b,), status, 0.277, error, 0.1, error)


def test_a_level_without_a_fit_says_no_estimate_yet():
    text = str(Report(1, (_level("not settled", float("inf")),), 1e-3, "last update"))
    assert "its limit no estimate yet" in text and "± inf" not in text


def test_the_status_line_says_its_interval_is_the_largest_row_s():
    text = str(Report(9, (_level("infeasible", 0.01),), 1e-3, "last update"))
    # the table's shift 2-norm 0.3 beside the largest row's 0.2 and the limit 0.277 ± 0.01 of that largest row
    assert "(shift ≈ 0.3, 2-norms over its rows); largest row shift 0.2, its limit 0.277 ± 0.01" in text
    assert "the interval is the largest row's" in text


def _one_block(scale: float, **kw) -> tuple[torch.Tensor, HierarchicalALM]:
    x = torch.zeros(2, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("cap", cones.Nonpositive(), shape=(2,))], **kw)
    return torch.tensor([1.0, -1.0]) * scale, alm


SMALL = r"every block's residuals are at most 0\.001, within 10"
LARGE = r"block\(s\) \['cap'\] have residuals up to 1e\+04, over 1e\+06"


@pytest.mark.parametrize(("scale", "says"), [(1e-3, SMALL), (1e4, LARGE)])
def test_a_residual_scale_that_makes_the_default_tolerance_meaningless_is_warned_once(scale, says):
    r, alm = _one_block(scale)
    with pytest.warns(UserWarning, match=says + r" times the default feasibility_tol=0\.001 at the start"):
        alm.lagrangian(torch.zeros(()), {"cap": r})
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        alm.lagrangian(torch.zeros(()), {"cap": r})  # the first lagrangian only
        alm.update_multipliers({"cap": r})


@pytest.mark.parametrize("scale", [1.0, 0.05, 1e2])
def test_residuals_of_a_sensible_scale_give_no_warning(scale):
    r, alm = _one_block(scale)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        alm.lagrangian(torch.zeros(()), {"cap": r})


def test_a_tolerance_given_is_never_second_guessed():
    r, alm = _one_block(1e-3, feasibility_tol=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        alm.lagrangian(torch.zeros(()), {"cap": r})


def test_an_equality_solved_by_the_first_inner_loop_is_no_sign_of_a_small_scale():
    """min (w - 2)^2 + (b - 1)^2 s.t. w + b = 3 (a red team's case): the first update sees a residual of ~1e-5, yet
    the problem's scale is that of its start, -3; the check reads the start."""
    wb = torch.zeros(2, requires_grad=True)
    alm = HierarchicalALM(torch.optim.Adam([wb], lr=0.05), [ConstraintBlock("sum", cones.Zero(), shape=(1,))])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        for _ in range(3):
            for _ in range(300):
                alm.zero_grad()
                objective = (wb[0] - 2).square() + (wb[1] - 1).square()
                alm.lagrangian(objective, {"sum": (wb.sum() - 3).reshape(1)}).backward()
                alm.step()
            alm.update_multipliers({"sum": (wb.detach().sum() - 3).reshape(1)})
    assert abs(float(wb.detach().sum()) - 3) < 1e-3


def test_a_checkpoint_of_another_tolerance_is_refused_naming_both():
    _, saved = _one_block(1.0, feasibility_tol=1e-3)
    _, other = _one_block(1.0, feasibility_tol=1e-2)
    with pytest.raises(ValueError, match=r"its feasibility_tol is 0\.001, this one's 0\.01"):
        other.load_state_dict(saved.state_dict())
    assert other.outer_iteration == 0


def test_to_a_dtype_is_refused_saying_to_moves_devices():
    _, alm = _one_block(1.0)
    with pytest.raises(TypeError, match=r"to\(\) moves the tables to a device.*got torch\.float64"):
        alm.to(torch.float64)


def test_an_update_of_some_rows_is_no_evidence_of_the_whole_level():
    """Ten rows x_r <= 1 (level 0) over sum(x) >= 20 (level 1), x at 1.5 but rows 0, 3, 5 at 0.5: an update that
    gives only those three satisfied rows says nothing of the other seven (a red team's case: before, it froze
    level 0 "feasible" and the run never reached x = 1): level 0 reads feasible only once every row was seen within
    tol."""
    x = torch.full((10,), 1.5)
    x[[0, 3, 5]] = 0.5
    p = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([p], lr=0.1), [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(10,)),
        ConstraintBlock("sum", cones.Nonnegative(), priority=1, shape=(1,))])  # fmt: skip
    some = torch.tensor([0, 3, 5])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (no gradients: no step ran)
        alm.update_multipliers({"cap": ((x - 1)[some], some), "sum": (x.sum() - 20).reshape(1)})
    assert alm.report().levels[0].status == "not settled"  # 3 rows of 10 seen
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alm.update_multipliers({"cap": (x - 1).clamp(max=0), "sum": (x.sum() - 20).reshape(1)})  # every row, within
    assert alm.report().levels[0].status == "feasible"


def test_an_update_without_rows_of_a_level_is_no_evidence_of_its_feasibility():
    """x <= 1 (level 0) over x >= 2 on 4 rows (level 1, infeasible by 1 at x = 0): level 0 is read feasible at the
    first update (x = 0 satisfies it), then an update that gives none of level 1's rows says nothing of level 1
    (before: the largest violation of zero rows, 0, froze it "feasible")."""

    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("a", cones.Nonpositive(), priority=0, shape=(1,)),
        ConstraintBlock("b", cones.Nonnegative(), priority=1, shape=(4,))])  # fmt: skip
    none = (torch.zeros(0), torch.zeros(0, dtype=torch.long))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (no gradients: no step ran)
        alm.update_multipliers({"a": x.detach() - 1, "b": x.detach().expand(4) - 2})
        assert [lv.status for lv in alm.report().levels] == ["feasible", "not settled"]
        alm.update_multipliers({"a": x.detach() - 1, "b": none})
    assert [lv.status for lv in alm.report().levels] == ["feasible", "unknown"]  # no rows of level 1 at this one
    assert alm.method_state.ladder.freezes == ()


def test_a_stalled_solver_is_not_read_as_a_calm_infeasible_level():
    """x <= 1 (level 0, feasible) over x >= 2 (level 1) with the solver stuck at x = 1.5: every update sees the same
    residuals, so level 0's shift estimate (its violation 0.5) is bit-identical from update to update. Before, that
    window passed as calm, was held and froze level 0 "infeasible" by 0.5 at update 7; a stalled solver is no
    evidence."""

    x = torch.full((1,), 1.5, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("a", cones.Nonpositive(), priority=0, shape=(1,)),
        ConstraintBlock("b", cones.Nonnegative(), priority=1, shape=(1,))])  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (no gradients: no step ran)
        for _ in range(12):
            alm.update_multipliers({"a": x.detach() - 1, "b": x.detach() - 2})
    assert alm.method_state.ladder.freezes == () and alm.report().levels[0].status != "infeasible"


def test_a_diverged_inner_loop_is_refused_naming_the_step_size():
    """SGD at lr 1.5 on an equality of penalty 100 (curvature 100: stable below lr 0.02) blows up; the update that gets
    its non-finite residuals says which step size and which penalties, and writes nothing."""
    x = torch.ones(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=1.5), [ConstraintBlock("cap", cones.Zero(), shape=(1,))])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(400):
            alm.zero_grad()
            alm.lagrangian(x.square().sum() * 0, {"cap": x}).backward()
            alm.step()
    assert not torch.isfinite(x).all()
    with pytest.raises(ValueError, match=r"a step \(the base optimizer's lr=1\.5\) too long for the penalties"):
        alm.update_multipliers({"cap": x.detach()})
    assert alm.outer_iteration == 0
