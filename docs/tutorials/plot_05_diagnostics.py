"""
Diagnostics: reading ``report()``
=================================

Reference case 7 of the test suite: objective :math:`\\tfrac12\\lVert x - (1,2,3)\\rVert^2`,
high level :math:`x_0 + x_1 \\ge 2`, low level :math:`x_0 + x_1 \\le 0` and
:math:`x_2 \\le -1`. The low level is infeasible given the high one; its
closest-feasible shift is 2 (the violation of :math:`x_0 + x_1 \\le 0` at
:math:`x_0 + x_1 = 2`).

The report gives per block and level the penalty, the violation, the
multiplier norm, the shift estimate :math:`-(\\lambda^+ - \\lambda)/\\gamma` and a
status decided from the history of each level's figures: the theory says the
feasible high level's residual falls like :math:`\\nu\\gamma_{low}/\\gamma_{high}`, so
the report fits that law over the last half of the run and reads the limit.
Multipliers alone do not tell: the feasible high level's multipliers grow too,
since it pushes back against the level below.
"""

import matplotlib.pyplot as plt
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones, schedules

torch.set_num_threads(1)
c = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
x = c.clone().requires_grad_(True)
opt = torch.optim.LBFGS([x], line_search_fn="strong_wolfe", max_iter=500, tolerance_grad=1e-12, tolerance_change=1e-15)
alm = HierarchicalALM(opt, [
    ConstraintBlock("high", cones.Nonnegative(), priority=0, penalty=15.0, shape=(1,), reduction="sum",
                    dtype=torch.float64),
    ConstraintBlock("low", cones.Nonpositive(), priority=1, penalty=schedules.Harmonic(5), shape=(2,), reduction="sum",
                    dtype=torch.float64),
], method=IALM())  # fmt: skip
# With the paper's schedule the feasible high level's residual is still ~2e-3 after
# 300 outer iterations (it falls like nu * gamma_low / gamma_high), above the default
# tolerance 1e-3: one value against the tolerance would call it infeasible. The fit
# over the history reads its limit, 0, and calls it feasible from the first iterations.


def residuals(v):
    return {"high": (v[:2].sum() - 2).reshape(1), "low": torch.stack([v[0] + v[1], v[2] + 1])}


def closure():
    alm.zero_grad()
    loss = alm.lagrangian(0.5 * (x - c).square().sum(), residuals(x))
    loss.backward()
    return loss


rows, statuses = [], []
for _ in range(300):
    alm.step(closure)
    alm.update_multipliers(residuals(x.detach()))
    rows.append(alm.report().to_dict())
    statuses.append([lv.status for lv in alm.report().levels])
print(alm.report())
print("statuses at outer iterations 1-10:", statuses[:10])

# %%
# Over outer iterations: the low level's shift estimate settles at 2 quickly,
# while its violation and both levels' multipliers keep moving; the high level's
# shift falls like :math:`\nu\gamma_{low}/\gamma_{high}`.
i = range(1, len(rows) + 1)
fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
axes[0].plot(i, [r["level1/low/shift_norm"] for r in rows], label="low: shift estimate")
axes[0].plot(i, [r["level1/low/violation_norm"] for r in rows], "--", label="low: violation")
axes[0].axhline(2.0, color="k", lw=0.8)
axes[0].set_ylim(1.8, 2.1)
axes[0].legend()
axes[1].loglog(i, [r["level0/high/shift_max"] for r in rows], label="high: shift estimate")
axes[1].loglog(i, [2 * (5 / k) / 15 for k in i], ":", label="2 γ_low / γ_high")
axes[1].legend()
axes[2].plot(i, [r["level0/high/multiplier_norm"] for r in rows], label="high ‖λ‖")
axes[2].plot(i, [r["level1/low/multiplier_norm"] for r in rows], label="low ‖λ‖")
axes[2].legend()
for ax in axes:
    ax.set_xlabel("outer iteration")
fig.tight_layout()
