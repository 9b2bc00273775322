"""lexalm with torch.compile, torch.func and autocast (CPU)."""

from __future__ import annotations

import pytest
import torch
import torch._dynamo as dynamo
from torch._dynamo.testing import CompileCounter

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones, schedules
from lexalm import functional as F

CONES = [cones.Zero(), cones.Nonpositive(), cones.Nonnegative(), cones.SecondOrder(), cones.Box(-1.0, 2.0)]


@pytest.mark.parametrize("cone", CONES, ids=lambda c: type(c).__name__)
def test_functional_core_compiles_fullgraph(cone):
    torch.manual_seed(0)
    c, lam, gamma = torch.randn(8, 4), torch.randn(8, 4).abs(), torch.tensor(3.0)
    if isinstance(cone, cones.Cone):
        lam = -cone.project_polar(lam)  # a valid multiplier, in -K°
    for fn in (F.penalty_term, F.multiplier_update, F.shift_estimate, F.penalized_displacement):
        compiled = torch.compile(fn, fullgraph=True, backend="aot_eager")
        assert torch.allclose(compiled(c, lam, gamma, cone), fn(c, lam, gamma, cone), atol=1e-6)
    compiled = torch.compile(F.distance_term, fullgraph=True, backend="aot_eager")
    assert torch.allclose(compiled(c, gamma, cone), F.distance_term(c, gamma, cone))


def _problem():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1)
    x = torch.randn(64, 3)
    y = x.sum(1)
    alm = HierarchicalALM(
        torch.optim.SGD(net.parameters(), lr=0.01),
        [
            ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(64,), penalty=schedules.Polynomial(15.0, 1)),
            ConstraintBlock("mean", cones.Zero(), priority=1, shape=(1,), penalty=schedules.Harmonic(5.0)),
        ],
        check_schedules=False,
        method=IALM(),
    )  # fmt: skip  (their inversion for 3 iterations is not what is tested here)

    def loss(idx):
        pred = net(x[idx]).squeeze(-1)
        residuals = {"cap": (pred - 0.5, idx), "mean": pred.mean().reshape(1)}
        return alm.lagrangian((pred - y[idx]).square().mean(), residuals)

    def outer():
        with torch.no_grad():
            pred = net(x).squeeze(-1)
        alm.update_multipliers({"cap": pred - 0.5, "mean": pred.mean().reshape(1)})

    return alm, loss, outer


def test_a_training_step_has_no_graph_break():
    _, loss, _ = _problem()
    explained = dynamo.explain(loss)(torch.arange(32))
    assert explained.graph_break_count == 0, explained.break_reasons
    assert explained.graph_count == 1


def test_no_recompile_across_outer_iterations():
    """Penalties change at every outer iteration (0-d tensors filled in place) and tables are rewritten: 1 compile."""
    dynamo.reset()
    alm, loss, outer = _problem()
    counter = CompileCounter()
    compiled = torch.compile(loss, backend=counter)
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        for _ in range(4):
            value = compiled(torch.randperm(64, generator=gen)[:32])
            alm.zero_grad()
            value.backward()
            alm.step()
        outer()
    assert alm.penalty("mean") == pytest.approx(5.0 / 6) and alm.outer_iteration == 5
    assert counter.frame_count == 1


def test_staged_alm_compiles_once_per_stage():
    """Three stages (two levels, each stage capped at one outer iteration): three compilations, one per stage (before:
    one more, since the step's gradient record changed from None to a tensor under the compiled step's guards)."""
    import warnings

    from lexalm import StagedALM

    dynamo.reset()
    torch.manual_seed(0)
    net, x = torch.nn.Linear(3, 1), torch.randn(64, 3)
    alm = StagedALM(torch.optim.SGD(net.parameters(), lr=0.01), [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(64,)),
        ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(64,))], max_stage_iterations=1)  # fmt: skip
    counter = CompileCounter()

    @torch.compile(backend=counter)
    def lagrangian():
        pred = net(x).squeeze(-1)
        return alm.lagrangian(pred.square().mean(), {"cap": pred - 0.5, "floor": pred - 1.0})

    seen = []
    for _ in range(5):
        for _ in range(3):
            alm.zero_grad()
            lagrangian().backward()
            alm.step()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pred = net(x).squeeze(-1)
            alm.update_multipliers({"cap": pred - 0.5, "floor": pred - 1.0})
        seen.append((alm.stage, counter.frame_count))
    assert seen == [(1, 1), (2, 2), (2, 3), (2, 3), (2, 3)]


def test_grad_of_the_term_is_gamma_times_the_displacement():
    """Danskin: d/dc [(g/2)||c - p||^2 - <lam, c - p>] = g (z - P(z)), z = c - lam/g (sum form)."""
    c, lam, gamma = torch.tensor([[1.5], [-2.0], [0.3]]), torch.tensor([[-1.0], [-0.5], [0.0]]), 2.0
    g = torch.func.grad(lambda v: F.penalty_term(v, lam, gamma, cones.Nonpositive()))(c)
    z = c - lam / gamma
    assert torch.allclose(g, gamma * z.clamp(min=0.0))  # the polar of R_- is R_+


def test_vmap_solves_many_small_problems_at_once():
    """1024 problems min 0.5 (x - c)^2 s.t. x <= 0, by the functional ALM under vmap; answers min(c, 0)."""
    c = torch.linspace(-2, 2, 1024, dtype=torch.float64)
    cone, gamma = cones.Nonpositive(), 10.0

    def lagrangian(x, lam, ci):
        return 0.5 * (x - ci) ** 2 + F.penalty_term(x.reshape(1, 1), lam.reshape(1, 1), gamma, cone)

    grad = torch.func.vmap(torch.func.grad(lagrangian))
    update = torch.func.vmap(
        lambda x, lam: F.multiplier_update(x.reshape(1, 1), lam.reshape(1, 1), gamma, cone).reshape(())
    )
    x, lam = c.clone(), torch.zeros_like(c)
    for _ in range(30):  # outer iterations
        for _ in range(200):  # gradient steps on every problem at once
            x = x - 0.08 * grad(x, lam, c)
        lam = update(x, lam)
    assert torch.allclose(x, c.clamp(max=0.0), atol=1e-6)


def test_autocast_bf16_gives_float32_multipliers_that_match_float32_training():
    def train(autocast: bool):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
        x = torch.randn(128, 3)
        y = x.sum(1)
        alm = HierarchicalALM(torch.optim.Adam(net.parameters(), lr=1e-2),
                              [ConstraintBlock("cap", cones.Nonpositive(), shape=(128,), penalty=10.0)],
                                  method=IALM())  # fmt: skip
        for _ in range(6):
            for _ in range(50):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                    pred = net(x).squeeze(-1)
                    loss = alm.lagrangian((pred.float() - y).square().mean(), {"cap": pred - 0.5})
                alm.zero_grad()
                loss.backward()
                alm.step()
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                pred = net(x).squeeze(-1)
            assert pred.dtype == (torch.bfloat16 if autocast else torch.float32)
            alm.update_multipliers({"cap": pred - 0.5})
        return alm.multipliers("cap"), alm.report().levels[0].violation_max

    lam32, viol32 = train(False)
    lam16, viol16 = train(True)
    assert lam16.dtype == torch.float32
    # bf16 has 8 bits of mantissa: predictions differ by ~1e-2 relative; the multipliers follow
    assert torch.allclose(lam16, lam32, atol=0.05 * float(lam32.abs().max()) + 1e-3)
    assert abs(viol16 - viol32) < 0.05


def test_grad_scaler_steps_the_alm_like_an_unscaled_step():
    """torch.amp.GradScaler(...).step(alm): the ALM is an Optimizer; a power-of-2 scale cancels exactly."""

    def run(scaled: bool):
        torch.manual_seed(0)
        net, x = torch.nn.Linear(3, 1), torch.randn(32, 3)
        alm = HierarchicalALM(torch.optim.SGD(net.parameters(), lr=0.1),
                              [ConstraintBlock("cap", cones.Nonpositive(), shape=(32,), penalty=10.0)],
                                  method=IALM())  # fmt: skip
        scaler = torch.amp.GradScaler("cpu", init_scale=2.0**10)
        for _ in range(5):
            pred = net(x).squeeze(-1)
            loss = alm.lagrangian(pred.square().mean(), {"cap": pred - 0.1})
            alm.zero_grad()
            if scaled:
                scaler.scale(loss).backward()
                scaler.step(alm)
                scaler.update()
            else:
                loss.backward()
                alm.step()
        return [p.detach() for p in net.parameters()]

    for a, b in zip(run(False), run(True)):
        assert torch.equal(a, b)
