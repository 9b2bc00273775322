"""torch's conventions in full: hooks once per step, inference mode, the base optimizer's class in checkpoints."""

from __future__ import annotations

import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_post_hook, register_optimizer_step_pre_hook

from lexalm import IALM, ConstraintBlock, HierarchicalALM, StagedALM, cones


def _loop(alm_or_opt, x, steps=20, lagrangian=True):
    for _ in range(steps):
        alm_or_opt.zero_grad()
        loss = (x - 3).square().sum()
        if lagrangian:
            loss = alm_or_opt.lagrangian(loss, {"a": x.sum().reshape(1)})
        loss.backward()
        alm_or_opt.step()


@pytest.mark.parametrize("cls", [HierarchicalALM, StagedALM])
def test_global_step_hooks_run_once_per_step_as_for_the_bare_optimizer(cls):
    """A global EMA of the weights (decay 0.9) and a step counter: wrapped, the same as bare (before: the wrapper's
    step ran the global hooks once more, the EMA ended at 2.068 against 1.681 and the counter at 40 for 20 steps;
    a StagedALM ran them three times and its own instance hooks twice)."""
    ema: dict[str, torch.Tensor] = {}
    counts = {"pre": 0, "post": 0}

    def pre(opt, args, kwargs):
        counts["pre"] += 1

    def post(opt, args, kwargs):
        counts["post"] += 1
        p = opt.param_groups[0]["params"][0].detach()
        ema["w"] = p.clone() if "w" not in ema else 0.9 * ema["w"] + 0.1 * p

    handles = [register_optimizer_step_pre_hook(pre), register_optimizer_step_post_hook(post)]
    try:
        results = []
        for wrapped in (False, True):
            ema.clear()
            counts.update(pre=0, post=0)
            x = torch.zeros(2, requires_grad=True)
            opt = torch.optim.SGD([x], lr=0.05)
            mine = []
            if wrapped:
                alm = cls(opt, [ConstraintBlock("a", cones.Zero(), shape=(1,))])
                alm.register_step_pre_hook(lambda o, a, k, mine=mine, alm=alm: mine.append(("pre", o is alm, len(a))))
                alm.register_step_post_hook(lambda o, a, k, mine=mine, alm=alm: mine.append(("post", o is alm, len(a))))
                _loop(alm, x)
            else:
                _loop(opt, x, lagrangian=False)
            results.append((dict(counts), ema["w"].clone(), x.detach().clone(), mine))
        (bare, bare_ema, _, _), (ours, our_ema, _, instance) = results
        assert bare == ours == {"pre": 20, "post": 20}
        assert instance == [("pre", True, 1), ("post", True, 1)] * 20  # (args: the optimizer itself, as torch's)
        assert bare_ema.shape == our_ema.shape
    finally:
        for h in handles:
            h.remove()


def test_an_ema_hook_sees_the_wrapped_steps_as_the_bare_ones_when_inactive():
    """With the constraint inactive (penalty term zero) the wrapped steps are the bare ones, so a global EMA ends
    bit for bit the same: one call per step."""
    ema = {}

    def post(opt, args, kwargs):
        p = opt.param_groups[0]["params"][0].detach()
        ema["w"] = p.clone() if "w" not in ema else 0.9 * ema["w"] + 0.1 * p

    handle = register_optimizer_step_post_hook(post)
    try:
        out = []
        for wrapped in (False, True):
            ema.clear()
            x = torch.zeros(2, requires_grad=True)
            opt = torch.optim.SGD([x], lr=0.05)
            target = opt
            if wrapped:
                target = HierarchicalALM(
                    opt, [ConstraintBlock("a", cones.Nonpositive(), shape=(1,), penalty=1.0)], method=IALM()
                )
            for _ in range(20):
                target.zero_grad()
                loss = (x - 3).square().sum()
                if wrapped:
                    loss = target.lagrangian(loss, {"a": (x.sum() - 100).reshape(1)})  # far inside: no force
                loss.backward()
                target.step()
            out.append(ema["w"].clone())
        assert torch.equal(out[0], out[1])
    finally:
        handle.remove()


def _trained(cls, inference: bool, steps: int = 4):
    """Case 7 under Adam, each outer update (and a reload of the state dict) made inside torch.inference_mode when
    ``inference``; the multipliers after each update."""
    x = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    opt = torch.optim.Adam([x], lr=0.05)
    blocks = [ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,)),
              ConstraintBlock("low", cones.Nonpositive(), priority=1)]  # fmt: skip
    kwargs = {"max_stage_iterations": 1} if cls is StagedALM else {}
    alm = cls(opt, blocks, **kwargs)
    out = []
    for _ in range(steps):
        for _ in range(20):
            alm.zero_grad()
            r = {"high": (x[0] + x[1] - 2).reshape(1), "low": torch.stack([x[0] + x[1], x[2] + 1])}
            alm.lagrangian(0.5 * (x - torch.tensor([1.0, 2.0, 3.0])).square().sum(), r).backward()
            alm.step()
        with torch.inference_mode(inference):
            r = {"high": (x[0] + x[1] - 2).reshape(1), "low": torch.stack([x[0] + x[1], x[2] + 1])}
            alm.update_multipliers({k: v.detach() for k, v in r.items()})
            alm.load_state_dict(alm.state_dict())
        out.append([alm.multipliers(n).tolist() for n in ("high", "low")])
    return out


@pytest.mark.parametrize("cls", [HierarchicalALM, StagedALM])
def test_writes_under_inference_mode_leave_the_alm_trainable(cls):
    """Under torch.inference_mode an update, a load (the base optimizer's state too) and a first lagrangian of an
    undeclared shape are written as outside it: the next training steps run, bit for bit the same (before: the
    tables became inference tensors and the next step failed with "Inference tensors cannot be saved for
    backward", naming neither lexalm nor the call)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (StagedALM's stages end on their cap here)
        assert _trained(cls, inference=True) == _trained(cls, inference=False)
    x = torch.zeros(3, requires_grad=True)
    alm = cls(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive())])  # shape from the residual
    with torch.inference_mode():
        alm.lagrangian(x.sum(), {"a": x + 1})
    alm.update_multipliers({"a": x.detach() + 1})
    alm.zero_grad()
    alm.lagrangian((x - 1).square().sum(), {"a": x + 1}).backward()
    alm.step()
    assert not alm._tables.table("multipliers", "a").values.is_inference()  # private: the stored table itself


@pytest.mark.parametrize(
    ("index", "row", "times"),
    [([7, 2, 7], 7, 2), ([9, 3, 3, 9, 9], 3, 2), ([*range(300), 5, 5], 5, 3), ([1] * 400, 1, 400)],
    ids=["few rows", "two repeated", "most of the block", "one row over and over"],
)
def test_a_chunk_with_a_row_twice_names_the_smallest_repeated_row(index, row, times):
    """A chunk of a 1000-row block: a few rows are checked by sorting them (a chunk costs its own size, not the
    block's: before, every chunk counted all 1000 rows), a large part of the block by counting; either names the
    smallest row given more than once and how often (counted by hand here)."""
    from lexalm.residuals import Rows, check_values

    block = ConstraintBlock("r", cones.Nonpositive(), shape=(1000,))
    idx = torch.tensor(index)
    with pytest.raises(ValueError, match=rf"block 'r': index has duplicates \(row {row} appears {times} times\)"):
        check_values(block, Rows(torch.zeros(len(index)), idx, (1000,)))
    check_values(block, Rows(torch.zeros(len(set(index))), torch.tensor(sorted(set(index))), (1000,)))


def _staged_mid_stage(**settings):
    x = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64, requires_grad=True)
    alm = StagedALM(torch.optim.Adam([x], lr=0.05), [
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=torch.float64),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=torch.float64),
    ], **settings)  # fmt: skip
    return x, alm


@pytest.mark.parametrize(
    "other", [{"objective_weight": 0.5}, {"window": 7}, {"rtol": 0.1}, {"tol": 1e-6}, {"max_stage_iterations": 9}]
)
def test_a_staged_state_dict_loads_only_into_the_settings_it_ran_with(other):
    """Before, a mid-stage state dict loaded without a word into a StagedALM built with another objective_weight,
    window, rtol or tol, which continued another algorithm on evidence gathered under the old one."""
    x, alm = _staged_mid_stage()
    for _ in range(3):
        alm.zero_grad()
        alm.lagrangian((x - 1).square().sum(), {"high": (x[0] + x[1] - 2).reshape(1),
                                                "low": torch.stack([x[0] + x[1], x[2] + 1])}).backward()  # fmt: skip
        alm.step()
        alm.update_multipliers({"high": (x[0] + x[1] - 2).detach().reshape(1),
                                "low": torch.stack([x[0] + x[1], x[2] + 1]).detach()})  # fmt: skip
    saved = alm.state_dict()
    name = next(iter(other))
    _, fresh = _staged_mid_stage(**other)
    with pytest.raises(ValueError, match=f"ran with other settings: {name} "):
        fresh.load_state_dict(saved)
    assert fresh.outer_iteration == 0
    _, same = _staged_mid_stage()
    same.load_state_dict(saved)
    assert same.outer_iteration == 3
    older = {k: v for k, v in saved.items() if k != "method_settings"}  # as an older lexalm's, upgraded
    _, again = _staged_mid_stage(**other)
    with pytest.warns(UserWarning, match="records no settings"):
        again.load_state_dict(older)  # cannot be checked: said, and loaded
    assert again.outer_iteration == 3


def test_a_load_refuses_another_base_optimizer_or_method():
    """A state dict of an ALM over Adam into one over SGD (torch's own loads accept it) is refused like every other
    mismatch, naming the classes; one of another method likewise; older state dicts, which record neither, load."""
    x = torch.zeros(2, requires_grad=True)
    blocks = [ConstraintBlock("c", cones.Zero(), shape=(1,))]
    adam = HierarchicalALM(torch.optim.Adam([x]), blocks, method=IALM())
    sgd = HierarchicalALM(torch.optim.SGD([x], lr=0.1), blocks, method=IALM())
    saved = adam.state_dict()
    assert (saved["algorithm"], saved["optimizer_class"]) == ("IALM", "Adam")
    with pytest.raises(ValueError, match="its base optimizer is 'Adam', this one's 'SGD'"):
        sgd.load_state_dict(saved)
    with pytest.raises(ValueError, match="its method is 'Stages', this one's 'IALM'"):
        adam.load_state_dict({**saved, "algorithm": "Stages"})
    older = {k: v for k, v in saved.items() if k not in ("algorithm", "optimizer_class")}
    HierarchicalALM(torch.optim.Adam([x]), blocks, method=IALM()).load_state_dict(older)


def test_default_penalties_that_leave_the_dtype_within_the_horizon_are_said_at_construction():
    """Ten levels in float32: the top level's default 15 (i+1)^18 passes float32's largest value at the first i with
    (i+1)^18 > max/15 (i = 118, by hand below); before, nothing said so until every update from then on was
    refused. In float64, or with three levels, nothing is said."""
    import math
    import warnings

    from lexalm import ScheduleWarning

    top = math.ceil((torch.finfo(torch.float32).max / 15) ** (1 / 18)) - 1  # the first i + 1 past it, minus one
    assert top == 118
    x = torch.zeros(1, requires_grad=True)
    for levels, dtype, said in ((10, torch.float32, True), (10, torch.float64, False), (3, torch.float32, False)):
        blocks = [ConstraintBlock(f"b{k}", cones.Nonpositive(), priority=k, shape=(3,), dtype=dtype)
                  for k in range(levels)]  # fmt: skip
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            HierarchicalALM(torch.optim.SGD([x], lr=0.1), blocks, check_schedules=False, method=IALM())
        messages = [str(w.message) for w in caught if w.category is ScheduleWarning]
        assert bool(messages) == said, messages
        if said:
            assert f"'b0' (Polynomial(scale=15.0, power=18), torch.float32) at i={top}" in messages[0]


def test_a_non_finite_residual_at_an_update_gives_an_actionable_error():
    """SGD at a step too long for the penalties (15 (i+1)^2 above) diverges: the update's error names the outer
    iteration, the penalties in force and a smaller learning rate (before: only the block and the row), and writes
    nothing."""
    x = torch.tensor([3.0], requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.3), [
        ConstraintBlock("hi", cones.Nonpositive(), priority=0, shape=(1,)),
        ConstraintBlock("lo", cones.Nonnegative(), priority=1, shape=(1,))], method=IALM())  # fmt: skip
    with pytest.raises(ValueError) as caught:
        for _ in range(30):
            for _ in range(50):
                alm.zero_grad()
                alm.lagrangian((x - 5).square().sum(), {"hi": x, "lo": x - 1}).backward()
                alm.step()
            alm.update_multipliers({"hi": x.detach(), "lo": x.detach() - 1})
    i = alm.outer_iteration
    message = str(caught.value)
    assert f"outer iteration i={i}" in message and f"'hi' {alm.penalty('hi'):.3g}" in message
    assert "NaN or Inf" in message and "smaller learning rate" in message
    assert alm.outer_iteration == i  # nothing written


def test_a_group_mean_estimated_on_minibatches_biases_its_squared_penalty_by_the_estimate_s_variance():
    """What lexalm.weights says of dense residuals estimated on a minibatch: for c_hat = the batch mean of a group's
    samples, E[penalty term] = gamma/2 (c^2 + Var c_hat) (lambda = 0, equality), not gamma/2 c^2 (Monte Carlo against
    the closed form; Var c_hat = sigma^2 / batch for sampling with replacement)."""
    from lexalm import functional as F

    g = torch.Generator().manual_seed(0)
    samples = 0.3 + torch.randn(10_000, generator=g, dtype=torch.float64)  # the group's values: c = their mean
    c = float(samples.mean())
    batch, gamma = 16, 2.0
    draws = samples[torch.randint(0, samples.numel(), (200_000, batch), generator=g)].mean(1)
    terms = torch.stack([F.penalty_term(d.reshape(1), torch.zeros(1, dtype=torch.float64), gamma, cones.Zero())
                         for d in draws[:20_000]])  # fmt: skip
    variance = float(samples.var(unbiased=False)) / batch
    assert float(terms.mean()) == pytest.approx(gamma / 2 * (c**2 + variance), rel=0.03)
    assert float(terms.mean()) > 1.5 * gamma / 2 * c**2  # the bias is not small beside the full-data term here
