"""
The default against the paper's method, on problems with exact answers
======================================================================

Two one-dimensional problems from the issue that made :class:`lexalm.ShiftAware` the default, each solved
exactly at every outer iteration (LBFGS to a gradient of 1e-12), so that the difference is the outer method
alone:

- **Units**: :math:`x \\le -0.6` (priority 0) over :math:`x \\ge 0` (priority 1), objective
  :math:`0.4(x-3)^2`, with both residuals and ``feasibility_tol`` multiplied by :math:`10^{-3}`. The lexicographic
  answer is :math:`x = -0.6`: the top level holds, the lower one misses by 0.6.
- **Nested caps**: :math:`x \\le 0.004` over :math:`x \\le 0`, objective :math:`0.1(x-2)^2`. Both levels are
  feasible: the answer is :math:`x = 0`.

``HierarchicalALM(opt, blocks)`` uses the default; ``method=IALM()`` is the paper's Algorithm 1 with its default
penalty schedules (:math:`15(i+1)^2` over :math:`5/(i+1)`, each level's scaled by its rows).
"""

import matplotlib.pyplot as plt
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones

torch.set_num_threads(1)
F64 = torch.float64

PROBLEMS = {  # name: ([(cone, offset)] by priority, objective, scale of the residuals, exact answer)
    "units": ([(cones.Nonpositive(), -0.6), (cones.Nonnegative(), 0.0)], lambda x: 0.4 * (x - 3) ** 2, 1e-3, -0.6),
    "nested caps": ([(cones.Nonpositive(), 0.004), (cones.Nonpositive(), 0.0)], lambda x: 0.1 * (x - 2) ** 2, 1.0, 0.0),
}


def solve(levels, objective, scale, method=None, outer=30):
    """x after each outer iteration and the last report; the residuals are ``scale * (x - offset)``."""
    x = torch.zeros(1, dtype=F64, requires_grad=True)
    opt = torch.optim.LBFGS([x], lr=1, max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14,
                            history_size=20, line_search_fn="strong_wolfe")  # fmt: skip
    blocks = [ConstraintBlock(f"l{k}", cone, priority=k, shape=(1,), dtype=F64) for k, (cone, _) in enumerate(levels)]
    kw = {} if method is None else {"method": method}
    alm = HierarchicalALM(opt, blocks, feasibility_tol=scale * 1e-3, **kw)

    def residuals():
        return {f"l{k}": scale * (x - offset) for k, (_, offset) in enumerate(levels)}

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(objective(x).sum(), residuals())
        loss.backward()
        return loss

    xs = []
    for _ in range(outer):
        alm.step(closure)
        with torch.no_grad():
            alm.update_multipliers(residuals())
        xs.append(float(x.detach()))
    return xs, alm.report()


fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
for ax, (name, (levels, objective, scale, answer)) in zip(axes, PROBLEMS.items(), strict=True):
    for label, method in (("default (ShiftAware)", None), ("paper (IALM)", IALM())):
        xs, report = solve(levels, objective, scale, method)
        statuses = ", ".join(lv.status for lv in report.levels)
        print(f"{name:12s} {label:21s} x = {xs[-1]:+.6f} (exact {answer:+.1f}), error {abs(xs[-1] - answer):.1e}; "
              f"levels: {statuses}")  # fmt: skip
        ax.semilogy(range(1, len(xs) + 1), [max(abs(v - answer), 1e-16) for v in xs], label=label)
    ax.set_title(f"{name}: exact x = {answer}")
    ax.set_xlabel("outer iteration")
    ax.set_ylabel("|x - x*|")
    ax.legend()
fig.tight_layout()

# %%
# The default finds each level's least violation first (here: the top level's shift 0, then the lower level's)
# and then solves the shifted, feasible problem with constant penalties in the tolerance's units, so both
# problems end at their answers and read right. The paper's method reaches the lexicographic answer only as its
# penalty ratio falls: the lower level's penalty decays like :math:`5/(i+1)` and, scaled down by the rows above,
# pulls against the objective far too weakly in 30 iterations — on *units* its iterate stays on the objective's
# side and both verdicts come out wrong; on *nested caps* it stays at the top level's cap 0.004 and reads the
# feasible lower level infeasible. ``theory.rst`` says what is proved for each method; the tests that check the
# default against exact answers on every reference case are ``tests/test_shift.py``.
