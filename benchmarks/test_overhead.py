"""Per-step cost of lagrangian() + backward + step() against a hand-written loop and against Cooper.

(a) a tiny problem (3 parameters, three blocks), where the fixed per-step cost shows;
(b) the toy-car MLP (4x512, batch 2000) with two indexed blocks.
Each benchmark times one training step; ratios are formed side by side in one run (benchmarks/README.md).
"""

import warnings

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones
from lexalm.methods.ladder import MORE

# ---------------------------------------------------------------- (a) tiny problem
C = torch.tensor([1.0, 2.0, 3.0])


def tiny_residuals(x):
    return {"a": (x[:2].sum() - 2).reshape(1), "b": torch.stack([x[0] + x[1], x[2] + 1]), "c": (x[2] - 5).reshape(1)}


def tiny_lexalm(default: bool = False):
    """The paper's method (the hand loop's math), or with ``default`` lexalm's default after three updates of zero
    residuals (its Ladder: every level in force)."""
    x = torch.zeros(3, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.01), [
        ConstraintBlock("a", cones.Nonnegative(), priority=0, shape=(1,)),
        ConstraintBlock("b", cones.Nonpositive(), priority=1, shape=(2,)),
        ConstraintBlock("c", cones.Zero(), priority=2, shape=(1,)),
    ], check_schedules=False, **({} if default else {"method": IALM()}))  # fmt: skip

    def step():
        loss = 0.5 * (x - C).square().sum()
        lag = alm.lagrangian(loss, tiny_residuals(x))
        alm.zero_grad()
        lag.backward()
        alm.step()

    for _ in range(3 if default else 0):
        step()
        alm.update_multipliers({"a": torch.zeros(1), "b": torch.zeros(2), "c": torch.zeros(1)})
    return step


def tiny_hand():
    """The same math inline: three blocks' (gamma/2)||P(c - lam/gamma)||^2 - ||lam||^2/(2 gamma), one SGD."""
    x = torch.zeros(3, requires_grad=True)
    opt = torch.optim.SGD([x], lr=0.01)
    lam = {"a": torch.zeros(1), "b": torch.zeros(2), "c": torch.zeros(1)}
    gam = {"a": torch.tensor(15.0), "b": torch.tensor(15.0), "c": torch.tensor(5.0)}
    proj = {"a": lambda z: z.clamp(min=0), "b": lambda z: z.clamp(max=0), "c": lambda z: torch.zeros_like(z)}

    def step():
        loss = 0.5 * (x - C).square().sum()
        for name, c in tiny_residuals(x).items():
            r = c - proj[name](c - lam[name] / gam[name])
            loss = loss + (0.5 * gam[name] * r.square().sum() - (lam[name] * r).sum()) / c.shape[0]
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def tiny_cooper():
    cooper = pytest.importorskip("cooper")

    class CMP(cooper.ConstrainedMinimizationProblem):
        def __init__(self):
            super().__init__()
            self.cons = {}
            for name, n, kind in (("a", 1, "ineq"), ("b", 2, "ineq"), ("c", 1, "eq")):
                ctype = cooper.ConstraintType.INEQUALITY if kind == "ineq" else cooper.ConstraintType.EQUALITY
                self.cons[name] = constraint = cooper.Constraint(
                    constraint_type=ctype,
                    formulation_type=cooper.formulations.AugmentedLagrangian,
                    multiplier=cooper.multipliers.DenseMultiplier(num_constraints=n),
                    penalty_coefficient=cooper.penalty_coefficients.DensePenaltyCoefficient(torch.tensor(15.0)),
                )
                setattr(self, f"constraint_{name}", constraint)  # Cooper registers constraints as attributes

        def compute_cmp_state(self, x):
            r = tiny_residuals(x)
            viol = {"a": -r["a"], "b": r["b"], "c": r["c"]}  # Cooper: g(x) <= 0
            observed = {self.cons[k]: cooper.ConstraintState(violation=v) for k, v in viol.items()}
            return cooper.CMPState(loss=0.5 * (x - C).square().sum(), observed_constraints=observed)

    x = torch.zeros(3, requires_grad=True)
    cmp = CMP()
    opt = cooper.optim.SimultaneousOptimizer(
        cmp=cmp,
        primal_optimizers=torch.optim.SGD([x], lr=0.01),
        dual_optimizers=torch.optim.SGD(cmp.dual_parameters(), lr=0.01, maximize=True),
    )

    def step():
        opt.roll(compute_cmp_state_kwargs={"x": x})

    return step


@pytest.mark.parametrize("impl", ["hand", "lexalm", "lexalm default", "cooper"])
def test_tiny_step(benchmark, impl):
    makers = {"hand": tiny_hand, "lexalm": tiny_lexalm, "lexalm default": lambda: tiny_lexalm(default=True),
              "cooper": tiny_cooper}  # fmt: skip
    step = makers[impl]()
    benchmark.group = "tiny step"
    benchmark(step)


# ---------------------------------------------------------------- (b) toy-car MLP
N, BATCH = 320_000, 2000


def mlp():
    torch.manual_seed(0)
    layers, width = [], 7
    for _ in range(4):
        layers += [torch.nn.Linear(width, 512), torch.nn.Tanh()]
        width = 512
    return torch.nn.Sequential(*layers, torch.nn.Linear(width, 2))


def mlp_alm(opt: torch.optim.Optimizer, default: bool = False) -> HierarchicalALM:
    """The toy car's two blocks over the MLP benchmark's rows: B (braking) at priority 0, A (acceleration) at 1;
    the paper's method (the hand loop's math), or with ``default`` lexalm's default after two updates of zero
    residuals (its Ladder: both levels in force)."""
    if not default:
        return HierarchicalALM(opt, [
            ConstraintBlock("ped", cones.Nonpositive(), priority=0, penalty=15.0, shape=(N,)),
            ConstraintBlock("acc", cones.Nonpositive(), priority=1, shape=(N,)),
        ], method=IALM())  # fmt: skip
    alm = HierarchicalALM(opt, [ConstraintBlock("ped", cones.Nonpositive(), priority=0, shape=(N,)),
                                ConstraintBlock("acc", cones.Nonpositive(), priority=1, shape=(N,))])  # fmt: skip
    with warnings.catch_warnings():  # no step has run: the method says it cannot see gradients, as it should
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(2):
            alm.update_multipliers({"ped": torch.zeros(N), "acc": torch.zeros(N)})
    return alm


def mlp_setup():
    net = mlp()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    obs, target = torch.randn(BATCH, 7, generator=g), torch.randn(BATCH, 2, generator=g)
    v = torch.rand(BATCH, generator=g) * 2
    index = torch.randperm(N, generator=g)[:BATCH]
    vis = torch.rand(BATCH, generator=g) < 0.06
    return net, opt, obs, target, v, index, vis


def mlp_parts(default: bool = False):
    """One step of the paper's method or of the default on the MLP, and its ALM."""
    net, opt, obs, target, v, index, vis = mlp_setup()
    alm = mlp_alm(opt, default)

    def step():
        pred = net(obs)
        acc = pred[:, 0].square() + (v.square() / 0.3 * pred[:, 1]).square() - 6.25
        given = {"acc": (acc, index), "ped": (pred[vis, 0] + 2, index[vis])}
        lag = alm.lagrangian((pred - target).square().mean(), given)
        alm.zero_grad()
        lag.backward()
        alm.step()

    return step, alm


def mlp_lexalm(default: bool = False):
    """:func:`mlp_parts`' step; the default's past its probe (the first :data:`~lexalm.methods.ladder.MORE`
    Lagrangians after an update read its certificate: :func:`mlp_probe`)."""
    step, _ = mlp_parts(default)
    for _ in range(MORE if default else 0):
        step()
    return step


def mlp_probe(default: bool):
    """An outer update and the :data:`~lexalm.methods.ladder.MORE` steps after it, in which the default's probe reads
    the pulls and pushes of its certificate (the paper's method: the same update and steps, no probe)."""
    step, alm = mlp_parts(default)

    def loop():
        with torch.no_grad():
            alm.update_multipliers({"ped": torch.zeros(N), "acc": torch.zeros(N)})
        for _ in range(MORE):
            step()

    return loop


def mlp_lexalm_compiled():
    """The same step with the forward pass and the Lagrangian under ``torch.compile`` (inductor); the optimizer
    step stays eager. B's rows are taken by index, not by a boolean mask, which would make the shape
    data-dependent (a graph break)."""
    net, opt, obs, target, v, index, vis = mlp_setup()
    alm = mlp_alm(opt)
    rows = vis.nonzero().squeeze(-1)

    @torch.compile
    def lagrangian():
        pred = net(obs)
        acc = pred[:, 0].square() + (v.square() / 0.3 * pred[:, 1]).square() - 6.25
        given = {"acc": (acc, index), "ped": (pred[rows, 0] + 2, index[rows])}
        return alm.lagrangian((pred - target).square().mean(), given)

    def step():
        lag = lagrangian()
        alm.zero_grad()
        lag.backward()
        alm.step()

    step()  # compiles here, outside the timing
    return step


def mlp_hand():
    net, opt, obs, target, v, index, vis = mlp_setup()
    lam_acc, lam_ped = torch.zeros(N), torch.zeros(N)
    g_acc, g_ped = torch.tensor(5.0), torch.tensor(15.0)

    def term(c, lam, gamma):
        r = c - (c - lam / gamma).clamp(max=0)
        return (0.5 * gamma * r.square().sum() - (lam * r).sum()) / max(c.shape[0], 1)

    def step():
        pred = net(obs)
        acc = pred[:, 0].square() + (v.square() / 0.3 * pred[:, 1]).square() - 6.25
        loss = (pred - target).square().mean()
        loss = loss + term(acc, lam_acc[index], g_acc) + term(pred[vis, 0] + 2, lam_ped[index[vis]], g_ped)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


@pytest.mark.parametrize("impl", ["lexalm", "lexalm default"])
def test_mlp_probe(benchmark, impl):
    loop = mlp_probe(default=impl == "lexalm default")
    benchmark.group = "toy-car MLP: an outer update and the 16 steps after it"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (the update's gradients: not every method sees a step)
        benchmark.pedantic(loop, rounds=3, warmup_rounds=0)


@pytest.mark.parametrize("impl", ["hand", "lexalm", "lexalm default", "lexalm compiled"])
def test_mlp_step(benchmark, impl):
    makers = {"hand": mlp_hand, "lexalm": mlp_lexalm, "lexalm default": lambda: mlp_lexalm(default=True),
              "lexalm compiled": mlp_lexalm_compiled}  # fmt: skip
    step = makers[impl]()
    benchmark.group = "toy-car MLP step"
    benchmark.pedantic(step, rounds=15, warmup_rounds=2)
