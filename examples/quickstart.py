"""Quickstart: a regression with two conflicting constraints at two priorities.

Fit y = sin(2x) on [-2, 2] with a small MLP, subject to
  priority 0 ("cap"):   f(x) <= 0.5 everywhere               (a hard limit)
  priority 1 ("floor"): f(x) >= 0.8 wherever 0.5 <= x <= 1   (a wish that conflicts with the cap)
No f satisfies both on [0.5, 1]. The hierarchical ALM keeps the cap and misses
the floor by as little as the cap allows: f = 0.5 there, 0.3 short on each row.

Run: python examples/quickstart.py
"""

import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones

torch.manual_seed(0)
torch.set_num_threads(1)  # small networks run fastest on one thread
x = torch.linspace(-2, 2, 201).unsqueeze(1)
y = torch.sin(2 * x).squeeze(1)
floor_rows = (x.squeeze(1) >= 0.5) & (x.squeeze(1) <= 1.0)

model = torch.nn.Sequential(torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
opt = torch.optim.Adam(model.parameters(), lr=3e-3)
alm = HierarchicalALM(
    opt,
    [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(201,)),
        ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(int(floor_rows.sum()),)),
    ],
)


def residuals(f: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"cap": f - 0.5, "floor": f[floor_rows] - 0.8}


for _outer in range(30):  # outer iterations: one multiplier update each
    for _ in range(200):  # the usual training loop, with the loss replaced by the Lagrangian
        f = model(x).squeeze(1)
        loss = (f - y).square().mean()
        lagrangian = alm.lagrangian(loss, residuals(f))
        alm.zero_grad()
        lagrangian.backward()
        alm.step()
    with torch.no_grad():
        alm.update_multipliers(residuals(model(x).squeeze(1)))

print(alm.report())
with torch.no_grad():
    f = model(x).squeeze(1)
lo, hi = f[floor_rows].min(), f[floor_rows].max()
print(f"max f: {f.max():.3f} (cap 0.5); f on [0.5, 1]: {lo:.3f} to {hi:.3f} (floor 0.8)")
