"""
Dataset-level constraints under minibatches
===========================================

A per-sample constraint is a block with one row per data point, each minibatch giving its rows by index
(tutorial 4). A *dataset-level* constraint — a group-mean gap, a budget on the mean score — is one row whose value
is a statistic of the whole dataset. Estimated on a minibatch, that row is noisy: its squared penalty is biased by
the estimate's variance (:mod:`lexalm.weights`), so the inner problem pushes against a different constraint than the
multiplier update enforces. The cure is to give the Lagrangian the row's **full-data value** with the
**minibatch's gradient**,

.. math:: \\hat c = c_{\\text{full}} + (c_{\\text{batch}} - \\operatorname{sg}[c_{\\text{batch}}]),

(:math:`\\operatorname{sg}` a stop-gradient), where :math:`c_{\\text{full}}` is the value from the last pass over the
data (the outer update computes it anyway) and :math:`c_{\\text{batch}}` the minibatch's unbiased estimate.

The problem, with an exact answer by hand: a linear score :math:`p_i = w^\\top x_i + b` on 2,000 samples in two
groups, fit to labels by least squares, under three levels:

- level 0, per sample: :math:`p_i \\le 1` (rows by index);
- level 1, dataset-level: the two groups' mean scores equal (one row);
- level 2, dataset-level: the mean score at least 1.5 (one row) — infeasible under level 0, whose scores are at
  most 1.

The lexicographic answer: level 2's least violation given the levels above is :math:`1.5 - 1 = 0.5`, reached only
by :math:`p_i = 1` for every sample (a mean of 1 with every score at most 1), i.e. :math:`w = 0, b = 1`, which meets
level 1 too. Nothing is left to the objective.
"""

import matplotlib.pyplot as plt
import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones

torch.manual_seed(0)
torch.set_num_threads(1)
N = 2000
X = torch.randn(N, 3)
group = torch.rand(N) < 0.4
y = X @ torch.tensor([0.8, -0.5, 0.3]) + 0.5 * group.float() + 0.1 * torch.randn(N)
weights = group.float() / group.sum() - (~group).float() / (~group).sum()  # the mean gap as a weighted sum


def aggregates(p, idx=None):
    """The gap between the groups' mean scores and the mean score's shortfall, on the full data or (``idx``) as the
    minibatch's unbiased estimate."""
    w = weights if idx is None else weights[idx] * N / len(idx)
    return (w * p).sum().reshape(1), (p.mean() - 1.5).reshape(1)


def train(full_value: bool):
    torch.manual_seed(1)
    model = torch.nn.Linear(3, 1)
    alm = HierarchicalALM(torch.optim.Adam(model.parameters(), lr=1e-2), [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(N,)),
        ConstraintBlock("gap", cones.Zero(), priority=1, shape=(1,)),
        ConstraintBlock("mean", cones.Nonnegative(), priority=2, shape=(1,))])  # fmt: skip
    with torch.no_grad():
        last = aggregates(model(X).squeeze(1))  # the full-data values, refreshed at every outer update
    means = []
    for _outer in range(30):
        for idx in torch.randperm(N).split(100):  # one epoch of minibatches per inner loop
            p = model(X[idx]).squeeze(1)
            gap, mean = aggregates(p, idx)
            if full_value:  # the full-data value, the minibatch's gradient
                gap, mean = last[0] + (gap - gap.detach()), last[1] + (mean - mean.detach())
            alm.zero_grad()
            alm.lagrangian((p - y[idx]).square().mean(), {"cap": (p - 1, idx), "gap": gap, "mean": mean}).backward()
            alm.step()
        with torch.no_grad():
            p = model(X).squeeze(1)
            last = aggregates(p)
            alm.update_multipliers({"cap": p - 1, "gap": last[0], "mean": last[1]})
        means.append(float(p.mean()))
    return model, alm, means


for full_value in (False, True):
    model, alm, means = train(full_value)
    with torch.no_grad():
        p = model(X).squeeze(1)
    how = "full-data value, minibatch gradient" if full_value else "minibatch estimate"
    print(f"{how}: largest score {p.max():.3f} (at most 1), group gap {aggregates(p)[0].item():+.4f} (0), "
          f"mean score {p.mean():.3f} (exact 1), statuses {[lv.status for lv in alm.report().levels]}")  # fmt: skip
    plt.plot(range(1, 31), means, label=how)

plt.axhline(1.0, color="k", ls=":", label="exact answer: mean score 1")
plt.xlabel("outer iteration")
plt.ylabel("mean score (full data)")
plt.legend()
plt.title("Dataset-level constraints under minibatches")
plt.show()

# %%
# What it prints is measured, not set: with the minibatch estimate the per-sample cap ends violated and the mean
# score far below 1 (the variance of the one-row estimates biases their squared penalties); with the full-data value
# and the minibatch's gradient the cap holds, the gap is met and the mean score approaches the exact 1 (its level's
# violation, 1.5 minus the mean score, approaches the least violation 0.5 from above). The default method reads
# level 1 feasible and level 2 infeasible either way, and the cap "not settled" in both at this budget (in the
# second its rows' averaged shift estimates are still above 10 tol). The full-data value is one outer iteration
# stale during an inner loop: a running mean over the epoch's minibatches is another choice.
