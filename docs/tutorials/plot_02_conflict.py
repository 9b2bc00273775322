"""
When constraints conflict: flat vs hierarchical on a 2-D problem
================================================================

Minimize :math:`\\tfrac12\\lVert x - c\\rVert^2` with :math:`c = (2, 2)` subject to
a high-priority half-plane :math:`x_0 + x_1 \\le 1` and a low-priority box
:math:`x \\ge 1` (componentwise), which conflict. The lexicographic answer keeps
the half-plane and minimizes the box's violation on it: :math:`x^* = (0.5, 0.5)`.
The flat ALM (both at one level) goes to the closest-feasible point of the sum
of squares instead: minimize :math:`(s-1)_+^2 + 2\\,((1 - s/2)_+)^2` over
:math:`s = x_0 + x_1` gives :math:`s = 4/3`, :math:`x = (2/3, 2/3)`.
"""

import matplotlib.pyplot as plt
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones, schedules

torch.set_num_threads(1)
c = torch.tensor([2.0, 2.0], dtype=torch.float64)
exact, flat_answer = torch.tensor([0.5, 0.5], dtype=torch.float64), torch.tensor([2 / 3, 2 / 3], dtype=torch.float64)


def run(penalties, outer, flat=False):
    """Algorithm 1 with (near) exact inner solves by LBFGS; returns the iterates."""
    x = c.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([x], line_search_fn="strong_wolfe", max_iter=500, tolerance_grad=1e-12,
                            tolerance_change=1e-15)  # fmt: skip
    alm = HierarchicalALM(opt, [
        ConstraintBlock("plane", cones.Nonpositive(), priority=0, penalty=penalties[0], shape=(1,), reduction="sum",
                        dtype=torch.float64),
        ConstraintBlock("box", cones.Nonnegative(), priority=0 if flat else 1, penalty=penalties[-1], shape=(2,),
                        reduction="sum", dtype=torch.float64),
    ], check_schedules=False, method=IALM())  # fmt: skip

    def res(v):
        return {"plane": (v.sum() - 1).reshape(1), "box": v - 1}

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - c).square().sum(), res(x))
        loss.backward()
        return loss

    xs = []
    for _ in range(outer):
        alm.step(closure)
        alm.update_multipliers(res(x.detach()))
        xs.append(x.detach().clone())
    return torch.stack(xs)


paper = [schedules.Constant(15), schedules.Harmonic(5)]
fast = [schedules.Polynomial(15, 1), schedules.Harmonic(5)]
faster = [schedules.Polynomial(15, 2), schedules.Constant(5)]
n = 200
hier, flat = run(paper, n), run([schedules.Constant(15)], 60, flat=True)

# %%
# The iterates over the constraint sets.
fig, ax = plt.subplots(figsize=(5, 5))
t = torch.linspace(-0.5, 2.5, 2)
ax.fill_between(t, -0.5, 1 - t, color="C0", alpha=0.15, label="high: x0 + x1 <= 1")
ax.fill_between([1, 2.5], 1, 2.5, color="C2", alpha=0.15, label="low: x >= 1")
ax.plot(*hier.T, "C3.-", ms=3, label="hierarchical ALM")
ax.plot(*flat.T, "C1.-", ms=3, label="flat ALM")
ax.plot(*exact, "k*", ms=12, label="lexicographic answer")
ax.plot(*flat_answer, "kx", ms=10, label="flat closest-feasible")
ax.plot(*c, "ko", label="c")
ax.set_xlim(-0.2, 2.3)
ax.set_ylim(-0.2, 2.3)
ax.set_aspect("equal")
ax.legend(fontsize=8)
fig.tight_layout()

# %%
# The error against outer iterations, log-log. The theory predicts a
# high-level residual of :math:`\nu\,\gamma_{low}/\gamma_{high}`, with :math:`\nu`
# the multiplier of the high-level constraint in the low level's least-squares
# problem :math:`\min \tfrac12\lVert (1 - x)_+\rVert^2` s.t. :math:`x_0 + x_1 \le 1`:
# at :math:`x^* = (0.5, 0.5)`, :math:`\nu = 0.5`. The iterate then sits
# :math:`\nu\,\gamma_{low}/\gamma_{high}/\sqrt 2` from :math:`x^*` along :math:`(1, 1)`
# (dotted lines, not fitted). The paper's schedule decays like :math:`1/i`; a
# ratio falling like :math:`1/i^2` gains two orders per decade.
fig, ax = plt.subplots(figsize=(6, 4))
i = torch.arange(1, n + 1, dtype=torch.float64)
nu = 0.5
for label, sched in (("paper: 15, 5/(i+1)", paper), ("15(i+1), 5/(i+1)", fast), ("15(i+1)^2, 5", faster)):
    xs = hier if sched is paper else run(sched, n)
    err = (xs - exact).norm(dim=1)
    line = ax.loglog(i, err, label=label)[0]
    ratio = torch.tensor([sched[1](k) / sched[0](k) for k in range(n)], dtype=torch.float64)
    ax.loglog(i, nu * ratio / 2**0.5, ":", color=line.get_color())
    predicted = float(nu * ratio[-1] / 2**0.5)
    print(f"{label}: error after {n} outer iterations {float(err[-1]):.2e}, predicted {predicted:.2e}")
ax.set_xlabel("outer iteration i")
ax.set_ylabel("||x_i - x*||")
ax.set_title("error (solid) and the prediction (dotted)")
ax.legend()
fig.tight_layout()

# %%
# The flat ALM lands on its own answer, not the lexicographic one.
print(f"flat: ||x - flat answer|| = {float((flat[-1] - flat_answer).norm()):.1e}, "
      f"||x - lexicographic answer|| = {float((flat[-1] - exact).norm()):.3f}")  # fmt: skip
