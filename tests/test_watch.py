"""The inner loop's stability watch (lexalm.watch): a step too long for the penalties is warned of, naming the step
size, while the iterate is still finite and near its start; a stable step, noisy or not, never is. The boundary is the
closed form for a fixed step on a quadratic of curvature gamma: eta < 2 / gamma, with heavy-ball momentum beta
eta < 2 (1 + beta) / gamma."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, UnstableStepWarning, cones, schedules
from lexalm.watch import BLOCK, RISE, risen


def _equality(lr: float, momentum: float = 0.0, gamma: float = 10.0, steps: int = 400, loops: int = 1):
    """x = 0 as one row of the paper's method at a constant penalty gamma, objective 0: the Lagrangian is
    gamma / 2 x^2 (the multiplier starts at 0), its curvature gamma. Returns |x| at each warning and the warnings."""
    x = torch.ones(1, requires_grad=True)
    block = ConstraintBlock("eq", cones.Zero(), shape=(1,), penalty=schedules.Constant(gamma))
    alm = HierarchicalALM(torch.optim.SGD([x], lr=lr, momentum=momentum), [block], method=IALM())
    at, said = [], []
    for _ in range(loops):
        for _ in range(steps):
            alm.zero_grad()
            alm.lagrangian(x.sum() * 0, {"eq": x}).backward()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                alm.step()
            for w in caught:
                assert issubclass(w.category, UnstableStepWarning), w.message
                at.append(float(x.detach().abs()))
                said.append(str(w.message))
        if math.isfinite(float(x.detach())):
            alm.update_multipliers({"eq": x.detach()})
    return at, said


@pytest.mark.parametrize("lr, momentum", [(0.19, 0.0), (0.37, 0.9)])
def test_a_step_inside_the_stability_bound_never_warns(lr, momentum):
    """Below 2 / gamma = 0.2 (plain) and 2 (1 + 0.9) / gamma = 0.38 (heavy ball): the iterate converges, no warning."""
    at, _ = _equality(lr, momentum)
    assert at == []


@pytest.mark.parametrize("lr, momentum, near", [(0.21, 0.0, 10), (0.40, 0.9, 1e3)])
def test_a_step_beyond_the_stability_bound_is_warned_of_naming_it_while_the_iterate_is_near(lr, momentum, near):
    """Just beyond the bound |x| grows by 1.1 (plain) or 1.5 (heavy ball) a step, reaching 1e8 by step 200 (plain)
    or overflowing (heavy ball) without a word otherwise: warned once, naming the lr and the penalty, with |x| near
    its start. A Lagrangian 10x its first steps' is |x| about 3x theirs: 6.7 at step 20 from |x| = 1 (plain); the
    heavy ball's first 4 steps already take |x| to about 9 (their scale), and it is at 346 at step 12."""
    at, said = _equality(lr, momentum)
    assert len(at) == 1 and at[0] <= near
    assert f"lr={lr:g}" in said[0] and "'eq' 10" in said[0] and "smaller learning rate" in said[0]
    assert "step" in said[0] and "outer iteration i=0" in said[0]


def test_the_warning_comes_once_an_inner_loop():
    """Two inner loops at an unstable step: one warning each (the update begins a new loop, whose first steps set
    the scale again)."""
    at, said = _equality(0.21, steps=120, loops=2)
    assert len(at) == 2 and "i=0" in said[0] and "i=1" in said[1]


def test_a_lagrangian_that_falls_below_zero_never_warns():
    """Maximizing x under x <= 1000 from x = 0 at lr 0.01: the Lagrangian -x goes from about -0.02 in the first steps
    to -6 at step 600, 300x their scale, but down: a descent, not a rise (a rule on |L| warns here)."""
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.01), [ConstraintBlock("cap", cones.Nonpositive(), shape=(1,))])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnstableStepWarning)
        for _ in range(600):
            alm.zero_grad()
            alm.lagrangian(-x.sum(), {"cap": x - 1000}).backward()
            alm.step()
    assert float(x.detach()) == pytest.approx(6, abs=1e-3)


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_noisy_minibatch_training_at_a_stable_step_never_warns(optimizer):
    """A linear model on 400 samples, four of them outliers (targets 30 off), batches of 4 (shuffled), a per-sample
    cap by index over a mean floor that conflicts with it, the defaults, Adam and SGD with momentum: a batch with an
    outlier lifts one step's Lagrangian more than 10x above its loop's first steps (a rule on a block's largest
    warns here), never four in a row."""
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(400, 3, generator=g), torch.randn(400, generator=g)
    b[torch.randperm(400, generator=g)[:4]] += 30.0
    w = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([w], lr=0.01) if optimizer == "adam" else torch.optim.SGD([w], lr=2e-3, momentum=0.9)
    alm = HierarchicalALM(opt, [ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(400,)),
                                ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(1,))])  # fmt: skip
    highest = 0.0  # the largest Lagrangian of a block of 4 steps over its loop's first 4
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnstableStepWarning)
        for _ in range(10):
            seen = []
            for idx in torch.randperm(400, generator=g).split(4):
                pred = a[idx] @ w
                residuals = {"cap": (pred - 1, idx), "floor": (pred.mean() - 2).reshape(1)}
                alm.zero_grad()
                lag = alm.lagrangian((pred - b[idx]).square().mean(), residuals)
                lag.backward()
                alm.step()
                seen.append(float(lag.detach()))
            scale = max(abs(v) for v in seen[:BLOCK])
            highest = max(highest, max(seen[BLOCK:]) / scale)
            with torch.no_grad():
                pred = a @ w
                alm.update_multipliers({"cap": pred - 1, "floor": (pred.mean() - 2).reshape(1)})
    assert highest >= RISE  # one step's rise: a block's largest would have warned
    assert torch.isfinite(w).all()


def test_the_rule_by_hand():
    """risen: every value of the block at least RISE times the scale, or any non-finite value; never while the scale
    is 0; one outlier step never; a fall never."""
    assert BLOCK == 4 and RISE == 10
    assert risen(1.0, [10.0, 50.0, 100.0, 10.0]) and not risen(1.0, [10.0, 50.0, 100.0, 9.9])
    assert not risen(1.0, [1.0, 1.0, 1e6, 1.0])  # one batch with an outlier
    assert risen(1.0, [1.0, math.nan, 1.0, 1.0]) and risen(0.0, [0.0, math.inf, 0.0, 0.0])
    assert not risen(0.0, [1.0, 2.0, 3.0, 4.0]) and not risen(1.0, [-500.0, -1e4, -1e6, -1e8])


def test_not_watched_without_gradients():
    """A Lagrangian computed under no_grad (an evaluation) is not the step's: a huge one never warns."""
    x = torch.ones(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=1e-3), [ConstraintBlock("eq", cones.Zero(), shape=(1,))])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnstableStepWarning)
        for t in range(40):
            alm.zero_grad()
            alm.lagrangian(x.sum() * 0, {"eq": x}).backward()
            with torch.no_grad():
                alm.lagrangian(x.sum() * 0, {"eq": x * 10.0**t})
            alm.step()


@pytest.mark.parametrize("scheduled", [False, True])
def test_the_warning_points_at_the_users_step_and_names_a_tensor_lr(scheduled):
    """With an LR scheduler attached (it wraps the optimizer's step in torch.optim) the warning still points at the
    user's ``alm.step()`` (it pointed at torch/optim/lr_scheduler.py), and a tensor lr is named (it was left out)."""
    x = torch.ones(1, requires_grad=True)
    block = ConstraintBlock("eq", cones.Zero(), shape=(1,), penalty=schedules.Constant(10.0))
    alm = HierarchicalALM(torch.optim.SGD([x], lr=torch.tensor(0.25)), [block], method=IALM())
    if scheduled:
        torch.optim.lr_scheduler.LambdaLR(alm, lambda t: 1.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UnstableStepWarning)
        for _ in range(60):
            alm.zero_grad()
            alm.lagrangian(x.sum() * 0, {"eq": x}).backward()
            alm.step()
    said = [w for w in caught if issubclass(w.category, UnstableStepWarning)]
    assert len(said) == 1 and said[0].filename == __file__
    assert "lr=0.25" in str(said[0].message)


def test_a_lagrangian_computed_for_a_log_is_not_the_steps():
    """A second Lagrangian with gradients on, never differentiated (a log of other residuals, 10^t larger each
    step), between the step's backward and the step: not watched, as the watch sees a Lagrangian when its backward
    runs (before, it watched the last one computed and warned at step 8). Gradient accumulation (two backward passes
    of half the Lagrangian a step: lr 0.25 at penalty 10, beyond the bound) is still watched and warned of."""
    for lr, accumulate in ((0.19, False), (0.25, True)):
        x = torch.ones(1, requires_grad=True)
        block = ConstraintBlock("eq", cones.Zero(), shape=(1,), penalty=schedules.Constant(10.0))
        alm = HierarchicalALM(torch.optim.SGD([x], lr=lr), [block], method=IALM())
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UnstableStepWarning)
            for t in range(60):
                alm.zero_grad()
                for _ in range(2 if accumulate else 1):
                    (0.5 * alm.lagrangian(x.sum() * 0, {"eq": x})).backward()
                alm.lagrangian(x.sum() * 0, {"eq": torch.full((1,), 10.0 ** min(t, 18))})  # the log's
                alm.step()
        said = [w for w in caught if issubclass(w.category, UnstableStepWarning)]
        assert len(said) == (1 if accumulate else 0), (lr, [str(w.message) for w in said])
