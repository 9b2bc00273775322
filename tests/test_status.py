"""The report's status rule: feasible, infeasible, not settled or unknown, from the history of each level's figures.

Against exact answers: every reference case (its levels' optimal violations say which are feasible) and the
two-interval problem, with exact inner solves and the default schedules; hand-made series for the fit.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from problems import CASES, exact_1d, inner_solve, interval_run, make_alm, residuals, soc_ball_case

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones
from lexalm.status import Point, decide, keep, limit, stands

pytestmark = pytest.mark.convergence


def first_correct(statuses: list[str], truth: str) -> int | None:
    """The first outer iteration (1-based) from which every status is the truth; None if the last is wrong."""
    wrong = [i for i, s in enumerate(statuses) if s != truth]
    if not wrong:
        return 1
    return wrong[-1] + 2 if wrong[-1] + 1 < len(statuses) else None


def test_limit_is_exact_on_series_in_its_rates():
    xs = [1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125]
    assert limit([[x] for x in xs], [2 + x - 3 * x * x for x in xs]).value == pytest.approx(2.0, abs=1e-12)
    two = limit([[x, 1 / (i + 2)] for i, x in enumerate(xs)], [1 + 2 * x - 1 / (i + 2) for i, x in enumerate(xs)])
    assert two.value == pytest.approx(1.0, abs=1e-9)  # two rates
    same = limit([[x, 3 * x] for x in xs], [0.5 + x for x in xs])  # proportional rates: one is dropped
    assert same.value == pytest.approx(0.5, abs=1e-9)
    flat = limit([[0.1]] * 4, [1.0, 1.0, 1.0, 1.0])  # the rate does not change: the value has stopped changing
    assert flat.value == 1.0 and flat.error == 0.0
    moving = limit([[0.1]] * 4, [1.0, 0.9, 0.8, 0.7])
    assert moving.error == pytest.approx(0.3)
    assert limit([[1.0], [0.5]], [1.0, 0.5]).error == math.inf  # two points: not determined


def test_a_noisy_limit_and_its_error_are_least_squares_in_the_rates():
    """Against torch's float64 least squares: the intercept of y over (1, x, x^2) and SPREAD standard errors of
    it, sigma^2 [(A^T A)^-1]_00 with sigma^2 the residual sum of squares over n - 3 (plus the rounding floor)."""
    from lexalm.status import SPREAD

    g = torch.Generator().manual_seed(2)
    for n in (7, 12, 40):
        x = 1 / (3 * torch.arange(1, n + 1, dtype=torch.float64))
        y = 0.7 + 2 * x - 5 * x**2 + 0.01 * torch.randn(n, generator=g, dtype=torch.float64)
        A = torch.stack([torch.ones(n, dtype=torch.float64), x, x**2], dim=1)
        coef = torch.linalg.lstsq(A, y[:, None]).solution[:, 0]
        sigma2 = float((y - A @ coef).square().sum()) / (n - 3)
        se = math.sqrt(sigma2 * float(torch.linalg.inv(A.T @ A)[0, 0]))
        fit = limit([[v] for v in x.tolist()], y.tolist())
        assert fit.value == pytest.approx(float(coef[0]), rel=1e-9)
        assert fit.error == pytest.approx(SPREAD * se + 1e-12 * float(y.abs().max()), rel=1e-9)


def test_decide_reads_the_three_regimes():
    rates = [1 / (3 * (i + 1) ** 2) for i in range(12)]
    to_zero = [Point(i + 1, (r,), 50 * r, 50 * r) for i, r in enumerate(rates)]
    assert decide(to_zero, 1e-3)[0] == "feasible"  # the current violation 0.1 is far above tol, its limit is 0
    to_two = [Point(i + 1, (r,), 2 - r, 2 - r) for i, r in enumerate(rates)]
    status, shift, _ = decide(to_two, 1e-3)
    assert status == "infeasible" and shift.value == pytest.approx(2.0, abs=1e-9)
    g = torch.Generator().manual_seed(0)
    noisy = [Point(i + 1, (r,), 1.5e-3 + 1e-3 * float(torch.randn((), generator=g)), 1e-3) for i, r in enumerate(rates)]
    assert decide(noisy, 1e-3)[0] == "not settled"  # a limit just above the tolerance, noise of its size
    assert decide([], 1e-3)[0] == "unknown"
    assert decide([*to_zero[:-1], Point(12, (rates[-1],), math.nan, 0.0)], 1e-3)[0] == "unknown"


def test_the_history_kept_is_at_most_80_points_over_the_last_half():
    points: tuple[Point, ...] = ()
    for i in range(1, 100_001):
        points = keep((*points, Point(i, (1 / i,), 1.0, 1.0)))
        assert len(points) <= 80
    assert points[0].iteration >= 50_000 and points[-1].iteration == 100_000


@pytest.mark.parametrize("case", [*CASES, soc_ball_case()], ids=lambda c: c.name)
def test_reference_cases_with_exact_inner_solves_read_right_from_iteration_8(case):
    """From the first iteration with five points in the window (the rule's minimum for a verdict) on."""
    x = torch.tensor(case.c, dtype=torch.float64).requires_grad_(True)
    alm = make_alm(case, x, None)  # the default schedules
    statuses = []
    for _ in range(40):
        inner_solve(alm, case, x)
        alm.update_multipliers(residuals(case, x.detach()))
        statuses.append([lv.status for lv in alm.report().levels])
    truth = ["feasible" if r == 0 else "infeasible" for r in case.residuals]
    for k, want in enumerate(truth):
        first = first_correct([s[k] for s in statuses], want)
        assert first is not None and first <= 8, (k, want, [s[k] for s in statuses])
    limits = alm.report().levels
    for k, want in enumerate(case.residuals):  # the limit shift of an infeasible level is its optimal violation
        if want > 0 and len([b for b in case.blocks if b.level == k]) == 1 and case.blocks[0].cone.event_ndim == 0:
            assert limits[k].shift_limit == pytest.approx(max(_max_row(case, k), 0), rel=0.05)


def _max_row(case, k):
    """The largest per-row optimal violation of level k at the answer (one block, elementwise cone)."""
    (blk,) = [b for b in case.blocks if b.level == k]
    c = blk.fn(torch.tensor(case.answer, dtype=torch.float64))
    return float(blk.cone.violation(c.reshape(-1)).max())


@pytest.mark.parametrize("T", [1.0, 100.0])
def test_the_two_interval_problem_reads_right_from_iteration_8(T):
    """x <= 0 over x >= T: level 0 feasible (its violation is still ~T/(3(i+1)^3) at i = 8), level 1 infeasible
    by T. The old rule (largest shift > tol) called level 0 infeasible until i = 334 (T = 1) and i ~ 33,000
    (T = 100) with the paper's schedule."""
    _, reports = interval_run(T, 40)
    for k, want in enumerate(["feasible", "infeasible"]):
        first = first_correct([r.levels[k].status for r in reports], want)
        assert first is not None and first <= 8, [r.levels[k].status for r in reports]
    assert reports[-1].levels[1].shift_limit == pytest.approx(T, rel=1e-3)


def test_a_level_is_unknown_until_it_has_rows_at_an_update():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("a", cones.Nonpositive(), priority=0, shape=(3,)),
        ConstraintBlock("b", cones.Nonpositive(), priority=1, shape=(3,))], method=IALM())  # fmt: skip
    assert [lv.status for lv in alm.report()] == ["unknown", "unknown"]
    assert "no multiplier update yet" in str(alm.report())
    empty = (torch.zeros(0), torch.zeros(0, dtype=torch.long))
    for _ in range(10):
        alm.update_multipliers({"a": torch.ones(3), "b": empty})
    rep = alm.report()
    assert rep.levels[1].status == "unknown" and "no rows at the last update" in str(rep)
    assert rep.levels[0].status == "infeasible"  # a constant violation of 1 that the update cannot move


def test_a_rate_that_barely_moves_is_not_traded_against_the_limit():
    """A rate that changes by 1e-6 over the window (one early point before a schedule's cap) and a shift that sits
    at 2: the limit is 2. Before, the pseudo-inverse split the intercept with the near-constant column and gave
    0.667 +- 0.0002: a confident wrong limit."""
    x = [[1.0 + 1e-6]] + [[1.0]] * 7
    y = [2.0, 2.001, 1.999, 2.0, 2.0005, 1.9995, 2.0, 2.0]
    lim = limit(x, y)
    assert lim.lower <= 2.0 <= lim.upper and lim.error < 0.01
    # and a rate that moves is still fitted: y = 2 + 3x over x in [0.5, 1]
    xs = [1 / (1 + k / 7) for k in range(8)]
    assert limit([[v] for v in xs], [2 + 3 * v for v in xs]).value == pytest.approx(2.0, abs=1e-9)


def test_a_single_level_is_decided_by_whether_its_figures_stopped_changing():
    """One level: no rates. The limit is the last value, its uncertainty the spread (a crash before this test)."""
    flat = [Point(i + 1, (), 0.2, 0.2) for i in range(10)]
    assert decide(flat, 1e-3)[0] == "infeasible" and limit([()] * 4, [0.2] * 4).value == pytest.approx(0.2)
    assert decide([Point(i + 1, (), 0.0, 0.0) for i in range(10)], 1e-3)[0] == "feasible"


def test_a_jump_of_the_last_points_is_not_read_as_a_limit():
    """The toy car's pedestrian level at the quick budget (seed 3's largest shifts, outer iterations 1-15, the
    paper's schedule: rate 1/(3(i+1))): B's violation rose over the last three updates (0.8 -> 1.4), and the fit
    extrapolated that to a limit of 5.6, four times further than the window ever moved; the level was read
    infeasible. A limit beyond reach of the window's own spread is not a verdict."""
    shifts = [2.04, 1.26, 0.93, 1.14, 0.81, 0.91, 0.86, 0.95, 0.84, 0.88, 0.8, 0.91, 1.29, 1.4, 1.36]
    points = [Point(i + 1, (1 / (3 * (i + 2)),), s, s) for i, s in enumerate(shifts)]
    status, shift, _ = decide(points, 1e-3)
    assert abs(shift.value - shifts[-1]) > 2 * (max(shifts[7:]) - min(shifts[7:]))  # the fit does extrapolate
    assert status == "not settled"
    steady = [Point(i + 1, (1 / (3 * (i + 2)),), 1.0 + 0.5 / (i + 2), 1.0 + 0.5 / (i + 2)) for i in range(15)]
    assert decide(steady, 1e-3)[0] == "infeasible"  # a trend toward 1 that the window shows still is one


def _fed(seq, alm=None):
    """A two-level ALM fed the top level's residual ``seq`` directly (the low level violated by 1 throughout)."""
    x = torch.zeros(1, requires_grad=True)
    alm = alm or HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("top", cones.Nonpositive(), priority=0, shape=(1,)),
        ConstraintBlock("low", cones.Nonnegative(), priority=1, shape=(1,))], method=IALM())  # fmt: skip
    statuses = []
    for r in seq:
        alm.update_multipliers({"top": torch.tensor([r]), "low": torch.tensor([-1.0])})
        statuses.append(alm.report().levels[0].status)
    return alm, statuses


NOISY = [-1.0] * 12 + [0.004, -1.0, 0.004, -1.0] + [0.004] * 3 + [-1.0] * 14  # spikes 4x tol, then a stretch above
DIPS = [0.01] * 12 + [-1.0, 0.01, -1.0, 0.01] + [0.01] * 4 + [-1.0] * 14  # above tol with dips, then feasible


def test_a_verdict_stands_through_a_noisy_window_while_the_medians_agree():
    """Feasible (shift 0) for 12 updates, then spikes of 4e-3 every other update: the fit's uncertainty widens
    and the rule alone reads not settled at updates 15 and 16 (before: the report said so, a flicker counted as a
    status change); the medians are still 0, so the feasible verdict stands. Three updates above tol in a row
    lapse it but do not make the level infeasible: its violations (0 at the spikes' gaps) cannot be fitted above
    tol (before, update 17 read infeasible, of a level feasible again from update 20 on). Once the window's
    figures are all 0 the level reads feasible again."""
    _, statuses = _fed(NOISY)
    assert statuses[7:16] == ["feasible"] * 9  # updates 8-16
    assert statuses[16:27] == ["not settled"] * 11  # updates 17-27
    assert statuses[27:] == ["feasible"] * 6
    assert sum(a != b for a, b in itertools.pairwise(statuses[9:])) == 2


def test_an_infeasible_verdict_stands_through_dips_while_the_newer_half_holds():
    """Above tol (1e-2) for 12 updates: infeasible from update 8. Two dips to feasible residuals at 13 and 15
    widen the fits (the rule alone reads not settled at 13-24); the newer half's median shift holds, so the
    verdict stands, also over the first updates back at a feasible residual (21-24), and lapses once that median
    falls (25); the level reads feasible once the window's figures are 0 (29)."""
    _, statuses = _fed(DIPS)
    assert statuses[:7] == ["not settled"] * 7
    assert statuses[7:24] == ["infeasible"] * 17  # updates 8-24
    assert statuses[24:28] == ["not settled"] * 4 and statuses[28:] == ["feasible"] * 6
    rule = [decide(alm_history, 1e-3)[0] for alm_history in _histories(DIPS)]
    assert rule[12:24] == ["not settled"] * 12  # what stands() kept the verdict through


BAND = [0.564, 0.533, 0.512, 1.263, 0.745, 0.428, 0.402, 0.397]  # eq-cap-band's band, cosine, seed 1: updates 8-15
BAND_RATES = [6.51e-4, 4.57e-4, 3.33e-4, 2.50e-4, 1.93e-4, 1.52e-4, 1.21e-4, 9.88e-5]


def test_an_infeasible_level_approaching_its_limit_from_above_keeps_its_verdict():
    """tests/practical.py's eq-cap-band under the cosine, seed 1: the band (infeasible, 0.3 a row in the limit)
    falls from 0.55 toward 0.3 and spikes at update 11. Its newer half's median shift keeps 0.76 of the older
    half's; before, an infeasible verdict stood only above 0.9 of it, so the band read not settled at updates
    15-20 between two infeasible stretches. Its rate fell to 0.35 between the halves: a feasible level's lag
    would have fallen as far, so the verdict stands (above the square root of that fall). A lag that does fall
    with its rate lapses, and without rates the part kept is 0.9 still."""
    points = [Point(i + 1, (1 / (3 * (i + 2) ** 3),), 0.6, 0.6) for i in range(7)]
    points += [Point(8 + k, (r,), y, y) for k, (r, y) in enumerate(zip(BAND_RATES, BAND, strict=True))]
    assert decide(points, 1e-3)[0] == "not settled"  # the spike widens the fits
    assert stands("infeasible", points, 1e-3)
    lag = [Point(p.iteration, p.rates, 300 * p.rates[0], 300 * p.rates[0]) for p in points]  # 0.2 -> 0.03
    assert not stands("infeasible", lag, 1e-3)
    bare = [Point(p.iteration, (), p.shift, p.violation) for p in points]
    assert not stands("infeasible", bare, 1e-3)  # 0.76 < 0.9


def _histories(seq):
    """The top level's status history after each update of :func:`_fed`."""
    alm, out = _fed([])[0], []
    for r in seq:
        _fed([r], alm)
        rows = alm.state_dict()["history"][0].tolist()  # the checkpoint's record: iteration, shift, violation, rates
        out.append(tuple(Point(int(r[0]), tuple(r[3:]), r[1], r[2]) for r in rows))
    return out


def test_verdicts_travel_checked_with_the_state_dict():
    alm, statuses = _fed(NOISY[:15])
    state = alm.state_dict()
    assert state["verdicts"] == ["feasible", "infeasible"]
    fresh, _ = _fed([])
    fresh.load_state_dict(state)
    assert fresh.report().levels[0].status == statuses[-1] == "feasible"
    for bad in (["feasible"], ["maybe", ""], "feasible"):
        other, _ = _fed([])
        with pytest.raises(ValueError, match="'verdicts' must give one of"):
            other.load_state_dict({**state, "verdicts": bad})
        assert other.outer_iteration == 0


def test_a_feasible_lowest_level_that_the_objective_pulls_against_is_not_called_infeasible():
    """x <= 100 over x >= 0, objective (x + 10)^2 (exact solves): both levels feasible at the answer x = 0, the
    floor active with multiplier 20. Its lowest-level penalty 5/(i+1) lets the objective pull its violation down
    only like a power of i (5.9e-3 at update 30), a law the fit does not have, and its median shift falls to
    about a fifth from one half of the window to the next, faster than an infeasible level's can. Before the
    infeasible verdict asked the shift to hold (as a standing one must), the floor read infeasible from update 8
    to 30."""
    _, floor = exact_1d([(cones.Nonpositive(), 100.0), (cones.Nonnegative(), 0.0)], lambda x: (x + 10).square().sum())
    assert "infeasible" not in floor


def test_a_feasible_level_below_an_infeasible_one_is_not_called_infeasible():
    """x <= 1 over x >= 2 over x <= 1, objective x^2 (exact solves): levels 0 and 2 feasible, level 1 infeasible by
    1. Level 2's figures are level 0's (the same constraint), its lag set by the ratio of levels 1 and 0, which
    is not among level 2's rates; before the trend condition it read infeasible at updates 8-17."""
    top, middle, low = exact_1d(
        [(cones.Nonpositive(), 1.0), (cones.Nonnegative(), 2.0), (cones.Nonpositive(), 1.0)], lambda x: x.square().sum()
    )
    assert top[9:] == ["feasible"] * 21 and middle[9:] == ["infeasible"] * 21
    assert "infeasible" not in low and low[-1] == "feasible"


def test_a_feasible_verdict_lapses_once_both_fits_put_the_violation_above_tol():
    """x <= 0 over x >= 0.03, objective 1e4 (x - 1)^2 (exact solves): the floor is infeasible by 0.03, but the
    objective holds x above 0.03 while the cap lags (x = 0.26 at update 16), so the floor's violation is 0 for
    the first 24 updates and reads feasible; then the cap closes in and the floor's violation rises to 0.027.
    Before, the feasible verdict stood to the end on the window's medians (ten of its sixteen points are 0),
    and the report said "feasible: largest violation 0.0274". Both fits now put its limit above tol: the
    verdict lapses (not settled)."""
    _, floor = exact_1d([(cones.Nonpositive(), 0.0), (cones.Nonnegative(), 0.03)],
                         lambda x: 1e4 * (x - 1).square().sum())  # fmt: skip
    assert floor[-1] == "not settled"
