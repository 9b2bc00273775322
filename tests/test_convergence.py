"""Lexicographic limits on small convex problems against exact answers (reference cases, cvxpy).

All in the sum form (``reduction="sum"``), float64, with LBFGS inner solves to
gradient 1e-11 or better. The error of the hierarchical ALM tracks the penalty
ratio between levels (times a multiplier nu of the level-wise problem), plus a
term that falls like 1/sum(gamma_low) when the objective competes with a
lower level's pull (case 4's curved constraints); tolerances below follow that.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from exact import SOLVER, lexicographic
from problems import CASE, CASES, qp_levels, random_case, residuals, run_alm, soc_ball_case

from lexalm import schedules as S

pytestmark = pytest.mark.convergence

F64 = torch.float64
TWO_LEVEL_FAST = [S.Polynomial(15, 1), S.Harmonic(5)]  # ratio 1/(3 (i+1)^2)


def err(x, answer):
    return float((x - torch.tensor(answer, dtype=F64)).norm())


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_reference_answers_agree_with_cvxpy(case):
    if case.name == "4":
        pytest.skip("nonlinear constraints; its answer (0.6, 0.8) is checked by the ALM below")
    x, viol = lexicographic(np.array(case.c), qp_levels(case))
    assert np.allclose(x, case.answer, atol=1e-6)
    assert np.allclose(viol, case.residuals, atol=1e-6)


@pytest.mark.parametrize("name", ["2", "3", "6", "7"])
def test_two_level_polyhedral_cases_reach_1e_4(name):
    case = CASE[name]
    alm, xs = run_alm(case, TWO_LEVEL_FAST, 100)
    assert err(xs[-1], case.answer) <= 1e-4
    rep = alm.report()
    assert [lv.status for lv in rep] == ["feasible", "infeasible"]
    assert math.isclose(rep.levels[1].shift_norm, case.residuals[1], rel_tol=1e-3)
    assert math.isclose(rep.levels[1].violation_norm, case.residuals[1], rel_tol=1e-3)


@pytest.mark.parametrize("case", [CASE["4"], soc_ball_case()], ids=["4", "4-soc"])
def test_two_level_curved_cases(case):
    # Here the objective competes with the low level's pull, whose strength is
    # sum(gamma_low): with gamma_low = 5/(i+1) the error is about 0.39/sum(gamma_low)
    # (0.015 after 100 iterations), so this test grows gamma_low.
    sched = [S.Polynomial(15, 3), S.Polynomial(5, 1)]
    alm, xs = run_alm(case, sched, 150)
    assert err(xs[-1], case.answer) <= 1e-4
    rep = alm.report()
    assert [lv.status for lv in rep] == ["feasible", "infeasible"]
    assert math.isclose(rep.levels[1].violation_norm, case.residuals[1], rel_tol=1e-3)
    _, slow = run_alm(case, TWO_LEVEL_FAST, 40)
    sums = [sum(TWO_LEVEL_FAST[1](j) for j in range(i + 1)) for i in (19, 39)]
    scaled = [err(slow[i], case.answer) * s for i, s in zip((19, 39), sums)]
    assert math.isclose(scaled[0], scaled[1], rel_tol=0.15), "error ~ 1/sum(gamma_low)"


@pytest.mark.parametrize("name, flat_answer", [("1", [7 / 6]), ("5", None)])
def test_three_level_cases_converge_at_second_order_to_the_lexicographic_answer(name, flat_answer):
    case = CASE[name]
    if flat_answer is None:
        flat_answer, _ = lexicographic(np.array(case.c), qp_levels(case, flat=True), flat=True)
    alm, xs = run_alm(case, None, 100)  # default schedules: ratio 1/(i+1)^2 between the two top levels
    e50, e100 = err(xs[49], case.answer), err(xs[99], case.answer)
    slope = math.log(e100 / e50) / math.log(51 / 101)  # log-log slope against 1/(i+1)
    assert 1.9 <= slope <= 2.1
    assert e100 < 2e-4
    assert err(xs[-1], flat_answer) > 10 * e100
    rep = alm.report()
    assert [lv.status for lv in rep] == ["feasible", "infeasible", "infeasible"]
    for lv, r in zip(rep.levels[1:], case.residuals[1:]):
        assert math.isclose(lv.shift_norm, r, rel_tol=0.05)


@pytest.mark.parametrize("seed", range(4))
def test_random_two_level_qps(seed):
    case = random_case(seed, 2)
    alm, xs = run_alm(case, [S.Polynomial(15, 2), S.Constant(5)], 100)  # ratio 1/(3 (i+1)^2)
    assert err(xs[-1], case.answer) <= 1e-4
    assert err(xs[-1], case.flat) > 0.1
    rep = alm.report()
    assert rep.levels[1].status == "infeasible"
    assert math.isclose(rep.levels[1].shift_norm, case.residuals[1], rel_tol=1e-3)


@pytest.mark.parametrize("seed", range(4))
def test_random_three_level_qps(seed):
    case = random_case(seed, 3)
    _, xs = run_alm(case, [S.Polynomial(15, 2), S.Polynomial(15, 1), S.Constant(5)], 100)
    e = [err(xs[i], case.answer) for i in (24, 49, 99)]
    assert e[0] > e[1] > e[2]
    # first order in the ratio asymptotically; pre-asymptotic while i is below nu
    # (seed 0 has nu ~ 55 on level 1: the slope rises 0.46 -> 0.79 from i = 25 to 400)
    slope = math.log(e[2] / e[1]) / math.log(51 / 101)
    assert 0.45 <= slope <= 1.15
    assert e[2] < 0.5 * err(torch.tensor(case.answer, dtype=F64), case.flat)


def test_paper_schedule_high_residual_is_ratio_times_nu():
    case = CASE["7"]
    n = 200
    ratio = (5 / n) / 15  # gamma_low / gamma_high at the last inner solve (i = n - 1)
    alm, xs = run_alm(case, [S.Constant(15), S.Harmonic(5)], n)
    assert math.isclose(alm.report().levels[0].violation_max, 2 * ratio, rel_tol=0.01)  # nu = 2
    assert math.isclose(err(xs[-1], case.answer) * n, 0.47, rel_tol=0.02)  # ||x_i - x*|| ~ 0.47 / i
    alm, xs = run_alm(case, [S.Constant(15), S.Harmonic(5)], n, reduction="mean")
    assert math.isclose(alm.report().levels[0].violation_max, 1 * ratio, rel_tol=0.01)  # nu halves under mean
    # under mean the low level's two rows weigh 1/2 each, and its limit is unchanged here
    assert err(xs[-1], case.answer) < 3e-3


FLAT_POLY = ["1", "2", "3", "5", "6", "7"]


@pytest.mark.parametrize("name", FLAT_POLY)
@pytest.mark.parametrize("sched", [S.Constant(15), S.Polynomial(15, 1)], ids=["constant", "growing"])
def test_one_level_converges_to_flat_closest_feasible(name, sched):
    case = CASE[name]
    flat, _ = lexicographic(np.array(case.c), qp_levels(case, flat=True), flat=True)
    if case.flat is not None:
        assert np.allclose(flat, case.flat, atol=1e-7)
    _, xs = run_alm(case, [sched], 60, flat=True)
    assert err(xs[-1], flat) <= 1e-6


@pytest.mark.parametrize("case", [CASE["4"], soc_ball_case()], ids=["4", "4-soc"])
def test_one_level_with_cones(case):
    # flat closest-feasible point of the two balls: on the segment 0 -> (3, 4) at
    # distance 2.75 from 0 (both violated by 1.75; by 1.75/sqrt 2 in the SOC form)
    _, xs = run_alm(case, [S.Polynomial(15, 1)], 60, flat=True)
    assert err(xs[-1], [1.65, 2.2]) <= 1e-4
    # with a constant penalty the curved problem converges like 1/sum(gamma) = 1/(15 i)
    _, xs = run_alm(case, [S.Constant(15)], 300, flat=True)
    e100, e300 = err(xs[99], [1.65, 2.2]), err(xs[299], [1.65, 2.2])
    assert math.isclose(e100 / e300, 3.0, rel_tol=0.1)
    assert e300 <= 3.5e-4


def test_one_level_random_qp_mean_weights():
    case = random_case(0, 2)
    _, xs = run_alm(case, [S.Constant(15)], 80, flat=True)
    assert err(xs[-1], case.flat) <= 1e-6


def test_remark_1_a_feasible_problem_gives_its_kkt_point():
    import cvxpy as cp

    rng = np.random.default_rng(7)
    n = 5
    x0 = rng.normal(size=n)
    A, G = rng.normal(size=(2, n)), rng.normal(size=(3, n))
    b, h = A @ x0, G @ x0 + rng.uniform(-0.5, 0.5, size=3)  # some inequalities active
    c = rng.normal(size=n) * 3
    x = cp.Variable(n)
    eq, ineq = A @ x - b == 0, G @ x - h <= 0
    cp.Problem(cp.Minimize(0.5 * cp.sum_squares(x - c)), [eq, ineq]).solve(**SOLVER)
    from problems import Block, Case, lin

    from lexalm import cones

    case = Case(
        "remark1",
        c.tolist(),
        [
            Block(0, cones.Zero(), lin(A.tolist(), b.tolist()), (2,)),
            Block(1, cones.Nonpositive(), lin(G.tolist(), h.tolist()), (3,)),
        ],
        x.value.tolist(),
        [0, 0],
    )
    alm, xs = run_alm(case, [S.Constant(15), S.Constant(5)], 120)
    assert err(xs[-1], x.value) <= 1e-6
    # cvxpy reports mu = -lambda (its Lagrangian is f + mu^T C; lexalm's is f - lambda^T C)
    assert np.allclose(alm.multipliers("b0").numpy(), -eq.dual_value, atol=1e-5)
    assert np.allclose(alm.multipliers("b1").numpy(), -ineq.dual_value, atol=1e-5)
    assert [lv.status for lv in alm.report()] == ["feasible", "feasible"]
    r = residuals(case, xs[-1])
    assert r["b0"].abs().max() < 1e-6 and r["b1"].max() < 1e-6
    assert (ineq.dual_value > 1e-3).any() and (ineq.dual_value < 1e-9).any()  # some active, some not


def test_one_level_mean_reduction_weighs_blocks_by_their_rows():
    # case 7 flat under "mean": the 1-row block weighs 1, the 2-row block 1/2 per row:
    # min (2 - s)_+^2 + (s^2 + (x2 + 1)_+^2) / 2 over s = x0 + x1 gives s = 4/3, x2 = -1,
    # then the objective splits s: (1/6, 7/6, -1); the sum form's flat answer is (0, 1, -1).
    case = CASE["7"]
    _, xs = run_alm(case, [S.Constant(15)], 80, flat=True, reduction="mean")
    assert err(xs[-1], [1 / 6, 7 / 6, -1]) <= 1e-6
