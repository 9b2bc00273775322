"""The problems of benchmarks/practical.py (``benchmarks/practical_problems.py``): their exact answers against closed
forms, hand bounds and an independent solver (scipy's SLSQP on the same data), the oracle's shifted problem feasible
at the exact answer, and the benchmark's loop equal to tests/practical.py's ``train``."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.append(str(Path(__file__).resolve().parents[1] / "benchmarks"))  # after tests/: its practical.py is the CLI
import practical as mlp  # tests/practical.py
import practical_problems as pp
import practical_runs as pr

from lexalm import cones


def test_the_two_level_problem_is_its_closed_form():
    """x0 <= 0 over (x0 >= 1, x1 <= 0), objective 0.5||x - (5, 5)||^2: x* = 0, least violations 0 and 1, the
    floor's row short by 1, objective 25."""
    e = pp.case("two-level").exact
    assert e.feasible == (True, False)
    np.testing.assert_allclose(e.point, [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(e.violations, [0.0, 1.0], atol=1e-6)
    assert e.objective == pytest.approx(25.0, rel=1e-6)
    assert e.shifts["floor"].tolist() == pytest.approx([1.0], abs=1e-6)
    assert e.shifts["cap1"].tolist() == pytest.approx([0.0], abs=1e-6)


def test_the_stalling_problem_is_reference_case_7():
    """x0 + x1 >= 2 over (x0 + x1 <= 0, x2 <= -1), c = (1, 2, 3): x* = (0.5, 1.5, -1), least violations 0 and 2
    (docs: shared/reference lexicographic case 7), objective 0.5 (0.25 + 0.25 + 16) = 8.25."""
    e = pp.case("stall-small").exact
    assert e.feasible == (True, False)
    np.testing.assert_allclose(e.point, [0.5, 1.5, -1.0], atol=1e-6)
    np.testing.assert_allclose(e.violations, [0.0, 2.0], atol=1e-6)
    assert e.objective == pytest.approx(8.25, rel=1e-6)
    assert e.shifts["low"].tolist() == pytest.approx([2.0, 0.0], abs=1e-6)


def test_the_indexed_cap_floor_is_its_closed_form():
    """x_r <= 0 over x_r >= b_r on 8 rows: x* = min(y, 0) off the floor and 0 on it, the floor's least violation
    ||b|| (each floor row short by its b_r), objective mean (x* - y)^2 / 2."""
    c = pp.case("indexed-cap-floor")
    y, b, rows = (c.data[k].double() if k != "floor_rows" else c.data[k] for k in ("y", "b", "floor_rows"))
    x = torch.minimum(y, torch.zeros_like(y))
    x[rows] = 0.0
    e = c.exact
    assert e.feasible == (True, False)
    np.testing.assert_allclose(e.point, x.numpy(), atol=1e-6)
    assert e.violations[1] == pytest.approx(float(b.norm()), rel=1e-6)
    assert e.objective == pytest.approx(float(0.5 * (x - y).square().mean()), rel=1e-6)
    np.testing.assert_allclose(e.shifts["floor"].numpy(), b.numpy(), atol=1e-6)


@pytest.mark.parametrize("name", ["quickstart", "mono-cap-eq", "eq-cap-band", "minibatch"])
def test_the_mlp_problems_shift_each_infeasible_row_by_0_3(name):
    """In function space the infeasible level asks 0.8 where the cap allows 0.5: each of its rows misses by 0.3,
    the level by tests/practical.py's ``shift``; the levels above are feasible."""
    c = pp.case(name)
    problem = c.data["problem"]
    e = c.exact
    assert list(e.feasible) == problem.feasible
    low = e.lowest_infeasible
    assert e.violations[low] == pytest.approx(problem.shift, rel=1e-6)
    for name_, _, rows in c.levels[low]:
        np.testing.assert_allclose(e.shifts[name_].numpy(), np.full(rows, 0.3), atol=1e-6)


def _slsqp(fun, x0, ineq: list[tuple[np.ndarray, np.ndarray]], eq: list[tuple[np.ndarray, np.ndarray]] = ()):
    """scipy's SLSQP: minimise ``fun`` subject to ``A x + a >= 0`` (each of ``ineq``) and ``B x + b = 0``."""
    from scipy.optimize import minimize

    cons = [{"type": "ineq", "fun": lambda x, A=A, a=a: A @ x + a, "jac": lambda x, A=A: A} for A, a in ineq]
    cons += [{"type": "eq", "fun": lambda x, B=B, b=b: B @ x + b, "jac": lambda x, B=B: B} for B, b in eq]
    out = minimize(fun, x0, jac=True, constraints=cons, method="SLSQP", options={"maxiter": 500, "ftol": 1e-14})
    assert out.status in (0, 8), out.message  # 8: the line search cannot gain at 1e-14 (the caller checks the value)
    assert all(min(A @ out.x + a) >= -1e-8 for A, a in ineq) and all(max(abs(B @ out.x + b)) <= 1e-8 for B, b in eq)
    return out


def _design(X: torch.Tensor) -> np.ndarray:
    return np.hstack([X.double().numpy(), np.ones((len(X), 1))])


def _mean_row(D: np.ndarray, mask: torch.Tensor) -> np.ndarray:
    return D[mask.numpy()].mean(0)


def test_the_logistic_problem_s_answer_agrees_with_an_independent_solve():
    """Levels 0-1 are feasible (z = -0.3 everywhere: a bias alone meets the box, the band and the budget); level 2
    is not: under the budget and the box, mean_pos >= 1.8 needs a positive-mean shortfall of at least
    1.8 - (-0.3 + 2 (1 - p)) / p (p the positives' share); SLSQP on the 6 parameters, with the two targets' shortfalls
    as variables, finds the cascade's least violation and, with those shortfalls held, its objective."""
    c = pp.case("logistic-fair")
    X, y, group, pos = (c.data[k] for k in ("X", "y", "group", "pos"))
    D, e = _design(X), c.exact
    assert e.feasible == (True, True, False)
    witness = torch.nn.Linear(5, 1)
    with torch.no_grad():
        witness.weight.zero_(), witness.bias.fill_(-0.3)
        at = c.full(witness)[1]
    assert all(float(c.cones[n].violation(at[n]).max()) <= 1e-7 for n in ("box", "parity", "budget"))
    p = float(pos.double().mean())
    assert e.violations[2] >= 1.8 - (-0.3 + 2 * (1 - p)) / p
    mp, mn, mg, mo = _mean_row(D, pos), _mean_row(D, ~pos), _mean_row(D, group), _mean_row(D, ~group)
    pad = lambda A: np.hstack([A, np.zeros((A.shape[0], 2))])  # noqa: E731  (rows on (θ, s_pos, s_neg))
    above = [(pad(-D), np.full(len(D), 2.0)), (pad(D), np.full(len(D), 2.0)), (pad(-(mg - mo)[None]), [0.2]),
             (pad((mg - mo)[None]), [0.2]), (pad(-D.mean(0)[None]), [-0.3])]  # fmt: skip
    targets = [(np.hstack([mp, [1.0, 0.0]])[None], [-1.8]), (np.hstack([-mn, [0.0, 1.0]])[None], [-1.8])]
    x0 = np.r_[np.zeros(5), -0.3, 3.0, 3.0]
    out = _slsqp(lambda x: (x[6] ** 2 + x[7] ** 2, np.r_[np.zeros(6), 2 * x[6], 2 * x[7]]), x0, above + targets)
    assert math.sqrt(out.fun) == pytest.approx(e.violations[2], rel=1e-4)
    s = np.array([float(e.shifts["pos"][0]), float(e.shifts["neg"][0])]) + 1e-7
    yn = y.double().numpy()

    def bce(x):
        z = D @ x[:6]
        return float(np.mean(np.logaddexp(0, z) - yn * z)), np.r_[D.T @ (1 / (1 + np.exp(-z)) - yn) / len(z), 0, 0]

    held = [(np.zeros((2, 8)) + np.eye(2, 8, 6) * -1, s)]  # s_pos, s_neg <= their least values
    out = _slsqp(bce, out.x, above + targets + held)
    assert out.fun == pytest.approx(e.objective, rel=1e-5)


def test_the_box_regression_s_answer_agrees_with_an_independent_solve():
    """w = 0 meets the box and the group-mean equality (levels 0-1 feasible); the box caps every mean at 1 in size,
    so the targets 1.3 and -1.3 miss by at least 0.3 each (least violation >= 0.3 sqrt 2); SLSQP (a least-squares
    problem in the 5 parameters under the box and the equality) finds the cascade's least violation at the
    cascade's point (level 2's only minimiser, so the objective stage keeps it), hence its objective."""
    c = pp.case("box-regression")
    X, y, group, subsets, t = (c.data[k] for k in ("X", "y", "group", "subsets", "targets"))
    D, e = _design(X), c.exact
    assert e.feasible == (True, True, False)
    assert e.violations[2] >= 0.3 * math.sqrt(2)
    M = np.stack([_mean_row(D, s) for s in subsets])
    r0 = -t.double().numpy()
    box = [(-D, np.ones(len(D))), (D, np.ones(len(D)))]
    parity = [((_mean_row(D, group) - _mean_row(D, ~group))[None], [0.0])]
    out = _slsqp(lambda x: (float(np.sum((M @ x + r0) ** 2)), 2 * M.T @ (M @ x + r0)), np.zeros(5), box, parity)
    assert math.sqrt(out.fun) == pytest.approx(e.violations[2], rel=1e-4)
    np.testing.assert_allclose(out.x, e.point, atol=1e-4)  # level 2 has one minimiser: the objective has no choice
    assert float(np.mean((D @ out.x - y.double().numpy()) ** 2)) == pytest.approx(e.objective, rel=1e-4)


@pytest.mark.parametrize("name", list(pp.CASES))
def test_the_exact_answer_meets_the_oracle_s_shifted_problem(name):
    """The oracle's blocks (the infeasible levels' sets enlarged by the exact per-row shifts) hold at the exact
    answer, the feasible levels' sets too; on the original sets the infeasible level misses by its least
    violation (the oracle's problem is the shifted one)."""
    c = pp.case(name)
    e = c.exact
    model = c.model()
    alm, _ = pr.build(c, "oracle", torch.optim.SGD(model.parameters(), lr=0.1))
    sets = {b.name: b.cone for b in alm.blocks}
    for k, lv in enumerate(c.levels):
        for block, _, _ in lv:
            assert isinstance(sets[block], cones.Enlarged) == (not e.feasible[k]), block
            assert float(sets[block].violation(e.residuals[block]).max()) <= 1e-6, block
        violation = math.hypot(*(float(cone.violation(e.residuals[n]).norm()) for n, cone, _ in lv))
        assert violation == pytest.approx(e.violations[k], abs=1e-5), k


def test_an_enlarged_set_s_radii_follow_the_rows_given_by_index():
    """Radii.fit gives an Enlarged set the radii of the rows a call gives: its projection of rows by index is the
    full set's projection of those rows."""
    radius = torch.tensor([0.0, 0.5, 1.0, 2.0])
    enlarged = cones.Enlarged(cones.Nonnegative(), radius.clone())
    radii = pr.Radii({"floor": (enlarged, radius)})
    c = torch.tensor([-1.0, -1.0, -1.0, -1.0])
    whole = cones.Enlarged(cones.Nonnegative(), radius).project(c)
    idx = torch.tensor([3, 1])
    radii.fit({"floor": (c[idx], idx)})
    assert enlarged.project(c[idx]).tolist() == whole[idx].tolist() == [-1.0, -0.5]
    radii.fit({"floor": c})
    assert enlarged.project(c).tolist() == whole.tolist() == [0.0, -0.5, -1.0, -1.0]


@pytest.mark.parametrize("name", ["quickstart", "minibatch"])
@pytest.mark.parametrize("anneal", [False, True])
def test_the_benchmark_s_adam_loops_are_tests_practical_train(name, anneal):
    """benchmarks/practical.py's adam and adam-cos loops repeat tests/practical.py's train bit for bit (a short
    budget), so the theory page's table is one of its outputs."""
    torch.set_num_threads(1)
    _, reports, objective = mlp.train(mlp.PROBLEMS[name](), seed=1, anneal=anneal, outer=2, inner=10)
    run = pr.train(pp.case(name), "default", pr.loop("adam-cos" if anneal else "adam"), 1, outer=2, inner=10)
    assert run.objective == objective
    assert run.shift == reports[-1].levels[-1].shift_norm
    assert run.statuses == [lv.status for lv in reports[-1].levels]


def test_the_default_s_ladder_settings_reach_its_inexact_regime():
    """benchmarks/practical.py --ladder: the default's ALM runs the Ladder given (its penalties grown by hand: the
    two-level problem's top level 30 * (1 + 2) after two updates), and without one the default's own."""
    from lexalm import Ladder

    c = pp.case("two-level")
    model = c.model()
    alm, _ = pr.build(c, "default", torch.optim.Adam(model.parameters(), lr=1e-2), ladder=Ladder(growth=1))
    assert alm.method.inexact.growth == 1.0
    plain, _ = pr.build(c, "default", torch.optim.Adam(model.parameters(), lr=1e-2))
    assert plain.method.inexact.growth == 0.0
    run = pr.train(c, "default", pr.loop("adam"), 0, outer=2, inner=5, ladder=Ladder(growth=1))
    assert run.diverged is None
    top = c.levels[0][0][0]
    for _ in range(2):
        alm.update_multipliers({n: v.detach() for n, v in c.full(model)[1].items()})
    assert alm.penalty(top) == pytest.approx(30.0 * 3)


def test_a_ladder_setting_of_true_or_false_is_a_bool():
    """benchmarks/practical.py --ladder restart=false hold=3 growth=1: the flag a bool (any case), the count an int,
    the ladder built with them; a value Ladder refuses exits naming it."""
    import argparse
    import importlib.util

    spec = importlib.util.spec_from_file_location("practical_cli", Path(pr.__file__).with_name("practical.py"))
    cli = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(cli)  # type: ignore[union-attr]
    ladder = cli._ladder(argparse.Namespace(method="default", ladder=["restart=FALSE", "hold=3", "growth=1"]))
    assert ladder.restart is False and ladder.hold == 3 and ladder.growth == 1.0
    assert cli._ladder(argparse.Namespace(method="default", ladder=["restart=true"])).restart is True
    with pytest.raises(SystemExit, match=r"ladder.*restart"):
        cli._ladder(argparse.Namespace(method="default", ladder=["restart=0"]))


def test_an_indexed_run_s_shift_estimate_covers_every_row(monkeypatch):
    """Where outer updates give a few rows by index, the run's shift estimate is the level's over all its rows: the
    paper's method's Chiche-Gilbert estimate c - max(c - lambda / gamma, 0) of the 8 floor rows, by hand from the
    final multipliers and iterate (it was the last update's rows' only: none of the floor's here, so 0)."""
    torch.set_num_threads(1)
    built, build = [], pr.build
    monkeypatch.setattr(pr, "build", lambda *a, **kw: built.append(build(*a, **kw)) or built[-1])
    case = pp.case("indexed-cap-floor")
    run = pr.train(case, "ialm", pr.loop("adam"), 0, outer=3, inner=20)
    alm = built[0][0]
    x = alm.param_groups[0]["params"][0].detach()
    c = x[case.data["floor_rows"]] - case.data["b"]
    lam, gamma = alm.multipliers("floor"), alm.penalty("floor")
    by_hand = float((c - (c - lam / gamma).clamp(min=0)).norm())
    assert run.shift == pytest.approx(by_hand, rel=1e-5)


def test_a_shifted_level_s_interval_holds_its_exact_shift_on_the_two_level_problem():
    """The floor x0 >= 1 under the cap x0 <= 0 (two-level), Adam, 30 x 200: the default certifies the floor, freezes
    its shift a little low (its estimates' average lags) and reaches the exact violation 1 on the enlarged set; the
    report's interval of the largest row shift holds the exact 1 (it read 0.9934 +- 0.0066 before its error took in
    how far the level's largest row violation is from the frozen shift: 0.9934 +- 0.0132 now) and the status is
    "infeasible"."""
    torch.set_num_threads(1)
    run = pr.train(pp.case("two-level"), "default", pr.loop("adam"), 0)
    limit, error = run.interval
    assert abs(limit - 1.0) <= error and limit - error > 1e-3, run.interval
    assert run.statuses == ["feasible", "infeasible"]
