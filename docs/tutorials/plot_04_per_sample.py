"""
Per-sample constraints on a dataset
===================================

One multiplier per data point: declare the block's ``shape`` as the number of
rows in the dataset and give each minibatch's rows as ``(rows, index)``.
The outer update can run over the whole dataset in chunks, committed as one
outer iteration.

Reduction and :math:`\\gamma`: under ``"mean"`` (the default) a block's term is
its sum over the rows given divided by their number, an unbiased estimate of
the full-data mean from any minibatch; on the full data it is the sum form with
:math:`\\gamma/N` and :math:`\\lambda/N`. So a row's weight is :math:`\\gamma/N`,
and the stored multipliers are :math:`N` times those of the normalized problem.
"""

import matplotlib.pyplot as plt
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones

torch.manual_seed(0)
torch.set_num_threads(1)
N = 4000
X = torch.rand(N, 2) * 4 - 2
y = X.square().sum(1)  # a bowl
model = torch.nn.Sequential(torch.nn.Linear(2, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
# every prediction must stay below 2.5 (a per-sample constraint)
alm = HierarchicalALM(torch.optim.Adam(model.parameters(), lr=3e-3),
                      [ConstraintBlock("cap", cones.Nonpositive(), shape=(N,), penalty=15.0)],
                      feasibility_tol=0.2, method=IALM())  # fmt: skip

# Each inner loop ends with small steps (a cosine restarted every inner loop, through
# a stock torch LR scheduler: HierarchicalALM is a torch.optim.Optimizer): an inner
# solve with a large constant step leaves the constraint violated by its noise.
inner = 300
sched = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(alm, T_0=inner, eta_min=3e-4)
history = []
for _outer in range(12):
    for _ in range(inner):
        index = torch.randint(0, N, (256,)).unique()  # distinct row numbers
        f = model(X[index]).squeeze(1)
        lagrangian = alm.lagrangian((f - y[index]).square().mean(), {"cap": (f - 2.5, index)})
        alm.zero_grad()
        lagrangian.backward()
        alm.step()
        sched.step()
    # chunked outer update: each chunk is validated and staged, then all commit together
    with torch.no_grad(), alm.outer_update() as update:
        for chunk in torch.arange(N).split(1000):
            update.add({"cap": (model(X[chunk]).squeeze(1) - 2.5, chunk)})
    history.append(alm.report().block("cap").violation_max)

# The cap is feasible, but a 64-unit network capping a bowl at a ring is only
# approximately solved by 300 noisy Adam steps: the largest row still exceeds
# 2.5 by about 0.1 (the root-mean-square excess is far smaller), so this
# tutorial states its tolerance, 0.2, for "satisfied".
print(alm.report())
rms = alm.report().block("cap").violation_norm / N**0.5
print(f"root-mean-square violation over the {N} rows: {rms:.4f}")

# %%
# Each data point has its own multiplier (the paper's sign: :math:`\lambda \le 0`
# for ``Nonpositive``); they are nonzero where the data ask for more than the cap.
lam = alm.multipliers("cap")
fig, axes = plt.subplots(1, 2, figsize=(10, 4))
sc = axes[0].scatter(X[:, 0], X[:, 1], c=-lam, s=4, cmap="viridis")
fig.colorbar(sc, ax=axes[0], label="-λ per sample")
axes[0].set_title("per-sample multipliers")
axes[1].semilogy(history, "o-")
axes[1].set_xlabel("outer iteration")
axes[1].set_ylabel("max violation over the dataset")
fig.tight_layout()
