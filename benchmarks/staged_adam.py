"""StagedALM with Adam inner loops against HierarchicalALM at equal steps: ``python benchmarks/staged_adam.py``.

The 3-level problem ``mono-cap-eq`` of tests/practical.py (a monotone level of 100 rows over a cap of 201 rows
over a one-row equality that conflicts with the cap; exact shift of the equality 0.3), 30 outer x 200 Adam steps
(lr 3e-3), three seeds. StagedALM's stages cannot settle by evidence under Adam (the gradient does not vanish),
so they end on ``max_stage_iterations`` (5 each, then 15 on the shifted problem). Printed per run: the objective
(MSE) at the end, the levels' largest violations, the equality's frozen shift, the statuses.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from practical import PROBLEMS

from lexalm import ConstraintBlock, HierarchicalALM, StagedALM


def run(seed: int, make, outer: int = 30, inner: int = 200):
    p = PROBLEMS["mono-cap-eq"]()
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
    blocks = [ConstraintBlock(n, c, priority=k, shape=(m,)) for k, lv in enumerate(p.levels) for n, c, m in lv]
    alm = make(torch.optim.Adam(model.parameters(), lr=3e-3), blocks)
    y = torch.sin(2 * p.x).squeeze(1)
    for _ in range(outer):
        for _ in range(inner):
            f = model(p.x).squeeze(1)
            lag = alm.lagrangian((f - y).square().mean(), p.residuals(f))
            alm.zero_grad()
            lag.backward()
            alm.step()
        with torch.no_grad():
            alm.update_multipliers(p.residuals(model(p.x).squeeze(1)))
    with torch.no_grad():
        f = model(p.x).squeeze(1)
        r = p.residuals(f)
        viol = [float((-r["mono"]).clamp(min=0).max()), float(r["cap"].clamp(min=0).max()), float(r["eq"].abs())]
    return float((f - y).square().mean()), viol, [lv.status for lv in alm.report().levels]


def main() -> None:
    torch.set_num_threads(1)
    staged = dict(max_stage_iterations=5, objective_weight=1.0)
    makes = {
        "HierarchicalALM (defaults)": lambda o, b: HierarchicalALM(o, b),
        "StagedALM, stages of 5, objective kept": lambda o, b: StagedALM(o, b, **staged),
        "StagedALM, stages of 5, penalty 100": lambda o, b: StagedALM(o, b, **staged, penalty=100.0),
    }
    print("| method | seed | MSE | monotone violation | cap violation | equality shift (exact 0.3) | statuses |")
    print("|---|---|---|---|---|---|---|")
    for name, make in makes.items():
        for seed in (0, 1, 2):
            mse, viol, statuses = run(seed, make)
            print(f"| {name} | {seed} | {mse:.4f} | {viol[0]:.2e} | {viol[1]:.2e} | {viol[2]:.3f} | "
                  f"{', '.join(statuses)} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
