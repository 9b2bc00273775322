"""Batch: independent problems in one loop, each with its own stages, shifts and statuses.

The truth is the problems run one by one (and, for the IK stacks, their exact answers from cvxpy): a batch must do
what separate runs do, whatever the other problems in it do.
"""

from __future__ import annotations

import copy
import warnings

import pytest
import torch
from problems import Block, Case, errors, ik_case, newton_solve, reached, run_staged

from lexalm import IALM, Batch, BatchReport, ConstraintBlock, HierarchicalALM, StagedALM, cones, schedules

F64 = torch.float64


def staged_for(case, x):
    blocks = [ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=F64)
              for k, b in enumerate(case.blocks)]  # fmt: skip
    return StagedALM(torch.optim.SGD([x], lr=0.0), blocks)


def batched_residuals(cases, X):
    """Every block's residual for the whole batch in one expression per block: ``A_g x_g - b_g`` by einsum."""
    out = {}
    for k in range(len(cases[0].blocks)):
        A = torch.stack([torch.tensor(c.blocks[k].fn.A, dtype=X.dtype) for c in cases])
        b = torch.stack([torch.tensor(c.blocks[k].fn.b, dtype=X.dtype) for c in cases])
        out[f"b{k}"] = torch.einsum("gij,gj->gi", A, X) - b
    return out


@pytest.mark.convergence
def test_an_ik_batch_of_20_runs_each_problem_as_its_single_run():
    """The 20 IK stacks of ``tests/problems.py`` (limits | 6-D task | posture) in one batch, exact inner solves:
    each problem ends its stages when its single run does, on the same iterates; the 19 well-conditioned ones reach
    their exact answers (cvxpy) within 1e-6 while the near-degenerate seed 11 stays "not settled" on its posture
    level, and the batch report names it."""
    cases = [ik_case(s) for s in range(20)]
    xs = [torch.tensor(c.c, dtype=F64, requires_grad=True) for c in cases]
    batch = Batch([staged_for(c, x) for c, x in zip(cases, xs, strict=True)])
    trajectories: list[list[torch.Tensor]] = [[] for _ in cases]
    for _ in range(30):
        for alm, case, x in zip(batch, cases, xs, strict=True):
            newton_solve(alm, case, x)
        batch.update_multipliers(batched_residuals(cases, torch.stack(xs).detach()))
        for g, x in enumerate(xs):
            trajectories[g].append(x.detach().clone())
    for g, case in enumerate(cases):
        alone, alone_xs = run_staged(case, 30)
        assert batch[g].stage_ends == alone.stage_ends, case.name
        assert max(float((a - b).abs().max()) for a, b in zip(trajectories[g], alone_xs, strict=True)) < 1e-9
        first = reached(errors(case, trajectories[g]), 1e-6)
        if g == 11:
            assert first is None and batch[g].stage == 2
        else:  # (13-21 outer iterations alone: the README's IK figures)
            assert first is not None and first <= 25 and batch[g].stage == 3, case.name
    report = batch.report()
    assert isinstance(report, BatchReport) and len(report) == 20
    assert report.problems(2, "not settled") == [11]
    assert report.problems(2, "infeasible") == [g for g in range(20) if g != 11]
    lines = str(report).splitlines()  # a title, a header, a rule, then one line per problem
    assert lines[0] == "Batch of 20 StagedALM problems at outer iteration 30" and len(lines) == 3 + 20
    assert [line.split()[0] for line in lines[3:]] == [str(g) for g in range(20)] and "not settled" in lines[3 + 11]


@pytest.mark.convergence
def test_as_one_problem_of_stacked_rows_a_hard_problem_holds_back_every_other():
    """What a user had before a Batch: four IK stacks (seed 11 among them) as one problem of stacked rows and
    concatenated parameters share one stage index and one status per level. The last stage (the objective's) had
    not begun after 30 outer iterations, where in a batch the other three begin theirs by outer iteration 16, and
    the posture level reads "not settled" for all four: the report cannot say that three of them are infeasible
    there and which one is not settled. (The three easy problems' iterates are at their answers all the same: their
    posture level fixes them.)"""
    cases = [ik_case(s) for s in (3, 11, 5, 8)]

    def stacked_fn(k):
        return lambda v: torch.cat([c.blocks[k].fn(v[7 * g : 7 * g + 7]) for g, c in enumerate(cases)])

    stacked = Case("ik-stacked", [v for c in cases for v in c.c],
                   [Block(b.level, b.cone, stacked_fn(k), (4 * b.shape[0],)) for k, b in enumerate(cases[0].blocks)],
                   [v for c in cases for v in c.answer], [])  # fmt: skip
    alm, _ = run_staged(stacked, 30)
    assert alm.stage == 2 and alm.report().levels[2].status == "not settled"


def adam_problems(targets):
    """Case 7's levels (x0 + x1 >= 2 over (x0 + x1 <= 0, x2 <= -1)) with the objective's target per problem."""
    xs = [torch.zeros(3, requires_grad=True) for _ in targets]
    alms = [HierarchicalALM(torch.optim.Adam([x], lr=1e-2), [
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,)),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,))], method=IALM()) for x in xs]  # fmt: skip
    return xs, alms


def case7_residuals(X):
    return {"high": (X[:, 0] + X[:, 1] - 2).unsqueeze(1), "low": torch.stack([X[:, 0] + X[:, 1], X[:, 2] + 1], 1)}


def test_adam_batch_is_bit_for_bit_the_separate_loops():
    """One backward of the summed Lagrangians and one step: each problem's Adam sees exactly its own gradient."""
    targets = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [-2.0, 5.0, -3.0]])
    xs, alms = adam_problems(targets)
    batch = Batch(alms)
    for _ in range(15):
        for _ in range(50):
            batch.zero_grad()
            X = torch.stack(xs)
            batch.lagrangian(0.5 * (X - targets).square().sum(1), case7_residuals(X)).backward()
            batch.step()
        batch.update_multipliers(case7_residuals(torch.stack(xs).detach()))
    for g in range(3):
        (x,), (alm,) = adam_problems(targets[g : g + 1])
        for _ in range(15):
            for _ in range(50):
                alm.zero_grad()
                alone = {k: v[0] for k, v in case7_residuals(x[None]).items()}
                alm.lagrangian(0.5 * (x - targets[g]).square().sum(), alone).backward()
                alm.step()
            alm.update_multipliers({k: v[0] for k, v in case7_residuals(x.detach()[None]).items()})
        assert torch.equal(x.detach(), xs[g].detach())
        assert torch.equal(alm.multipliers("low"), batch[g].multipliers("low"))
        assert alm.report().levels[1].status == batch.report()[g].levels[1].status


def small_batch():
    xs, alms = adam_problems([0, 1, 2])
    batch = Batch(alms)
    batch.update_multipliers(case7_residuals(torch.stack(xs).detach() + 1))
    return xs, batch


def tables(batch, names=("high", "low")):
    """Each problem's counter and multipliers (as lists: compared with ==)."""
    return [(a.outer_iteration, *(a.multipliers(n).tolist() for n in names)) for a in batch]


def test_a_batch_refuses_bad_residuals_naming_the_block_or_problem():
    xs, batch = small_batch()
    before = tables(batch)
    X = torch.stack(xs).detach()
    with pytest.raises(ValueError, match=r"block 'low'.*leading dim.*want 3.*\(2, 2\)"):
        batch.update_multipliers({"high": case7_residuals(X)["high"], "low": case7_residuals(X)["low"][:2]})
    bad = case7_residuals(X)
    bad["low"] = bad["low"].clone()
    bad["low"][2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"^problem 2: .*'low'"):
        batch.update_multipliers(bad)
    with pytest.raises(ValueError, match=r"objectives: need one loss per problem \(3\), got 2"):
        batch.lagrangian([torch.tensor(0.0)] * 2, case7_residuals(X))
    with pytest.raises(KeyError, match=r"the batch's outer update: block\(s\) \['low'\] never given"):
        batch.update_multipliers({"high": case7_residuals(X)["high"]})
    with pytest.raises(KeyError, match=r"batch's residuals: unknown block\(s\) \['lo'\], missing block\(s\) \['low'\]"):
        batch.lagrangian(torch.zeros(3), {"high": case7_residuals(X)["high"], "lo": case7_residuals(X)["low"]})
    pair = (torch.zeros(1, 2), torch.tensor([0]))  # one problem's rows by index, not a list of one per problem
    with pytest.raises(ValueError, match=r"block 'low': .*a list of 3 residuals, got a tuple \(one problem's"):
        batch.update_multipliers({"high": case7_residuals(X)["high"], "low": pair})
    with pytest.raises(ValueError, match=r"block 'low': .*got a str$"):
        batch.update_multipliers({"high": case7_residuals(X)["high"], "low": "abc"})
    assert tables(batch) == before


def undeclared(overflow=False):
    """An ALM whose block shapes come from its first residuals (the row factors settle then); with ``overflow`` the
    top level's penalty overflows float32 at the first update."""
    x = torch.zeros(3, requires_grad=True)
    return HierarchicalALM(torch.optim.SGD([x], lr=0.01), [
        ConstraintBlock("a", cones.Nonpositive(), priority=0,
                        penalty=schedules.Geometric(1e38, 10.0) if overflow else None),
        ConstraintBlock("b", cones.Nonpositive(), priority=1)], check_schedules=False, method=IALM())  # fmt: skip


def test_a_commit_refused_by_one_problem_writes_no_problem():
    """Problem 2's penalty overflows at the update: every problem is checked before any is written, so problems 0 and
    1 keep their counters, empty tables and unsettled row factors (before: they were committed, and taking them
    back failed on their shapes, hiding the error)."""
    batch = Batch([undeclared(), undeclared(), undeclared(overflow=True)])
    with pytest.raises(ValueError, match=r"^problem 2: .*'a'.*penalty"):
        batch.update_multipliers({"a": torch.ones(3, 1), "b": torch.ones(3, 4)})
    assert [a.outer_iteration for a in batch] == [0, 0, 0]
    for alm in batch:
        assert alm.penalty("b") == 5.0  # the default, no row factor yet (a shape is unknown: not settled)
        with pytest.raises(RuntimeError, match="shape is not known yet"):
            alm.multipliers("b")
    batch = Batch([undeclared(), undeclared()])  # and the same update goes through without the overflow
    batch.update_multipliers({"a": torch.ones(2, 1), "b": torch.ones(2, 4)})
    assert [a.outer_iteration for a in batch] == [1, 1] and batch[1].multipliers("b").shape == (4,)


def test_warnings_made_errors_come_after_every_problem_is_written():
    """StagedALM warns at an update without gradients; under an "error" filter the warning (naming its problem) is
    raised only once every problem's update is written, and that state is the one a run without the filter has
    (before: the first problem was left half-updated, its counter advanced, the others not)."""

    def staged_batch():
        xs = [torch.zeros(3, requires_grad=True) for _ in range(2)]
        return xs, Batch([StagedALM(torch.optim.SGD([x], lr=0.1), [
            ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,)),
            ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,))]) for x in xs])  # fmt: skip

    xs, batch = staged_batch()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(
            RuntimeWarning, match=r"^StagedALM: the parameters have no gradients.*\(problems 0, 1 of the batch\)$"
        ):
            batch.update_multipliers(case7_residuals(torch.stack(xs).detach() + 1))
    twins, quiet = staged_batch()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        quiet.update_multipliers(case7_residuals(torch.stack(twins).detach() + 1))
    for a, b in zip(batch, quiet, strict=True):
        assert a.outer_iteration == b.outer_iteration == 1
        assert a.method_state.progress.warned == b.method_state.progress.warned == {"gradients"}
        assert torch.equal(a.multipliers("high"), b.multipliers("high"))
    # one StagedALM alone: the same (its update is written whole before the warning is raised)
    x = torch.zeros(3, requires_grad=True)
    alone = StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("high", cones.Nonnegative(), shape=(1,))])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(RuntimeWarning, match="no gradients"):
            alone.update_multipliers({"high": torch.ones(1)})
    assert alone.outer_iteration == 1 and alone.method_state.progress.warned == {"gradients"}


def test_a_batch_refuses_problems_that_share_state_or_differ_in_levels():
    x = torch.zeros(3, requires_grad=True)
    opt = torch.optim.SGD([x], lr=0.1)
    block = ConstraintBlock("c", cones.Nonpositive(), shape=(1,))
    with pytest.raises(ValueError, match="at least one"):
        Batch([])
    with pytest.raises(TypeError, match="problem 1: expected a HierarchicalALM"):
        Batch([HierarchicalALM(opt, [block], method=IALM()), opt])
    alm = HierarchicalALM(opt, [block], method=IALM())
    with pytest.raises(ValueError, match=r"problems \[0, 1\] share one ALM"):
        Batch([alm, alm])
    with pytest.raises(ValueError, match=r"problems \[0, 1\] share one base optimizer"):
        Batch([alm, HierarchicalALM(opt, [block], method=IALM())])
    with pytest.raises(ValueError, match="problems 0 and 1 share parameters"):
        Batch([alm, HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block], method=IALM())])
    other = HierarchicalALM(
        torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1),
        [ConstraintBlock("c", cones.Nonpositive(), shape=(1,)), ConstraintBlock("d", cones.Zero(), priority=1)],
        method=IALM(),
    )
    with pytest.raises(ValueError, match=r"problem 1 has levels \[\['c'\], \['d'\]\]"):
        Batch([alm, other])


def test_a_slice_is_a_batch_of_the_same_alms():
    alms = [HierarchicalALM(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1),
                            [ConstraintBlock("c", cones.Nonpositive(), shape=(1,))],
                                method=IALM()) for _ in range(4)]  # fmt: skip
    batch = Batch(alms)
    part = batch[1:4:2]
    assert isinstance(part, Batch) and list(part) == [alms[1], alms[3]] and part[1] is alms[3]
    assert batch[-1] is alms[3]
    with pytest.raises(ValueError, match="at least one"):
        batch[2:2]


def test_a_batch_state_dict_round_trips_or_is_refused_whole():
    _, batch = small_batch()
    saved = copy.deepcopy(batch.state_dict())
    _, fresh = adam_problems([0, 1, 2])
    again = Batch(fresh)
    again.load_state_dict(saved)
    assert tables(again) == tables(batch)
    before = tables(again)
    with pytest.raises(ValueError, match="the state dict is of a Batch of 2 problems; this one has 3"):
        again.load_state_dict({"problems": saved["problems"][:2]})
    with pytest.raises(ValueError, match=r"not a Batch state dict .*got a mapping without 'problems'"):
        again.load_state_dict(saved["problems"][0])
    wrong = copy.deepcopy(saved)
    wrong["problems"][1]["multipliers"]["low"] = torch.ones(5)
    with pytest.raises(ValueError, match=r"^problem 1: "):
        again.load_state_dict(wrong)
    assert tables(again) == before
    twin = copy.deepcopy(batch)
    assert tables(twin) == tables(batch) and twin[0] is not batch[0]


def test_lbfgs_closures_get_their_problem():
    """``step(closure)`` calls ``closure(g)`` for each problem's LBFGS: the batch ends where single runs end."""
    targets = torch.tensor([[1.0, 2.0, 3.0], [-2.0, 5.0, -3.0]], dtype=F64)

    def problems(n):
        xs = [torch.zeros(3, dtype=F64, requires_grad=True) for _ in range(n)]
        return xs, [HierarchicalALM(torch.optim.LBFGS([x], max_iter=100, line_search_fn="strong_wolfe"), [
            ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=F64),
            ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=F64)],
                method=IALM()) for x in xs]  # fmt: skip

    xs, alms = problems(2)
    batch = Batch(alms)

    def closure(g):
        batch[g].zero_grad()
        alone = {k: v[0] for k, v in case7_residuals(xs[g][None]).items()}
        loss = batch[g].lagrangian(0.5 * (xs[g] - targets[g]).square().sum(), alone)
        loss.backward()
        return loss

    for _ in range(10):
        losses = batch.step(closure)
        batch.update_multipliers(case7_residuals(torch.stack(xs).detach()))
    assert len(losses) == 2 and all(isinstance(v, torch.Tensor) for v in losses)
    for g in range(2):
        (x,), (alm,) = problems(1)

        def alone_closure(x=x, alm=alm, g=g):
            alm.zero_grad()
            alone = {k: v[0] for k, v in case7_residuals(x[None]).items()}
            loss = alm.lagrangian(0.5 * (x - targets[g]).square().sum(), alone)
            loss.backward()
            return loss

        for _ in range(10):
            alm.step(alone_closure)
            alm.update_multipliers({k: v[0] for k, v in case7_residuals(x.detach()[None]).items()})
        assert torch.equal(x.detach(), xs[g].detach())


def test_a_refused_load_leaves_a_fresh_batch_fresh():
    """Problem 1 of the state dict is refused: problem 0, whose shapes were not known, must not keep the shapes and
    row factors of its own (accepted) entry (before: it did, and then refused its own residuals)."""
    trained = Batch([undeclared(), undeclared()])
    trained.update_multipliers({"a": torch.ones(2, 6), "b": torch.ones(2, 4)})
    saved = copy.deepcopy(trained.state_dict())
    saved["problems"][1]["multipliers"]["b"] = torch.ones(4)  # the wrong sign (λ <= 0 here): refused
    fresh = Batch([undeclared(), undeclared()])
    with pytest.raises(ValueError, match=r"^problem 1: "):
        fresh.load_state_dict(saved)
    assert [a.outer_iteration for a in fresh] == [0, 0]
    assert all(a.state_dict()["blocks"]["b"]["shape"] is None for a in fresh)  # no shape taken from it
    fresh.update_multipliers({"a": torch.ones(2, 2), "b": torch.ones(2, 3)})  # its own shapes still go
    assert fresh[0].multipliers("a").shape == (2,)


def test_a_chunked_batch_update_is_each_problem_s_atomic_chunked_update():
    """Rows by index in two chunks (a list of per-problem (values, index) pairs, some blocks per chunk): the same
    multipliers as each problem's own chunked update; a chunk that fails for one problem closes the update, and
    nothing is written for any problem (the chunk was staged for the problems before it)."""

    def alm_of(x):
        return HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
            ConstraintBlock("rows", cones.Nonpositive(), priority=0, shape=(4,), reduction="sum", penalty=2.0),
            ConstraintBlock("eq", cones.Zero(), priority=1, shape=(1,), reduction="sum", penalty=1.0)],
            check_schedules=False, method=IALM())  # fmt: skip

    values = torch.tensor([[1.0, -2.0, 3.0, 0.5], [0.0, 4.0, -1.0, 2.0]])
    first, second = torch.tensor([0, 2]), torch.tensor([3, 1])
    batch = Batch([alm_of(torch.zeros(1, requires_grad=True)) for _ in range(2)])
    with batch.outer_update() as u:
        u.add({"rows": [(v[first], first) for v in values]})
        u.add({"rows": [(v[second], second) for v in values], "eq": torch.tensor([[0.5], [-0.5]])})
    for g in range(2):
        alone = alm_of(torch.zeros(1, requires_grad=True))
        with alone.outer_update() as v:
            v.add({"rows": (values[g][first], first)})
            v.add({"rows": (values[g][second], second), "eq": torch.tensor([0.5, -0.5])[g : g + 1]})
        assert torch.equal(alone.multipliers("rows"), batch[g].multipliers("rows"))
        # by hand: from λ = 0, λ⁺ = −γ max(c, 0) on x <= 0 rows
        assert torch.equal(alone.multipliers("rows"), -2.0 * values[g].clamp(min=0))
    before = tables(batch, ("rows", "eq"))
    u = batch.outer_update()
    u.add({"rows": [(v[first], first) for v in values]})
    bad = [(values[0][second], second), (torch.tensor([float("nan"), 1.0]), second)]
    with pytest.raises(ValueError, match=r"^problem 1: "):
        u.add({"rows": bad, "eq": torch.zeros(2, 1)})
    with pytest.raises(RuntimeError, match="batch outer update is closed"):
        u.add({"rows": [(v[second], second) for v in values], "eq": torch.zeros(2, 1)})
    with pytest.raises(RuntimeError, match="closed"):
        u.commit()
    assert tables(batch, ("rows", "eq")) == before
    with pytest.raises(RuntimeError, match="closed by a chunk that a problem refused"), batch.outer_update() as u:  # noqa: SIM117 (the inner error is caught in the block)
        with pytest.raises(ValueError, match=r"^problem 1: "):  # caught inside the block, as a user might
            u.add({"rows": bad, "eq": torch.zeros(2, 1)})
    with batch.outer_update() as u:  # a chunk refused before any problem staged it changes nothing, as for one ALM
        with pytest.raises(KeyError, match="unknown block"):
            u.add({"row": [(v[first], first) for v in values]})
        u.add({"rows": list(values), "eq": torch.zeros(2, 1)})
    assert [a.outer_iteration for a in batch] == [2, 2]


def test_update_warnings_obey_python_s_warning_filters():
    """An update gives its warnings with warnings.warn at the user's line: a warning the default filter showed once
    stays shown once across updates (before: every update reset the record, and it came back each outer
    iteration), a filter by module hides StagedALM's, and a filter by the start of the message hides a batch's."""
    x = torch.zeros(3, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1), [ConstraintBlock("c", cones.Nonpositive(), shape=(1,))], method=IALM()
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        for _ in range(5):
            for _ in range(3):
                warnings.warn("the user's own warning", UserWarning, stacklevel=1)
            alm.update_multipliers({"c": torch.ones(1)})
    assert sum("the user's own warning" in str(w.message) for w in caught) == 1
    staged = StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("c", cones.Nonpositive(), shape=(1,))])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", category=RuntimeWarning, module=__name__)
        staged.update_multipliers({"c": torch.ones(1)})  # no gradients: StagedALM warns, from this module's line
    assert not caught
    xs = [torch.zeros(3, requires_grad=True) for _ in range(3)]
    batch = Batch([StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("c", cones.Nonpositive(), shape=(1,))])
                   for x in xs])  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batch.update_multipliers({"c": torch.ones(3, 1)})
    assert len(caught) == 1 and str(caught[0].message).endswith("(problems 0-2 of the batch)")
    assert caught[0].filename == __file__
    twin = Batch([StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("c", cones.Nonpositive(), shape=(1,))])
                  for x in xs])  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.filterwarnings("ignore", message="StagedALM: the parameters have no gradients")
        twin.update_multipliers({"c": torch.ones(3, 1)})
    assert not caught


def test_a_batch_load_runs_pre_hooks_before_any_check_or_write():
    """A pre-hook that translates an old state dict is applied before the checks (before: the checks ran on a
    hook-less copy and refused it); one that raises on problem 1 leaves problem 0 as it was."""
    _, batch = small_batch()
    saved = copy.deepcopy(batch.state_dict())
    for state in saved["problems"]:
        state["blocks"]["old_high"] = state["blocks"].pop("high")

    def translate(alm, state):
        state = copy.deepcopy(state)
        state["blocks"]["high"] = state["blocks"].pop("old_high")
        return state

    _, fresh = adam_problems([0, 1, 2])
    again = Batch(fresh)
    for alm in again:
        alm.register_load_state_dict_pre_hook(translate)
    again.load_state_dict(saved)
    assert tables(again) == tables(batch)
    _, fresh = adam_problems([0, 1, 2])
    refusing = Batch(fresh)

    def refuse(alm, state):
        raise ValueError("not this one")

    refusing[1].register_load_state_dict_pre_hook(refuse)
    with pytest.raises(ValueError, match=r"^problem 1: not this one"):
        refusing.load_state_dict(batch.state_dict())
    assert [a.outer_iteration for a in refusing] == [0, 0, 0]


def test_a_residual_of_another_shape_given_during_an_update_writes_nothing():
    """A first lagrangian inside an open outer update sets a block's shape (4 rows) other than the update's (3):
    the commit is refused before any write (before: the first block's multipliers were written, the counter not)."""
    x = torch.zeros(4, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("q", cones.Zero(), priority=0, shape=(2,)),
        ConstraintBlock("r", cones.Nonpositive(), priority=1)], check_schedules=False, method=IALM())  # fmt: skip
    with (
        pytest.raises(
            ValueError, match=r"block 'r': this outer update's residual has shape \(3,\), the block's is \(4,\)"
        ),
        alm.outer_update() as u,
    ):
        u.add({"q": torch.ones(2)})
        u.add({"r": torch.ones(3)})
        alm.lagrangian(x.sum(), {"q": x[:2], "r": x - 1})
    assert alm.outer_iteration == 0 and alm.multipliers("q").tolist() == [0.0, 0.0]


def test_batch_report_refuses_an_unknown_status_or_level():
    """BatchReport.problems with a typo'd status or a level the problems lack is an error (before: [] for a typo);
    a batch of HierarchicalALM and StagedALM problems is titled by neither alone; the levels check ignores the order
    of names within a level."""
    xs = [torch.zeros(3, requires_grad=True) for _ in range(2)]
    two = [ConstraintBlock("a", cones.Nonpositive(), shape=(1,)), ConstraintBlock("b", cones.Zero(), shape=(1,))]
    batch = Batch([HierarchicalALM(torch.optim.SGD([xs[0]], lr=0.1), two, method=IALM()),
                   StagedALM(torch.optim.SGD([xs[1]], lr=0.1), two[::-1])])  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (StagedALM: no gradients)
        batch.update_multipliers({"a": torch.ones(2, 1), "b": torch.zeros(2, 1)})
    report = batch.report()
    assert report.problems(0, "not settled") == [0, 1]
    with pytest.raises(ValueError, match="status must be one of"):
        report.problems(0, "Infeasible")
    with pytest.raises(ValueError, match=r"level must be an int in \[0, 1\), got 1"):
        report.problems(1, "feasible")
    assert str(report).startswith("Batch of 2 ALM problems") and repr(batch).startswith("Batch(2 × ALM,")
