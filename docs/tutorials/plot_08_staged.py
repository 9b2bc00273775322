"""
Tens of outer iterations instead of thousands: StagedALM
========================================================

Reference case 7 (the paper's situation in miniature): minimize
:math:`\\tfrac12\\lVert x - (1, 2, 3)\\rVert^2` subject to a high-priority
:math:`x_0 + x_1 \\ge 2` and a low-priority block :math:`x_0 + x_1 \\le 0,\\ x_2 \\le -1`
that conflicts with it. The lexicographic answer is :math:`(0.5, 1.5, -1)`.

The hierarchical ALM gets there as its penalty ratio falls: with the paper's
schedule the error is about :math:`0.47/i`. :class:`lexalm.StagedALM` finds the
low level's shift first (here :math:`(2, 0)`: the sum row is violated by 2, the
:math:`x_2` row by nothing), then solves the shifted, feasible problem, each
stage with one constant penalty. All three runs below use the same exact inner
solves (Newton's method on the Lagrangian), so the difference is the outer
method alone.
"""

import matplotlib.pyplot as plt
import torch
from torch.func import grad, hessian

from lexalm import IALM, Batch, ConstraintBlock, HierarchicalALM, StagedALM, cones, schedules

torch.set_num_threads(1)
F64 = torch.float64
c = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
answer = torch.tensor([0.5, 1.5, -1.0], dtype=F64)


def residuals(x, a=2.0):
    """x0 + x1 >= a over (x0 + x1 <= 0, x2 <= -1); for one x of shape (3,), or a batch of shape (G, 3) (and a of
    shape (G,): one problem per row, used at the end)."""
    s = x[..., 0] + x[..., 1]
    return {"high": (s - a).unsqueeze(-1), "low": torch.stack([s, x[..., 2] + 1], -1)}


def newton(alm, x, a=2.0):
    """Exact inner solve: Newton steps (the pseudo-inverse where the Hessian is singular) with backtracking.

    Like a torch optimizer it leaves the gradient at the point it returns in ``x.grad``: StagedALM reads it to
    tell a settled stage from a stalled solver."""

    def lagrangian(v):
        return alm.lagrangian(0.5 * (v - c).square().sum(), residuals(v, a))

    v = x.detach().clone()
    for _ in range(50):
        g = grad(lagrangian)(v)
        step = -torch.linalg.pinv(hessian(lagrangian)(v), hermitian=True) @ g
        if float(g.abs().max()) < 1e-12 or -float(g @ step) < 1e-24:
            break
        t = 1.0
        while t > 1e-12 and lagrangian(v + t * step) > lagrangian(v) + 1e-4 * t * float(g @ step):
            t /= 2
        v = v + t * step
    with torch.no_grad():
        x.copy_(v)
    x.grad = grad(lagrangian)(v)


def run(make, outer=100):
    x = c.clone().requires_grad_(True)
    blocks = [
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), reduction="sum", dtype=F64),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), reduction="sum", dtype=F64),
    ]
    alm = make(blocks, x)
    errors = []
    for _ in range(outer):
        newton(alm, x)
        alm.update_multipliers(residuals(x.detach()))
        errors.append(float((x.detach() - answer).norm()))
    return alm, errors


def hierarchical(high, low):
    def make(blocks, x):
        blocks = [ConstraintBlock(b.name, b.cone, priority=b.priority, shape=b.shape, reduction="sum", dtype=F64,
                                  penalty=p) for b, p in zip(blocks, (high, low))]  # fmt: skip
        return HierarchicalALM(torch.optim.SGD([x], lr=0.0), blocks, method=IALM())

    return make


runs = {
    "hierarchical, paper's schedule 15 | 5/(i+1)": run(hierarchical(schedules.Constant(15), schedules.Harmonic(5))),
    "hierarchical, 15(i+1) | 5/(i+1)": run(hierarchical(schedules.Polynomial(15, 1), schedules.Harmonic(5))),
    "StagedALM, penalty 1e3": run(lambda blocks, x: StagedALM(torch.optim.SGD([x], lr=0.0), blocks)),
}

# %%
# Error against outer iterations. The staged run's steps are its stages: the
# top level's shift (0, found in one solve and confirmed by the next), the low
# level's, then the shifted problem, each converging linearly.

fig, ax = plt.subplots(figsize=(6.5, 4))
for label, (_, errors) in runs.items():
    ax.semilogy(range(1, len(errors) + 1), [max(e, 1e-16) for e in errors], label=label)
staged = runs["StagedALM, penalty 1e3"][0]
for end in staged.stage_ends:
    ax.axvline(end, color="grey", lw=0.6, ls=":")
ax.axhline(1e-6, color="k", lw=0.6)
ax.set_xlabel("outer iteration")
ax.set_ylabel(r"$\|x_i - x^*\|$")
ax.set_title("Case 7, exact inner solves")
ax.legend(fontsize=8)
fig.tight_layout()

# %%
# The numbers behind the figure: the first outer iteration from which each run
# stays within 1e-4 and 1e-6, and the staged run's frozen shift.


def reached(errors, tol):
    above = [i for i, e in enumerate(errors) if e > tol]
    return "never" if errors[-1] > tol else (above[-1] + 2 if above else 1)


for label, (_, errors) in runs.items():
    print(f"{label:45s} 1e-4 from {reached(errors, 1e-4)!s:>5}, 1e-6 from {reached(errors, 1e-6)!s:>5}, "
          f"error after 100: {errors[-1]:.1e}")  # fmt: skip
print("stages ended at outer iterations", staged.stage_ends, "; low level's shift", staged.shift("low").tolist())

# %%
# Many problems at once: ``Batch``
# --------------------------------
#
# Independent problems that share a loop (one IK step per arm configuration,
# one controller per scene) are a :class:`lexalm.Batch`: one ALM per problem,
# each over its own parameters, with row ``g`` of every residual belonging to
# problem ``g``. Here four versions of the case, :math:`x_0 + x_1 \ge a_g` with
# :math:`a = (2, -1, 1, 0.5)`: where :math:`a_g \le 0` the low level is feasible,
# elsewhere its shift is :math:`a_g`. The residuals of all four come from one
# expression; each problem ends its own stages (one StagedALM over the stacked
# rows would end a stage only when every problem's row had settled). The exact
# answers project :math:`(1, 2)` onto :math:`x_0 + x_1 = \max(a_g, 0)`, with
# :math:`x_2 = -1`: :math:`(0.5, 1.5)`, :math:`(-0.5, 0.5)`, :math:`(0, 1)`,
# :math:`(-0.25, 0.75)`.

a = torch.tensor([2.0, -1.0, 1.0, 0.5], dtype=F64)
xs = [c.clone().requires_grad_(True) for _ in a]
blocks = [
    ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), reduction="sum", dtype=F64),
    ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), reduction="sum", dtype=F64),
]
batch = Batch([StagedALM(torch.optim.SGD([x], lr=0.0), blocks) for x in xs])
for _ in range(30):
    for alm, x, a_g in zip(batch, xs, a):
        newton(alm, x, float(a_g))  # each problem's exact inner solve
    batch.update_multipliers(residuals(torch.stack(xs).detach(), a))
print(batch.report())
for g, (alm, x) in enumerate(zip(batch, xs)):
    print(
        f"problem {g}: stages ended at {alm.stage_ends}, x = {[round(v, 6) for v in x.tolist()]}, "
        f"low level's shift {[round(v, 6) for v in alm.shift('low').tolist()]}"
    )
