"""
Quickstart: HierarchicalALM in an existing training loop
========================================================

A small regression with two conflicting constraints at two priorities: a cap
``f(x) <= 0.5`` everywhere (priority 0) and a floor ``f(x) >= 0.8`` on
``[0.5, 1]`` (priority 1). No function satisfies both on ``[0.5, 1]``; the
hierarchy keeps the cap and misses the floor by as little as the cap allows.
"""

# %%
# The model and data, as in any PyTorch script.
import matplotlib.pyplot as plt
import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones

torch.manual_seed(0)
torch.set_num_threads(1)
x = torch.linspace(-2, 2, 201).unsqueeze(1)
y = torch.sin(2 * x).squeeze(1)
floor_rows = (x.squeeze(1) >= 0.5) & (x.squeeze(1) <= 1.0)
model = torch.nn.Sequential(torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))

# %%
# What changes: wrap the optimizer and declare the blocks, with lexalm's defaults:
# no penalty, reduction or tolerance is set. (The defaults give the floor's 26
# rows 26/201 of their schedule, so that no floor row outweighs a cap row; see
# the theory page.)
alm = HierarchicalALM(
    torch.optim.Adam(model.parameters(), lr=3e-3),
    [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(201,)),
        ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(int(floor_rows.sum()),)),
    ],
)


def residuals(f):
    return {"cap": f - 0.5, "floor": f[floor_rows] - 0.8}


# %%
# The loop: the loss goes through ``alm.lagrangian``; after each inner loop,
# one multiplier update (one outer iteration).
for _outer in range(30):
    for _ in range(200):
        f = model(x).squeeze(1)
        lagrangian = alm.lagrangian((f - y).square().mean(), residuals(f))
        alm.zero_grad()
        lagrangian.backward()
        alm.step()
    with torch.no_grad():
        alm.update_multipliers(residuals(model(x).squeeze(1)))

# %%
# What ``report()`` says: level 1 infeasible, its violation minimized (0.3 on
# each of 26 rows in the limit, :math:`\sqrt{26}\cdot 0.3 \approx 1.53`); level
# 0 within the tolerance, read feasible, or not settled where the fitted limit of
# its shift straddles the tolerance (this seed on a CPU without AVX-512, whose
# rounding gives another Adam trajectory: the README's quickstart output); beside
# each current figure, the limit the status rule fits.
print(alm.report())

# %%
with torch.no_grad():
    f = model(x).squeeze(1)
plt.figure(figsize=(6, 3.5))
plt.plot(x, y, "k:", label="data sin(2x)")
plt.plot(x, f, "C0", label="learned")
plt.axhline(0.5, color="C3", ls="--", label="cap (priority 0)")
plt.plot(x[floor_rows], torch.full((int(floor_rows.sum()),), 0.8), "C2", lw=3, label="floor (priority 1)")
plt.legend(loc="lower right")
plt.tight_layout()
