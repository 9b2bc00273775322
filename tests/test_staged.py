"""StagedALM against exact lexicographic answers: 1e-6 within 100 outer iterations, every penalty 1e3.

Exact inner solves by Newton's method (``problems.newton_solve``), float64, the sum form. References: the cases
of ``problems.py`` (hand-derived, cross-checked by cvxpy in test_convergence.py), seeded random 3-level QPs
(cvxpy level by level), and a second-order-cone case with a closed-form answer.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from problems import (
    CASE,
    CASES,
    Block,
    Case,
    errors,
    ik_case,
    objective,
    reached,
    run_staged,
    soc_ball_case,
    touching_case,
)

from lexalm import ConstraintBlock, StagedALM, cones

pytestmark = pytest.mark.convergence

F64 = torch.float64
REGULAR = [c for c in CASES if c.name != "4"]  # case 4: see TOUCHING below


def cylinder_case() -> Case:
    """Level 0: the unit disk in (x1, x2), as a second-order cone (1, x1, x2); level 1: x0 >= 2 and x0 <= 0.

    Objective 0.5||x - (3, 2, 0)||^2. Level 1 takes its closest-feasible shift on x0 alone (x0 = 1, both rows
    violated by 1), and (x1, x2) is the projection of (2, 0) onto the disk: the answer is (1, 1, 0), with the
    disk active and a regular multiplier (unlike two tangent balls).
    """

    def disk(x):
        return torch.cat([torch.ones(1, dtype=x.dtype), x[1:]])

    return Case(
        "cylinder-soc",
        [3.0, 2.0, 0.0],
        [
            Block(0, cones.SecondOrder(), disk, (3,)),
            Block(1, cones.Nonnegative(), lambda x: (x[0] - 2).reshape(1), (1,)),
            Block(1, cones.Nonpositive(), lambda x: x[0].reshape(1), (1,)),
        ],
        [1.0, 1.0, 0.0],
        [0.0, math.sqrt(2)],
    )


def level_shift_norms(alm, case):
    out = [0.0] * case.num_levels
    for k, b in enumerate(case.blocks):
        out[b.level] += float(alm.shift(f"b{k}").square().sum())
    return [math.sqrt(v) for v in out]


def reaches_1e_6_and_stays(case, outer, within, shift_abs):
    """StagedALM with Newton solves for ``outer`` iterations: within 1e-6 from iteration ``within`` at the latest
    and to the end, the levels' shift norms the exact ones; returns the ALM."""
    alm, xs = run_staged(case, outer)
    errs = errors(case, xs)
    first = reached(errs, 1e-6)
    assert first is not None and first <= within, f"error {errs[-1]:.2e} after {outer}, stage {alm.stage}"
    assert max(errs[first - 1 :]) <= 1e-6
    assert level_shift_norms(alm, case) == pytest.approx(case.residuals, abs=shift_abs)
    return alm


def random_cases():
    from problems import random_case

    return [random_case(seed, 3) for seed in range(5)]


@pytest.mark.parametrize("case", [*REGULAR, cylinder_case()], ids=[*(c.name for c in REGULAR), "cylinder-soc"])
def test_reference_cases_reach_1e_6_within_30_outer_iterations(case):
    alm, xs = run_staged(case, 30)
    errs = errors(case, xs)
    first = reached(errs, 1e-6)
    assert first is not None and first <= 30, errs[-5:]
    assert max(errs[first - 1 :]) <= 1e-6
    assert alm.stage == case.num_levels  # every level's shift is frozen
    assert level_shift_norms(alm, case) == pytest.approx(case.residuals, abs=1e-8)
    assert all(alm.penalty(f"b{k}") <= 1e4 for k in range(len(case.blocks)))


def test_the_newton_inner_solve_is_exact_on_a_singular_stage():
    """Case 7, level 1's stage (outer iteration 3): the objective is off, so the Hessian in x is singular
    (x0 - x1 is free); one exact solve must still put x2 at its closest-feasible value -1 (hand-derived: the
    stage's distance term is (x2 + 1)_+^2 / 2, nothing else involves x2). A least-squares step that misjudges
    the Hessian's rank and drops x2's direction (``torch.linalg.lstsq`` did, on some calls) leaves it at 2.5."""
    case = CASE["7"]
    alm, xs = run_staged(case, 3)
    assert alm.stage_ends == [2]
    assert float(xs[2][2]) == pytest.approx(-1.0, abs=1e-12)
    assert float(xs[2][0] + xs[2][1]) == pytest.approx(2.0, abs=1e-2)  # the shifted x0 + x1 >= 2, to O(1/penalty)


def test_case_7_does_not_land_on_the_flat_compromise():
    case = CASE["7"]
    _, xs = run_staged(case, 20)
    assert float((xs[-1] - torch.tensor(case.flat, dtype=F64)).norm()) > 0.7  # sqrt(1/2) away


@pytest.mark.parametrize("case", random_cases(), ids=lambda c: c.name)
def test_random_three_level_qps_reach_1e_6_within_100(case):
    alm, xs = run_staged(case, 50)  # the target is 100; they all get there within 45 (and stay to 50)
    errs = errors(case, xs)
    first = reached(errs, 1e-6)
    assert first is not None and first <= 45, f"error {errs[-1]:.2e} after 50"
    assert level_shift_norms(alm, case) == pytest.approx(case.residuals, abs=1e-6)


TOUCHING = [CASE["4"], soc_ball_case(), *(touching_case(seed, soc) for seed in range(3) for soc in (False, True))]


@pytest.mark.parametrize("case", TOUCHING, ids=lambda c: c.name)
def test_an_infeasible_level_touching_a_curved_level_reaches_1e_6_within_100(case):
    """The shifted problem of a level that touches a ball or a cone above it has no Lagrange multiplier; before the
    pin its last stage drifted from the stage's point to 2.5e-2 (case 4) and came back sublinearly (2.5e-2 after
    100 outer iterations). Measured now: 1e-6 from outer iteration 25 to 33, every penalty 1e3."""
    alm = reaches_1e_6_and_stays(case, 45, within=40, shift_abs=1e-8)
    assert all(alm.penalty(f"b{k}") <= 1e4 for k in range(len(case.blocks)))


def test_the_touching_cases_answer_is_the_closed_form_where_one_row_is_active():
    """exact.touching against hand algebra: with only the infeasible row v.y <= h active, the closest point of the
    ball ||y - a|| <= r is y* = a - r v/||v||, and the shift is v.y* - h."""
    import numpy as np
    from exact import touching

    rng = np.random.default_rng(0)
    M, a, r, c = rng.normal(size=(2, 4)), rng.normal(size=2), 0.8, rng.normal(size=4)
    v = rng.normal(size=2)
    V, h = np.stack([v, [0.0, 0.0]]), np.array([v @ a - r * np.linalg.norm(v) - 0.5, 10.0])
    x, violation, y = touching(M, a, r, V, h, c)
    assert y == pytest.approx(a - r * v / np.linalg.norm(v), abs=1e-7)
    assert violation == pytest.approx(0.5, abs=1e-7)
    assert M @ x == pytest.approx(y, abs=1e-9) and x - c == pytest.approx(M.T @ np.linalg.lstsq(M.T, x - c)[0])


def test_an_exactly_solved_stage_hands_its_distance_gradient_to_the_next():
    """Case 7: level 1's stage ends (exactly) with shift (2, 0); its multipliers start the last stage at -w * shift
    (the distance term's gradient, so the Lagrangian's gradient does not jump), not at 0."""
    from problems import iterate, newton_solve

    alm, _ = run_staged(CASE["7"], 0, distance_weight=0.5)
    x = alm.optimizer.param_groups[0]["params"][0]
    while alm.stage < 2 and alm.outer_iteration < 20:
        iterate(alm, CASE["7"], x, 1, newton_solve)
    assert alm.stage == 2 and alm.shift("b1").tolist() == pytest.approx([2.0, 0.0], abs=1e-8)
    assert alm.multipliers("b1").tolist() == pytest.approx([-1.0, 0.0], abs=1e-8)


def test_a_stage_ended_on_its_cap_hands_nothing_on():
    """Without the evidence of an exact solve the next stage starts the level's multipliers at 0, as before."""
    alm, _ = run_staged(CASE["7"], 4, max_stage_iterations=[1, 3], tol=1e-300)
    assert alm.stage_ends == [1, 4]
    assert alm.multipliers("b1").tolist() == [0.0, 0.0]


def test_a_resumed_run_continues_the_pin_exactly():
    """Case 4 saved in its last stage (the pin growing) and loaded into a new StagedALM continues bit for bit."""
    from problems import iterate, newton_solve

    case = CASE["4"]
    alm, xs = run_staged(case, 12)
    x = xs[-1].clone().requires_grad_(True)
    blocks = [ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
              for k, b in enumerate(case.blocks)]  # fmt: skip
    other = StagedALM(torch.optim.SGD([x], lr=0.0), blocks)
    other.load_state_dict(alm.state_dict())
    y = alm.optimizer.param_groups[0]["params"][0]
    ahead = iterate(alm, case, y, 6, newton_solve)
    resumed = iterate(other, case, x, 6, newton_solve)
    assert [t.tolist() for t in resumed] == [t.tolist() for t in ahead]
    assert errors(case, ahead)[-1] < 1e-3  # the pin at work: 2.5e-2 without it


def test_a_parameter_group_added_in_the_last_stage_does_not_break_the_pin():
    """Movement is unknown across a change of the parameters: that update does not grow the pin (before: zip(...,
    strict=True) raised after the multipliers were written), the next one does."""
    from problems import iterate, newton_solve

    case = CASE["4"]
    alm, _ = run_staged(case, 10)
    x = alm.optimizer.param_groups[0]["params"][0]
    scale = lambda: alm.state_dict()["method_state"]["pin"]["scale"]  # noqa: E731
    before = scale()
    alm.optimizer.add_param_group({"params": [torch.zeros(2, dtype=F64, requires_grad=True)]})
    iterate(alm, case, x, 1, newton_solve)
    assert scale() == before
    iterate(alm, case, x, 1, newton_solve)
    assert scale() == 2 * before


@pytest.mark.parametrize("seed", [1, 3, 4, 6, 8, 16, 17])
def test_differential_ik_stacks_converge_to_1e_6_within_30_outer_iterations(seed):
    """Joint limits | a 6-D task | a posture for a 7-joint arm (``problems.ik_case``; exact answers by cvxpy, level by
    level), 45 outer iterations. A stage's ALM contracts by about w/(w + gamma sigma^2), sigma the smallest singular
    value of the active constraints above: with the penalty held at 1e3 (``max_penalty=1e3``) and a pin that
    cannot push (below), the posture stage of seeds 4, 6, 8, 14, 16 and 17 was still 1e-2 to 0.4 away after 30
    outer iterations; a stage now raises its penalty where it is slow. On the main branch before, the pin's
    unbounded growth reached these within 30, and blew up seed 1 (error 1e-7 at outer iteration 31, 2.3e-3 at 44,
    1.8 at 60). Measured on seeds 0-19 now: 13-21 outer iterations, except seed 11, which stalls (see
    benchmarks/README.md)."""
    reaches_1e_6_and_stays(ik_case(seed), 45, within=30, shift_abs=1e-7)


def test_the_near_degenerate_ik_seed_11_is_reported_not_settled():
    """IK seed 11 stalls 0.29 from the exact answer (0.4 at 100 outer iterations). Its stack is not well conditioned
    although the smallest singular value of its active rows above the posture (the task and two limits, stacked)
    is 0.3: J's null direction leaves one active limit and runs almost along the other, so a point 0.28 from the
    answer keeps the task's residual and violates that limit by under 1e-5 (``problems.ik_conditioning``: sigma
    1.75e-5 counting one-sided rows one way; every other seed's is at least 1.2e-3 or leaves a face to the posture).
    The posture stage's rate w/(w + gamma sigma^2) then needs gamma near 1e10; the report must not call the
    level's figures an answer."""
    import numpy as np
    from problems import ik_conditioning, ik_stack

    J, _, G, h, _ = ik_stack(11)
    x = np.array(ik_case(11).answer)
    active = np.abs(G @ x - h) < 1e-7
    assert np.linalg.svd(np.vstack([J, G[active]]), compute_uv=False)[-1] > 0.25
    sigma, u = ik_conditioning(11)
    assert sigma < 2e-5
    far = x + 0.4 * np.array(u)  # checked on the constraints themselves, not on the enumeration
    assert np.abs(far - x).max() > 0.28 and np.abs(J @ far - J @ x).max() < 1e-5
    assert np.maximum(G @ far - h, 0).max() < 1e-5
    assert all(c is None or c[0] > 1e-3 for c in map(ik_conditioning, [s for s in range(20) if s != 11]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (cvxpy's accuracy notes; the stage's stall warning comes after 50)
        alm, xs = run_staged(ik_case(11), 30)
    assert max(errors(ik_case(11), xs)[-5:]) > 0.2 and alm.stage == 2
    assert alm.report().levels[2].status == "not settled"


def test_a_pin_that_pushes_the_iterate_is_taken_back():
    """IK seed 1 (the task feasible) at penalty 1e3 throughout (``max_penalty=1e3``, as on the main branch before):
    its pin grows while the error falls, then pushes (before: the error doubled with each growth, 1e-7 at outer
    iteration 31, 1.8 at 60, and the posture stage never ended); after three growths in a row that the parameters
    moved more after (measured: 32-34), the last three are taken back and the pin grows no more: the error falls
    again (3e-9 at 47) and the stage ends."""
    from problems import iterate, newton_solve

    case = ik_case(1)
    alm, xs = run_staged(case, 44, max_penalty=1e3)
    pin = alm.state_dict()["method_state"]["pin"]
    assert alm.stage == 2 and pin is not None and pin["frozen"]
    errs = errors(case, xs)
    assert max(errs[40:]) <= 1e-6 and errs[-1] <= 1e-7, f"{errs[40:]}"
    x = alm.optimizer.param_groups[0]["params"][0]
    errs = errors(case, iterate(alm, case, x, 36, newton_solve))
    assert alm.stage == 3 and max(errs[-10:]) <= 1e-8


def test_a_slow_stage_raises_its_own_penalty():
    """IK seed 4: the posture stage's shifted constraints above miss by more than half of what they missed at the
    last update, so its penalty goes up by 10 per update (at most 1000x); the last stage starts again at 1e3. The
    raised penalty travels with the state dict, and a bad one is refused before anything is written."""
    from problems import iterate, newton_solve

    case = ik_case(4)
    alm, xs = run_staged(case, 1)
    x = alm.optimizer.param_groups[0]["params"][0]
    while alm.penalty("b0") == 1e3:  # to the first raise: the calm window starts again there
        xs += iterate(alm, case, x, 1, newton_solve)
        assert alm.outer_iteration < 8
    assert alm.stage == 2 and alm.state_dict()["method_state"]["progress"]["window"] == []
    xs += iterate(alm, case, x, 8 - alm.outer_iteration, newton_solve)
    assert alm.penalty("b0") > 1e4
    state = alm.state_dict()
    assert state["method_state"]["boost"] == alm.penalty("b0") / 1e3
    x = xs[-1].clone().requires_grad_(True)
    other = StagedALM(torch.optim.SGD([x], lr=0.0), [ConstraintBlock(b.name, b.cone, priority=b.priority,
                      shape=b.shape, reduction="sum", dtype=F64) for b in alm.blocks])  # fmt: skip
    bad = {**state, "method_state": {**state["method_state"], "boost": 1e4}}  # above max_penalty / penalty
    with pytest.raises(ValueError, match=r"method_state\.boost must be in \[1, 1000\] at stage 2, got 10000\.0"):
        other.load_state_dict(bad)
    assert other.outer_iteration == 0 and other.penalty("b0") == 1e3
    other.load_state_dict(state)
    assert other.penalty("b0") == alm.penalty("b0")
    y = alm.optimizer.param_groups[0]["params"][0]
    ahead, resumed = iterate(alm, case, y, 20, newton_solve), iterate(other, case, x, 20, newton_solve)
    assert [t.tolist() for t in resumed] == [t.tolist() for t in ahead]
    assert alm.stage == 3 and all(alm.penalty(b.name) == 1e3 for b in alm.blocks)


def test_max_stage_iterations_forces_the_stages():
    case = CASE["7"]
    alm, _ = run_staged(case, 7, max_stage_iterations=2, tol=1e-300)
    assert alm.stage_ends == [2, 4] and alm.stage == 2
    alm, _ = run_staged(case, 7, max_stage_iterations=[1, 3], tol=1e-300)
    assert alm.stage_ends == [1, 4]


def test_the_report_gives_the_infeasible_level_s_shift():
    case = CASE["7"]
    alm, _ = run_staged(case, 15)
    rep = alm.report()
    assert [lv.status for lv in rep] == ["feasible", "infeasible"]
    assert rep.levels[1].shift_norm == pytest.approx(2.0, abs=1e-8)


def test_objective_weight_trades_exactness_for_the_objective():
    """omega > 0 keeps the objective in the stages, and the shift carries an O(omega / w) error. Case 7's stage 1
    minimizes omega/2 (x2 - 3)^2 + w/2 (x2 + 1)^2 in x2: its shift x2 + 1 is 4 omega / (omega + w), not 0."""
    case = CASE["7"]
    for omega in (0.1, 0.01):
        alm, _ = run_staged(case, 12, objective_weight=omega)
        assert alm.stage == 2
        assert float(alm.shift("b1")[1]) == pytest.approx(4 * omega / (omega + 1.0), abs=1e-8)
        assert float(alm.shift("b1")[0]) == pytest.approx(2.0, abs=1e-8)  # the x0 + x1 row is unaffected


def _problem(dtype=F64):
    x = torch.tensor([1.0, 2.0, 3.0], dtype=dtype, requires_grad=True)
    blocks = [
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=dtype),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=dtype),
    ]
    return x, blocks


def test_bad_arguments_name_what_is_wrong():
    x, blocks = _problem()
    opt = torch.optim.SGD([x], lr=0.1)
    with pytest.raises(ValueError, match=r"block 'high'.*penalty"):
        StagedALM(opt, [ConstraintBlock("high", cones.Zero(), penalty=3.0), blocks[1]])
    with pytest.raises(ValueError, match="penalty must be positive"):
        StagedALM(opt, blocks, penalty=0.0)
    with pytest.raises(ValueError, match="objective_weight"):
        StagedALM(opt, blocks, objective_weight=-1.0)
    with pytest.raises(ValueError, match="3 values for 2 levels"):
        StagedALM(opt, blocks, max_stage_iterations=[1, 2, 3])
    with pytest.raises(ValueError, match="max_stage_iterations must be a positive int"):
        StagedALM(opt, blocks, max_stage_iterations=0)
    with pytest.raises(ValueError, match="window must be an int >= 3"):
        StagedALM(opt, blocks, window=2)
    with pytest.raises(ValueError, match="rtol must be positive"):
        StagedALM(opt, blocks, rtol=0.0)
    with pytest.raises(ValueError, match=r"max_penalty must be finite and at least penalty \(1000\)"):
        StagedALM(opt, blocks, max_penalty=10.0)
    with pytest.raises(ValueError, match=r"max_penalty must be finite.*\(inf\)"):  # 1000 x 1e306 overflows
        StagedALM(opt, blocks, penalty=1e306)
    with pytest.raises(ValueError, match="max_penalty must be finite"):
        StagedALM(opt, blocks, max_penalty=math.nan)


def test_checkpoint_mid_stage_resumes_exactly():
    case = CASE["7"]
    full, xs_full = run_staged(case, 12)
    alm, xs = run_staged(case, 4)
    assert alm.stage == 1  # mid-run: the low level's stage (case 7's stages end at 2 and 7)
    state = alm.state_dict()
    x = xs[-1].clone().requires_grad_(True)
    resumed = StagedALM(torch.optim.SGD([x], lr=0.0), [ConstraintBlock(b.name, b.cone, priority=b.priority,
                        shape=b.shape, reduction="sum", dtype=F64) for b in alm.blocks])  # fmt: skip
    resumed.load_state_dict(state)
    from problems import iterate, newton_solve

    iterate(resumed, case, x, 8, newton_solve)
    assert resumed.stage_ends == full.stage_ends
    assert torch.allclose(x.detach(), xs_full[-1], atol=1e-12, rtol=0)
    assert torch.allclose(resumed.shift("b1"), full.shift("b1"), atol=1e-12, rtol=0)


def test_a_bad_checkpoint_changes_nothing():
    case = CASE["7"]
    alm, _ = run_staged(case, 8)
    before = (alm.stage, alm.stage_ends, alm.shift("b1"), alm.multipliers("b0"), alm.outer_iteration)
    state = alm.state_dict()
    shifts = {"b0": torch.zeros(1), "b1": torch.full((2,), math.nan)}
    bad = {**state, "method_tables": {**state["method_tables"], "shifts": shifts}}
    with pytest.raises(ValueError, match=r"block 'b1'.*finite"):
        alm.load_state_dict(bad)
    with pytest.raises(ValueError, match="not a StagedALM state dict"):
        alm.load_state_dict({k: v for k, v in state.items() if k != "method_state"})
    progress = {**state["method_state"]["progress"], "missing": math.nan}  # (NaN would raise the penalty every update)
    with pytest.raises(ValueError, match=r"method_state\.progress\.missing must be >= 0 or inf, got nan"):
        alm.load_state_dict({**state, "method_state": {**state["method_state"], "progress": progress}})
    with pytest.raises(ValueError, match="the last stage is never raised"):  # case 7 ran 8: in its last stage
        alm.load_state_dict({**state, "method_state": {**state["method_state"], "boost": 10.0}})
    after = (alm.stage, alm.stage_ends, alm.shift("b1"), alm.multipliers("b0"), alm.outer_iteration)
    assert before[:2] == after[:2] and before[4] == after[4]
    assert torch.equal(before[2], after[2]) and torch.equal(before[3], after[3])


def test_chunked_indexed_update_equals_one_update():
    """Indexed rows given in two chunks: the same multipliers, estimates and stage ends as one full update."""

    def run(chunked):
        torch.manual_seed(0)
        target = torch.randn(6, dtype=F64)
        x = target.clone().requires_grad_(True)
        blocks = [
            ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(6,), dtype=F64),  # x <= 0.5
            ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(6,), dtype=F64),  # x >= 1
        ]
        alm = StagedALM(torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe", tolerance_grad=1e-13,
                                          tolerance_change=1e-16), blocks)  # fmt: skip

        def res(v):
            return {"cap": v - 0.5, "floor": v - 1.0}

        def closure():
            alm.zero_grad()
            loss = alm.lagrangian(0.5 * (x - target).square().sum(), res(x))
            loss.backward()
            return loss

        for _ in range(12):
            alm.step(closure)
            r = res(x.detach())
            if chunked:
                lo, hi = torch.arange(0, 4), torch.arange(4, 6)
                with alm.outer_update() as u:
                    u.add({"cap": (r["cap"][lo], lo), "floor": (r["floor"][lo], lo)})
                    u.add({"cap": (r["cap"][hi], hi), "floor": (r["floor"][hi], hi)})
            else:
                alm.update_multipliers(r)
        return alm, x.detach()

    one, x1 = run(False)
    two, x2 = run(True)
    assert one.stage_ends == two.stage_ends and one.stage == 2
    assert torch.allclose(x1, x2, atol=1e-10) and torch.allclose(x1, torch.full((6,), 0.5, dtype=F64), atol=1e-6)
    assert torch.allclose(one.shift("floor"), two.shift("floor"), atol=1e-10)
    assert torch.allclose(one.shift("floor"), torch.full((6,), -0.5, dtype=F64), atol=1e-8)


def test_objective_is_ignored_only_before_the_last_stage():
    x, blocks = _problem()
    alm = StagedALM(torch.optim.SGD([x], lr=0.1), blocks)
    res = {"high": (x[0] + x[1] - 2).reshape(1), "low": torch.stack([x[0] + x[1], x[2] + 1])}
    value = alm.lagrangian(objective(CASE["7"], x), res)
    # stage 0: only the top level's squared distance, 0.5 * dist^2 = 0 at x0 + x1 = 3 >= 2
    assert float(value.detach()) == 0.0


# ---------------------------------------------------------------- no silently wrong answer (inexact inner solves)
def _case7_run(optimizer, steps, outer=100, **kw):
    case = CASE["7"]
    x = torch.tensor(case.c, dtype=F64, requires_grad=True)
    blocks = [ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
              for k, b in enumerate(case.blocks)]  # fmt: skip
    alm = StagedALM(optimizer([x]), blocks, **kw)
    from problems import residuals

    for _ in range(outer):
        for _ in range(steps):
            alm.zero_grad()
            alm.lagrangian(objective(case, x), residuals(case, x)).backward()
            alm.step()
        alm.update_multipliers(residuals(case, x.detach()))
    return alm


@pytest.mark.parametrize(
    "optimizer, steps, kw",
    [
        (lambda p: torch.optim.SGD(p, lr=1e-4), 2, {"tol": 1e-3}),
        (lambda p: torch.optim.SGD(p, lr=1e-3), 5, {"max_stage_iterations": [2, 5]}),
        (lambda p: torch.optim.Adam(p, lr=1e-2), 50, {}),
        (lambda p: torch.optim.Adam(p, lr=1e-2), 10, {}),
    ],
    ids=["sgd-1e-4-x2-tol-1e-3", "sgd-1e-3-x5-capped", "adam-1e-2-x50", "adam-1e-2-x10"],
)
def test_inexact_inner_solves_never_present_a_wrong_shift_as_settled(optimizer, steps, kw):
    """Case 7, 100 outer iterations: the low level's shift is within 1e-2 of (2, 0), or the report says it is not
    settled. (Before: the first two ended stage 1 after 2 outer iterations on an estimate that barely moved, froze
    shifts of (2.9988, 3.9992) and (2.93, 3.95), and the report called the level infeasible by 4.999.)"""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        alm = _case7_run(optimizer, steps, **kw)
    stalled = [w for w in caught if "has not settled after" in str(w.message)]
    assert bool(stalled) == (alm.stage < 2 and "max_stage_iterations" not in kw)  # an endless stage says so
    rep = alm.report()
    assert str(rep).startswith("StagedALM report")
    right = alm.stage == 2 and float((alm.shift("b1") - torch.tensor([2.0, 0.0], dtype=F64)).abs().max()) <= 1e-2
    assert right or rep.levels[1].status == "not settled", (alm.stage, alm.stage_ends, alm.shift("b1"), str(rep))
    assert all(alm.penalty(b.name) == 1e3 for b in alm.blocks)  # never stationary here: the penalty is never raised


def test_an_update_with_no_rows_of_the_stage_is_no_evidence():
    """Rows given by index: an update that gives the stage's block no rows (the change over them is 0) must not end
    the stage; nor may one before every row was given once."""
    x = torch.zeros(4, dtype=F64, requires_grad=True)
    alm = StagedALM(torch.optim.SGD([x], lr=0.0), [
        ConstraintBlock("hi", cones.Nonpositive(), priority=0, shape=(4,), dtype=F64),
        ConstraintBlock("lo", cones.Nonpositive(), priority=1, shape=(4,), dtype=F64)])  # fmt: skip
    x.grad = torch.zeros(4, dtype=F64)  # stationary
    empty = (torch.zeros(0, dtype=F64), torch.zeros(0, dtype=torch.long))
    half = (torch.ones(2, dtype=F64), torch.tensor([0, 1]))
    alm.update_multipliers({"hi": half, "lo": empty})
    for _ in range(5):
        alm.update_multipliers({"hi": empty, "lo": empty})
        alm.update_multipliers({"hi": half, "lo": empty})  # rows 2, 3 never given
    assert alm.stage == 0
    alm.update_multipliers({"hi": (torch.ones(2, dtype=F64), torch.tensor([2, 3])), "lo": empty})
    alm.update_multipliers({"hi": -torch.ones(4, dtype=F64), "lo": empty})
    assert alm.stage == 0  # the estimate moved (from 1 to 0 on every row)
    alm.update_multipliers({"hi": -torch.ones(4, dtype=F64), "lo": empty})
    assert alm.stage == 1  # every row given, calm, stationary


def test_a_stalled_solver_does_not_end_a_stage():
    """An estimate that stops changing because the iterate stopped moving (gradient far from 0) is not settled."""
    case = CASE["7"]
    x = torch.tensor(case.c, dtype=F64, requires_grad=True)
    alm = StagedALM(torch.optim.SGD([x], lr=0.0), [  # lr 0: the iterate never moves
        ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
        for k, b in enumerate(case.blocks)])  # fmt: skip
    from problems import residuals

    for _ in range(20):
        alm.zero_grad()
        alm.lagrangian(objective(case, x), residuals(case, x)).backward()
        alm.step()
        alm.update_multipliers(residuals(case, x.detach()))
    # stage 0 is solved where it starts (x already meets level 0: its distance and gradient are 0); stage 1 is not
    assert alm.stage == 1 and alm.report().levels[1].status == "not settled"


def test_without_gradients_a_stage_ends_only_on_its_cap():
    x = torch.zeros(1, requires_grad=True)
    alm = StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive(), 0, shape=(1,)),
                    ConstraintBlock("b", cones.Nonpositive(), 1, shape=(1,))], max_stage_iterations=3)  # fmt: skip
    with pytest.warns(RuntimeWarning, match="no gradients"):
        for _ in range(4):
            alm.update_multipliers({"a": torch.zeros(1), "b": torch.ones(1)})
    assert alm.stage_ends == [3]
    assert alm.report().levels[0].status == "not settled"  # frozen on the cap


# ---------------------------------------------------------------- the review's cases (each failed before its fix)
def _two_level(x, lr=None, n=12, zero_in_place=False, blocks=None, res=None):
    """x0 + x1 >= 2 over x0 + x1 <= 0, objective 0.5||x - (1, 2)||^2 (float64): the answer is (0.5, 1.5), the low
    level's shift 2. LBFGS inner solves (closure), or two SGD steps of ``lr``."""
    target = torch.tensor([1.0, 2.0], dtype=F64)
    blocks = blocks or [ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=F64),
                        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(1,), dtype=F64)]  # fmt: skip
    res = res or (lambda x: {"high": (x[0] + x[1] - 2).reshape(1), "low": (x[0] + x[1]).reshape(1)})
    opt = (torch.optim.LBFGS([x], max_iter=100, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                             tolerance_change=1e-15) if lr is None else torch.optim.SGD([x], lr=lr))  # fmt: skip
    alm = StagedALM(opt, blocks)

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - target).square().sum(), res(x))
        loss.backward()
        return loss

    for _ in range(n):
        if lr is None:
            alm.step(closure)
        else:
            for _ in range(2):
                closure()
                alm.step()
        if zero_in_place:
            alm.optimizer.zero_grad(set_to_none=False)
        alm.update_multipliers(res(x.detach()))
    return alm


def test_a_level_of_no_rows_ends_its_stage_at_once():
    """A middle level whose only block has shape (0,): nothing to find. Before, its stage never ended."""
    x = torch.tensor([1.0, 2.0], dtype=F64, requires_grad=True)
    blocks = [ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=F64),
              ConstraintBlock("empty", cones.Nonpositive(), priority=1, shape=(0,), dtype=F64),
              ConstraintBlock("low", cones.Nonpositive(), priority=2, shape=(1,), dtype=F64)]  # fmt: skip
    res = lambda x: {"high": (x[0] + x[1] - 2).reshape(1), "empty": x.new_zeros(0), "low": (x[0] + x[1]).reshape(1)}  # noqa: E731
    alm = _two_level(x, n=30, blocks=blocks, res=res)
    assert alm.stage == 3 and alm.stage_ends[1] == alm.stage_ends[0] + 1, alm.stage_ends
    assert torch.allclose(x.detach(), torch.tensor([0.5, 1.5], dtype=F64), atol=1e-6)
    assert alm.shift("empty").shape == (0,)


def test_gradients_zeroed_in_place_after_the_step_do_not_read_as_stationary():
    """SGD at lr 1e-13 (stalled: x stays at (1, 2), the low level's estimate 3 where the answer is 2), gradients
    zeroed in place after each step. Before, the zeros read as stationary: stage 1 ended and froze 3."""
    x = torch.tensor([1.0, 2.0], dtype=F64, requires_grad=True)
    alm = _two_level(x, lr=1e-13, n=6, zero_in_place=True)
    assert alm.stage == 1  # stage 0 is solved where it starts (its distance and gradient are 0)
    assert alm.report().levels[1].status == "not settled"


def test_with_minibatches_every_row_is_confirmed_before_its_stage_ends():
    """Rows 0-1 and 2-3 given in turns; rows 2-3 given once: their single estimate is not evidence. Before, the
    stage ended at the third update (rows 0-1 calm, every row seen) with rows 2-3 never confirmed."""
    x = torch.zeros(4, dtype=F64, requires_grad=True)
    alm = StagedALM(torch.optim.SGD([x], lr=0.0), [
        ConstraintBlock("hi", cones.Nonpositive(), priority=0, shape=(4,), dtype=F64),
        ConstraintBlock("lo", cones.Nonpositive(), priority=1, shape=(4,), dtype=F64)])  # fmt: skip
    x.grad = torch.zeros(4, dtype=F64)  # stationary (a custom solver's gradient at its answer)
    empty = (torch.zeros(0, dtype=F64), torch.zeros(0, dtype=torch.long))
    first, second = torch.tensor([0, 1]), torch.tensor([2, 3])
    ones = torch.ones(2, dtype=F64)
    alm.update_multipliers({"hi": (ones, first), "lo": empty})
    alm.update_multipliers({"hi": (ones, second), "lo": empty})
    alm.update_multipliers({"hi": (ones, first), "lo": empty})
    assert alm.stage == 0
    state = alm.state_dict()
    alm.update_multipliers({"hi": (5 * ones, second), "lo": empty})  # rows 2-3 moved: not confirmed
    assert alm.stage == 0
    alm.update_multipliers({"hi": (5 * ones, second), "lo": empty})  # now they are
    assert alm.stage == 1 and alm.shift("hi").tolist() == [1.0, 1.0, 5.0, 5.0]
    # the evidence is in the checkpoint: a resumed run ends the stage at the same update
    y = torch.zeros(4, dtype=F64, requires_grad=True)
    resumed = StagedALM(torch.optim.SGD([y], lr=0.0), [
        ConstraintBlock("hi", cones.Nonpositive(), priority=0, shape=(4,), dtype=F64),
        ConstraintBlock("lo", cones.Nonpositive(), priority=1, shape=(4,), dtype=F64)])  # fmt: skip
    resumed.load_state_dict(state)
    y.grad = torch.zeros(4, dtype=F64)
    for _ in range(2):
        resumed.update_multipliers({"hi": (5 * ones, second), "lo": empty})
    assert resumed.stage_ends == alm.stage_ends
    progress = {**state["method_state"]["progress"], "seen": {"hi": torch.ones(3, dtype=torch.bool)}}  # 3 of 4 rows
    bad = {**state, "method_state": {**state["method_state"], "progress": progress}}
    fresh = StagedALM(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.0), [
        ConstraintBlock("hi", cones.Nonpositive(), priority=0, shape=(4,), dtype=F64),
        ConstraintBlock("lo", cones.Nonpositive(), priority=1, shape=(4,), dtype=F64)])  # fmt: skip
    with pytest.raises(ValueError, match=r"method_state\.progress\.seen\['hi'\] must be a bool tensor of one entry"):
        fresh.load_state_dict(bad)
    assert fresh.outer_iteration == 0 and fresh.stage == 0


def test_a_stage_that_never_settles_says_so_capped_or_not():
    """lr 0: the iterate never moves, stage 1 never settles. Without a cap: a warning after STALL_WARNING outer
    iterations (before, silence forever). With a cap: the stage ends, reads not settled, and ``capped`` gives the
    estimate's last change (0: it stopped moving) and the gradient's ratio (1: no progress at all)."""
    from lexalm.staged import STALL_WARNING

    case = CASE["7"]

    def run(outer, **kw):
        x = torch.tensor(case.c, dtype=F64, requires_grad=True)
        alm = StagedALM(torch.optim.SGD([x], lr=0.0), [
            ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
            for k, b in enumerate(case.blocks)], **kw)  # fmt: skip
        from problems import residuals

        for _ in range(outer):
            alm.zero_grad()
            alm.lagrangian(objective(case, x), residuals(case, x)).backward()
            alm.step()
            alm.update_multipliers(residuals(case, x.detach()))
        return alm

    with pytest.warns(RuntimeWarning, match=f"stage 1 has not settled after {STALL_WARNING} outer iterations"):
        assert run(STALL_WARNING + 2).stage == 1
    capped = run(10, max_stage_iterations=5)
    assert capped.stage == 2 and set(capped.capped) == {1}
    assert capped.capped[1].change == 0.0 and capped.capped[1].gradient_ratio == pytest.approx(1.0)
    assert capped.report().levels[1].status == "not settled"


# ---------------------------------------------------------------- the calm window (stochastic inner loops)
def _window(values):
    return [{"b": torch.tensor(v, dtype=F64)} for v in values]


def test_a_noisy_window_freezes_its_mean_with_its_spread():
    """Rows hovering around 2 and 0.5 (alternating noise): frozen at the mean, uncertain by the largest spread."""
    from lexalm.staged import calm_window

    snaps = _window([[2.01, 0.5], [1.99, 0.502], [2.005, 0.499], [1.995, 0.501], [2.0, 0.498]])
    calm = calm_window(snaps, 5, tol=1e-9, rtol=1e-2, missing=0.0)
    assert calm is not None
    assert calm.shifts["b"].tolist() == pytest.approx([2.0, 0.5], abs=1e-12)
    assert calm.spread == pytest.approx(0.02, abs=1e-12)  # 2.01 - 1.99; tau = 1e-2 * 2.0 = 0.02
    assert calm_window(snaps[:4], 5, tol=1e-9, rtol=1e-2, missing=0.0) is None  # too few updates
    assert calm_window(snaps, 5, tol=1e-9, rtol=1e-2, missing=0.03) is None  # the levels above miss by > tau
    assert calm_window(snaps, 5, tol=1e-9, rtol=5e-3, missing=0.0) is None  # spread 0.02 > tau 0.01


def test_the_calm_window_is_calm_only_near_an_extrapolated_limit():
    """s_k = 1 + 0.5^k: the geometric remainder of the last step is 0.5^k (hand-computed); a slow geometric approach
    whose remainder exceeds tau is not calm, though its window is narrow; a linear drift
    has no limit; a bit-identical window is a stalled solver, an all-zero one the least shift there is."""
    from lexalm.staged import calm_window

    calm = calm_window(_window([[1 + 0.5**i] for i in range(8, 13)]), 5, tol=1e-9, rtol=1e-2, missing=0.0)
    assert calm is not None and calm.shifts["b"].item() == pytest.approx(1 + 0.5**12, abs=1e-15)
    assert calm.spread == pytest.approx((0.5**8 - 0.5**12) + 0.5**12, rel=1e-9)  # spread + remainder
    # 1 + 0.02 * 0.9^k, k = 0..4: spread 0.0069 < tau 0.0102, but 0.02 * 0.9^4 = 0.0131 is still to come
    assert calm_window(_window([[1 + 0.02 * 0.9**i] for i in range(5)]), 5, 1e-9, 1e-2, 0.0) is None
    assert calm_window(_window([[2 + 1e-4 * i] for i in range(5)]), 5, 1e-9, 1e-2, 0.0) is None  # no limit
    assert calm_window(_window([[2.0, 1.0]] * 5), 5, 1e-9, 1e-2, 0.0) is None  # stalled
    zero = calm_window(_window([[0.0, 0.0]] * 5), 5, 1e-9, 1e-2, 0.0)
    assert zero is not None and zero.spread == 0.0 and zero.shifts["b"].tolist() == [0.0, 0.0]


def test_under_adam_with_the_defaults_the_shift_settles_near_the_truth():
    """mono-cap-eq (tests/practical.py: a 1-row equality under a 201-row cap under a 100-row monotone level, exact
    shift 0.3 in function space), StagedALM's defaults, 30 outer x 200 Adam steps. Before the calm window the
    equality's stage never ended under Adam (the gradient does not vanish): no shift was ever frozen."""
    from practical import PROBLEMS

    p = PROBLEMS["mono-cap-eq"]()
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
    blocks = [ConstraintBlock(n, c, priority=k, shape=(m,)) for k, lv in enumerate(p.levels) for n, c, m in lv]
    alm = StagedALM(torch.optim.Adam(model.parameters(), lr=3e-3), blocks)
    y = torch.sin(2 * p.x).squeeze(1)
    for _ in range(30):
        for _ in range(200):
            f = model(p.x).squeeze(1)
            alm.zero_grad()
            alm.lagrangian((f - y).square().mean(), p.residuals(f)).backward()
            alm.step()
        with torch.no_grad():
            alm.update_multipliers(p.residuals(model(p.x).squeeze(1)))
    assert alm.stage == 3 and not alm.capped and 2 in alm.calm
    assert float(alm.shift("eq").abs()) == pytest.approx(0.3, rel=0.05)
    assert alm.report().levels[2].status == "infeasible"


def test_a_checkpoint_mid_window_resumes_exactly():
    """The window's estimates travel with the state dict: a resumed run ends its stage where the whole one does,
    with the same frozen shift (case 7, Adam with noisy gradients: the low level's stage ends on a calm window)."""
    from problems import residuals

    case = CASE["7"]

    def run(outer, state=None):
        x = torch.tensor(case.c, dtype=F64, requires_grad=True)
        blocks = [ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
                  for k, b in enumerate(case.blocks)]  # fmt: skip
        alm = StagedALM(torch.optim.Adam([x], lr=1e-2), blocks)
        if state is not None:
            alm.load_state_dict(state[0])
            with torch.no_grad():
                x.copy_(state[1])
        for _ in range(outer):
            gen = torch.Generator().manual_seed(alm.outer_iteration)  # this outer iteration's noise, resumed or not
            for _ in range(50):
                alm.zero_grad()
                noise = 1e-2 * torch.randn(3, dtype=F64, generator=gen)
                (alm.lagrangian(objective(case, x), residuals(case, x)) + (noise * x).sum()).backward()
                alm.step()
            alm.update_multipliers(residuals(case, x.detach()))
        return alm, x.detach().clone()

    full, _ = run(30)
    assert 1 in full.calm, full.stage_ends  # ended on a calm window
    end = full.stage_ends[1]
    half, x_half = run(end - 2)
    assert half.stage == 1 and len(half.method_state.progress.window) >= 2
    resumed, _ = run(30 - (end - 2), (half.state_dict(), x_half))
    assert resumed.stage_ends == full.stage_ends and resumed.calm == full.calm
    assert torch.equal(resumed.shift("b1"), full.shift("b1"))
    assert float((full.shift("b1") - torch.tensor([2.0, 0.0], dtype=F64)).abs().max()) <= full.calm[1]
    state = half.state_dict()
    state["method_state"]["progress"]["window"][0] = {"b1": torch.zeros(5, dtype=F64)}  # 5 entries for 2 rows
    fresh, _ = run(0)
    with pytest.raises(ValueError, match=r"method_state\.progress\.window\[0\] must give one estimate table per block"):
        fresh.load_state_dict(state)
    assert fresh.outer_iteration == 0 and fresh.stage == 0 and not fresh.method_state.progress.window


def test_a_calm_window_still_converging_freezes_its_newest_estimate_not_its_mean():
    """The class docstring's LBFGS example started from x = 0: stage 1 ends on a calm window whose estimates of
    x0 + x1's shift are 1.9990, 1.9999996, 2, 2, 2 (converging, then bit-identical). Averaged they froze 1.99980, the
    answer ended 3.3e-5 off and level 0 violated by 6.7e-5 for good; now the newest estimate is frozen and the run
    reaches the exact answer (0.5, 1.5, -1)."""
    from lexalm.staged import calm_window

    x = torch.zeros(3, dtype=F64, requires_grad=True)
    alm = StagedALM(torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                                      tolerance_change=1e-15), [
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=F64),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=F64)])  # fmt: skip

    def residuals(v):
        return {"high": (v[0] + v[1] - 2).reshape(1), "low": torch.stack([v[0] + v[1], v[2] + 1])}

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - torch.tensor([1.0, 2.0, 3.0], dtype=F64)).square().sum(), residuals(x))
        loss.backward()
        return loss

    for _ in range(20):
        alm.step(closure)
        alm.update_multipliers(residuals(x.detach()))
    assert 1 in alm.calm  # (the window ended the stage, as before)
    assert float((x.detach() - torch.tensor([0.5, 1.5, -1.0], dtype=F64)).norm()) < 1e-6
    assert alm.shift("low").tolist() == pytest.approx([2.0, 0.0], abs=1e-6)
    assert alm.report().levels[0].violation_max < 1e-9
    converging = [torch.tensor([[v]], dtype=F64) for v in (1.9990004, 1.9999996, 2.0, 2.0, 2.0)]
    calm = calm_window([{"low": t} for t in converging], 5, 1e-9, 1e-2, 0.0)
    assert calm is not None and float(calm.shifts["low"]) == 2.0
    noisy = [torch.tensor([[v]], dtype=F64) for v in (2.001, 1.999, 2.001, 1.999, 2.0)]
    calm = calm_window([{"low": t} for t in noisy], 5, 1e-9, 1e-2, 0.0)
    assert calm is not None and float(calm.shifts["low"]) == pytest.approx(2.0, abs=1e-12)  # noise: the mean
