"""The default method (:class:`lexalm.ShiftAware`) against exact lexicographic answers.

Exact inner solves (Newton, float64, ``problems.run_exact``): the reference cases of ``problems.py``, seeded random
3-level QPs (cvxpy level by level), the curved cases, differential-IK stacks and the classes of the issue that made
it the default (a never-active many-row level over a feasible one, nested caps, a problem in other units): within
1e-6 of the exact answer by outer iteration 30, no wrong definite status from i = 10, the printed shift's interval
around the exact shift. Inexact inner solves (Adam): the infeasible level's multipliers stop growing once its
shift is known. And the method's own contract: given penalties refused, checkpoints that resume exactly.
"""

from __future__ import annotations

import contextlib
import copy
import math

import pytest
import torch
from problems import (
    CASE,
    CASES,
    NN,
    NP,
    Block,
    Case,
    errors,
    ik_case,
    lin,
    reached,
    residuals,
    run_exact,
    scaled,
    soc_ball_case,
    touching_case,
)
from test_staged import cylinder_case, random_cases
from torch import Tensor

from lexalm import IALM, ConstraintBlock, HierarchicalALM, ShiftAware, cones
from lexalm.cones import Enlarged

pytestmark = pytest.mark.convergence

F64 = torch.float64


def classes() -> list[Case]:
    """The issue's classes 2-4 as cases (exact answers by hand)."""
    b = torch.linspace(100, 200, 400, dtype=F64)
    never = Case("never-active", [5.0], [
        Block(0, NP, lambda x: x - b, (400,)),  # 400 rows x <= b_i, never active
        Block(1, NP, lin([[1]], [0]), (1,)),  # x <= 0, feasible under them: the answer 0
    ], [0.0], [0.0, 0.0])  # fmt: skip
    nested = Case("nested-caps", [2.0], [Block(0, NP, lin([[1]], [0.004]), (1,)), Block(1, NP, lin([[1]], [0]), (1,))],
                  [0.0], [0.0, 0.0])  # fmt: skip
    units = Case("units", [3.0], [Block(0, NP, lin([[1]], [-0.6]), (1,)), Block(1, NN, lin([[1]], [0]), (1,))],
                 [-0.6], [0.0, 0.6])  # fmt: skip
    return [group_means(), never, nested, units]


def group_means(seed: int = 0) -> Case:
    """The issue's class 1 on a linear model p = X w (w in R^4, objective ||w - c||^2 / 2): priority 0 a box
    -1 <= p <= 1 on each of 400 predictions, priority 1 one equality between the two groups' means, priority 2
    three targets on the means that conflict with it. Exact answer: cvxpy level by level."""
    import numpy as np
    from exact import lexicographic
    from problems import Z, qp_levels

    rng = np.random.default_rng(seed)
    X = rng.normal(size=(400, 4)) * 0.3
    X[:200] += 0.2  # two groups
    a, b = X[:200].mean(0), X[200:].mean(0)
    box = Block(0, NP, lin(np.concatenate([X, -X]).tolist(), [1.0] * 800), (800,))
    equal = Block(1, Z, lin([(a - b).tolist()], [0.0]), (1,))
    targets = Block(2, Z, lin([a.tolist(), b.tolist(), X.mean(0).tolist()], [0.5, -0.5, 0.2]), (3,))
    c = rng.normal(size=4)
    case = Case("group-means", c.tolist(), [box, equal, targets], [], [])
    x, viol = lexicographic(c, qp_levels(case))
    case.answer, case.residuals = x.tolist(), viol
    return case


# touching cases: the shifted problem has no multiplier (a tangency); they converge sublinearly, see below
EXACT = [*CASES[:3], *CASES[4:], soc_ball_case(), cylinder_case(), *random_cases(), *classes()]
EXACT += [c for c in (ik_case(s) for s in (1, 3, 4, 6, 8, 16, 17)) if c is not None]
TOUCHING = [CASE["4"], *(touching_case(seed, soc) for seed in range(3) for soc in (False, True))]


def statuses_from(case: Case, reports: list, start: int = 10) -> list[list[str]]:
    """Every level's status at each update from ``start`` (1-based) on."""
    return [[lv.status for lv in r.levels] for r in reports[start - 1 :]]


def truth(case: Case, tol: float = 1e-3) -> list[str]:
    return ["infeasible" if v > tol else "feasible" for v in case.residuals]


def wrong(statuses: list[str], right: list[str]) -> list[int]:
    return [
        k for k, (s, t) in enumerate(zip(statuses, right, strict=True)) if s in ("feasible", "infeasible") and s != t
    ]


@pytest.mark.parametrize("case", EXACT, ids=lambda c: c.name)
def test_exact_inner_solves_reach_1e_6_by_30_with_no_wrong_status_from_10(case):
    reports: list = []
    alm, xs = run_exact(case, 30, reports=reports)
    errs = errors(case, xs)
    first = reached(errs, 1e-6)
    assert first is not None and first <= 30, f"error {errs[-1]:.2e} at 30"
    right = truth(case)
    for i, s in enumerate(statuses_from(case, reports), start=10):
        assert not wrong(s, right), (i, s, right)
    assert [lv.status for lv in reports[-1].levels] == right
    assert all(alm.penalty(b.name) <= 1e6 for b in alm.blocks)  # bounded: 1e3 u, raised where slow to 1e3 times that


@pytest.mark.parametrize("case", TOUCHING, ids=lambda c: c.name)
def test_a_level_touching_a_curved_one_above_reaches_1e_5_by_30(case):
    """No multiplier exists at the answer (the shifted set touches the ball or cone at one point): the last stage
    converges sublinearly. Measured: touch-0 and touch-soc-0 at 5e-6 and 9.9e-6 at 30, the others 1e-6."""
    reports: list = []
    _, xs = run_exact(case, 30, reports=reports)
    assert errors(case, xs)[-1] <= 1e-5
    right = truth(case)
    assert all(not wrong(s, right) for s in statuses_from(case, reports))


def run_lbfgs(case: Case, outer: int) -> tuple[HierarchicalALM, list[Tensor]]:
    """The default method under the LBFGS driver of :class:`lexalm.ShiftAware`'s docstring (max_iter 200,
    tolerance_grad 1e-12, tolerance_change 1e-15, strong Wolfe; one step a closure per outer iteration), float64."""
    x = torch.tensor(case.c, dtype=F64, requires_grad=True)
    opt = torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                            tolerance_change=1e-15)  # fmt: skip
    blocks = [ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
              for k, b in enumerate(case.blocks)]  # fmt: skip
    alm = HierarchicalALM(opt, blocks)
    target = torch.tensor(case.c, dtype=F64)

    def closure() -> Tensor:
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - target).square().sum(), residuals(case, x))
        loss.backward()
        return loss

    xs = []
    for _ in range(outer):
        alm.step(closure)
        alm.update_multipliers(residuals(case, x.detach()))
        xs.append(x.detach().clone())
    return alm, xs


@pytest.mark.parametrize("case", TOUCHING, ids=lambda c: c.name)
def test_the_documented_lbfgs_driver_reaches_1e_6_by_100_on_the_touching_cases(case):
    """The pin grows at every update whose parameters moved, not only after a stationary inner solve: LBFGS's last
    solves stop at a gradient of 1e-6 to 1e-4 (round-off of the pin's multipliers in the value). Before, four of these
    seven ended short at 100: touch-1 1.2e-3, touch-2 1.2e-4, touch-soc-0 4.0e-5, touch-soc-1 1.1e-5."""
    alm, xs = run_lbfgs(case, 100)
    errs = errors(case, xs)
    assert errs[-1] <= 1e-6, f"error {errs[-1]:.2e} at 100 (1e-6 from {reached(errs, 1e-6)})"
    assert [lv.status for lv in alm.report().levels] == truth(case)


def _exact_shift_max(case: Case, level: int) -> float:
    """The largest entry of the level's shift at the exact answer: |r - P_K(r)| over its (polyhedral) blocks."""
    x = torch.tensor(case.answer, dtype=F64)
    out = 0.0
    for k, b in enumerate(case.blocks):
        if b.level == level:
            r = residuals(case, x)[f"b{k}"]
            out = max(out, float((r - b.cone.project(r)).abs().max()))
    return out


POLYHEDRAL = [c for c in EXACT if all(not isinstance(b.cone, cones.SecondOrder) and b.shape != () for b in c.blocks)]


@pytest.mark.parametrize("case", [c for c in POLYHEDRAL if c.name[:2] != "ik"], ids=lambda c: c.name)
def test_the_printed_shift_interval_holds_the_exact_shift(case):
    """From update 10 on, every level's printed largest shift, ± its error, contains the exact one; and a level
    read infeasible has an interval that stays above the tolerance."""
    reports: list = []
    run_exact(case, 30, reports=reports)
    for i, r in enumerate(reports[9:], start=10):
        for lv in r.levels:
            exact = _exact_shift_max(case, lv.level)
            assert abs(lv.shift_limit - exact) <= lv.shift_limit_error + 1e-9, (i, lv.level, lv.shift_limit, exact)
            if lv.status == "infeasible":
                assert lv.shift_limit - lv.shift_limit_error > 1e-3, (i, lv.level)


@pytest.mark.parametrize("s", [1e-3, 1e3])
@pytest.mark.parametrize("name", ["7", "5", "units", "nested-caps"])
def test_the_default_is_invariant_to_a_common_scale_of_residuals_with_tolerance(name, s):
    """The issue's units case read both verdicts inverted under the paper's IALM at s = 1e-3; here every status
    from update 10 on equals the unscaled run's, and the answers agree to 1e-8."""
    case = {c.name: c for c in [*CASES, *classes()]}[name]
    base: list = []
    _, xs = run_exact(case, 30, reports=base)
    other: list = []
    _, ys = run_exact(scaled(case, s), 30, reports=other, feasibility_tol=s * 1e-3)
    assert float((xs[-1] - ys[-1]).norm()) <= 1e-8
    assert statuses_from(case, base) == statuses_from(case, other)


def test_the_default_reads_the_units_case_right_where_the_paper_method_does_not():
    """What the default fixes: the paper's IALM at 1e-3 units ends with both verdicts wrong (the issue's case 4);
    the default reads them right."""
    case = scaled({c.name: c for c in classes()}["units"], 1e-3)
    paper: list = []
    run_exact(case, 30, reports=paper, feasibility_tol=1e-6, method=IALM(), check_schedules=False)
    default: list = []
    run_exact(case, 30, reports=default, feasibility_tol=1e-6)
    assert [lv.status for lv in default[-1].levels] == ["feasible", "infeasible"]
    assert [lv.status for lv in paper[-1].levels] != ["feasible", "infeasible"]


def _adam_run(outer: int, seed: int = 0):
    """x in R^8 under Adam: x <= -0.6 (priority 0) over x >= 0 (priority 1), objective 0.4 ||x - 3||^2 / 8; the
    lower level misses by 0.6 on every row (shift 0.6 sqrt 8)."""
    torch.manual_seed(seed)
    x = (torch.randn(8) * 0.1).requires_grad_(True)
    alm = HierarchicalALM(torch.optim.Adam([x], lr=0.01), [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(8,)),
        ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(8,))])  # fmt: skip
    return (x, alm, *_adam_outer(x, alm, outer))


def _adam_outer(x, alm, outer: int):
    """``outer`` outer iterations of 200 Adam steps; the multipliers' norm and the report after each."""
    norms, reports = [], []
    for _ in range(outer):
        for _ in range(200):
            alm.zero_grad()
            alm.lagrangian(0.4 * (x - 3).square().mean(), {"cap": x + 0.6, "floor": x}).backward()
            alm.step()
        alm.update_multipliers({"cap": x.detach() + 0.6, "floor": x.detach()})
        norms.append(sum(alm.multipliers(n).norm() for n in ("cap", "floor")).item())
        reports.append(alm.report())
    return norms, reports


def test_under_adam_an_infeasible_level_s_multipliers_stop_growing_once_its_shift_is_known():
    x, alm, norms, reports = _adam_run(30)
    freezes = alm.method_state.ladder.freezes
    assert freezes and {k for k, _, _ in freezes} == {1}, freezes  # the floor's shift was frozen (and refined)
    at = freezes[-1][1]
    assert at <= 20
    tail = norms[at + 2 :]
    assert max(tail) <= 1.05 * tail[0] + 1e-6, norms  # no growth after the last freeze
    assert float((x.detach() + 0.6).clamp(min=0).max()) <= 1e-3  # the cap holds
    assert reports[-1].levels[1].shift_norm == pytest.approx(0.6 * math.sqrt(8), rel=0.1)
    assert [lv.status for lv in reports[-1].levels] == ["feasible", "infeasible"]


def test_given_penalties_are_refused_with_the_way_to_the_paper_method():
    x = torch.zeros(1, requires_grad=True)
    block = ConstraintBlock("a", cones.Nonpositive(), shape=(1,), penalty=10.0)
    with pytest.raises(ValueError, match=r"blocks \['a'\] give a penalty.*method=lexalm.IALM\(\)"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block])
    assert HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block], method=IALM()).penalty("a") == 10.0


def test_bad_settings_name_what_is_wrong():
    for kw, what in (
        ({"exact_penalty": -1.0}, "exact_penalty"),
        ({"window": 2}, "window"),
        ({"rtol": 0}, "rtol"),
        ({"inexact": "ladder"}, "inexact"),
    ):
        with pytest.raises((ValueError, TypeError), match=what):
            ShiftAware(**kw)


def test_a_mid_run_checkpoint_resumes_exactly_only_under_its_own_method():
    """Stop the Adam run at update 12 (mid-stage), load into a fresh ALM: the continued run equals the uninterrupted
    one, multipliers and the frozen levels included. An IALM's state dict is refused and changes nothing."""
    x, alm, _, _ = _adam_run(12)
    saved, xsaved = copy.deepcopy(alm.state_dict()), x.detach().clone()

    _adam_outer(x, alm, 6)
    y, other, _, _ = _adam_run(0, seed=1)
    with torch.no_grad():
        y.copy_(xsaved)
    paper = HierarchicalALM(torch.optim.Adam([y], lr=0.01), list(other.blocks), method=IALM())
    with pytest.raises(ValueError, match="its method is 'ShiftAware', this one's 'IALM'"):
        paper.load_state_dict(saved)
    assert paper.outer_iteration == 0
    other.load_state_dict(saved)
    _adam_outer(y, other, 6)
    assert torch.equal(x.detach(), y.detach())
    for n in ("cap", "floor"):
        assert torch.equal(alm.multipliers(n), other.multipliers(n))
    fields = lambda st: (st.ladder, st.freezes, st.exact, st.stages.stage)  # noqa: E731
    assert fields(other.method_state) == fields(alm.method_state)


def test_enlarged_projects_onto_the_set_within_its_radius_of_the_cone():
    """dist(P(z), K) <= rho, P(z) = z where dist(z, K) <= rho, and z - P(z) points along z - P_K(z), by hand."""
    cone = Enlarged(cones.Nonpositive(), torch.tensor([0.5, 0.5, 0.5]))
    z = torch.tensor([2.0, 0.3, -1.0])
    assert cone.project(z).tolist() == pytest.approx([0.5, 0.3, -1.0])
    soc = Enlarged(cones.SecondOrder(), torch.tensor([1.0]))
    z = torch.tensor([[0.0, 3.0, 0.0]])
    p = soc.project(z)
    distance = float((p - cones.SecondOrder().project(p)).norm())
    assert distance == pytest.approx(1.0)  # on the enlarged set's boundary, along the normal of the cone
    assert torch.equal(soc.project(p), p)  # a projection: idempotent


def test_an_update_without_gradients_is_said_in_the_default_s_own_words():
    """Before, the default's warning began "StagedALM:" and named StagedALM.step, which a user of
    HierarchicalALM(optimizer, blocks) never called."""
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.01), [ConstraintBlock("a", cones.Nonpositive(), shape=(1,))])
    with pytest.warns(RuntimeWarning, match=r"^ShiftAware \(lexalm's default method\): the parameters have no gr"):
        alm.update_multipliers({"a": x.detach()})


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_late_switch_to_exact_solves_restarts_the_stages_from_the_top_level():
    """Case 7, the first 8 inner solves reported non-stationary (a gradient left at 1: the inexact regime's
    penalties and multipliers), then exact: the switch is said, the stages start from the top level, and the run ends
    within 1e-6 of the answer. Before, the levels the inexact rules had frozen were kept: the answer stayed off by the
    margin's share (the red team's three-level case under float64 Adam: 0.036 off for good)."""
    from problems import newton_solve

    case = CASE["7"]
    x = torch.tensor(case.c, dtype=F64).requires_grad_(True)
    blocks = [ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
              for k, b in enumerate(case.blocks)]  # fmt: skip
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.0), blocks)
    inexact_at_7 = None
    for i in range(40):
        newton_solve(alm, case, x)
        if i < 8:
            x.grad = torch.ones_like(x)  # as an inexact solver leaves it
        said = pytest.warns(RuntimeWarning, match="started from the top level")
        with said if i == 8 else contextlib.nullcontext():
            alm.update_multipliers(residuals(case, x.detach()))
        if i == 7:
            inexact_at_7 = not alm.method_state.exact
    assert inexact_at_7 and alm.method_state.exact  # the inexact regime for 8 updates, then the switch
    assert [k for k, _, why in alm.method_state.freezes if why == "exact"] == [0, 1]
    assert float((x.detach() - torch.tensor(case.answer, dtype=F64)).norm()) <= 1e-6


def test_repr_shows_the_method_with_its_penalties_in_force():
    """Before, it showed the paper method's default schedules (Polynomial, Harmonic), which the default never uses."""
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.01), [
        ConstraintBlock("a", cones.Nonpositive(), priority=0, shape=(1,)),
        ConstraintBlock("b", cones.Nonnegative(), priority=1, shape=(1,))])  # fmt: skip
    text = repr(alm)
    assert "method=ShiftAware(" in text and "Polynomial" not in text and "Harmonic" not in text
    assert f"a(level=0, Nonpositive(), penalty={alm.penalty('a'):g})" in text
    assert alm.penalty("a") == 30.0 and alm.penalty("b") == 3.0  # the ladder 30, 3 times u = 1 at the default tol
