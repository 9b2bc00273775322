"""StagedALM with Adam inner loops against HierarchicalALM at equal steps: ``python benchmarks/staged_adam.py``.

``--outer N`` changes the budget (30 outer iterations by default), ``--methods`` picks rows by name.

The 3-level problem ``mono-cap-eq`` of tests/practical.py (a monotone level of 100 rows over a cap of 201 rows
over a one-row equality that conflicts with the cap; exact shift of the equality 0.3), 30 outer x 200 Adam steps
(lr 3e-3), three seeds. Under Adam the gradient does not vanish, so StagedALM's stages end on its calm window
(the defaults) or on ``max_stage_iterations``. Printed per run: the objective (MSE) at the end against the exact
lexicographic one in function space (cvxpy), the levels' largest violations, the equality's shift (StagedALM: the
frozen one, and the outer iteration its stage ended), the statuses.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from practical import PROBLEMS

from lexalm import IALM, ConstraintBlock, HierarchicalALM, StagedALM


def exact_mse(shift: float = 0.3) -> float:
    """The lexicographic answer's MSE over free values at the grid points: the cap and monotonicity hold, f(1) is
    as close to 0.8 as they allow (0.5), then the fit; with ``shift`` (at least 0.3), f(1) = 0.8 - shift instead:
    the least MSE that a run's own shift of the equality allows."""
    import cvxpy as cp
    import numpy as np

    x = np.linspace(-2, 2, 201)
    right, at1 = np.where(x >= 0)[0], int(np.abs(x - 1).argmin())
    f = cp.Variable(201)
    constraints = [f[right][1:] >= f[right][:-1], f <= 0.5, f[at1] == 0.8 - shift]
    return float(cp.Problem(cp.Minimize(cp.sum_squares(f - np.sin(2 * x)) / 201), constraints).solve())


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
        viol = [float((-r["mono"]).clamp(min=0).max()), float(r["cap"].clamp(min=0).max())]
    staged = isinstance(alm, StagedALM)
    s = float(alm.shift("eq").abs()) if staged and alm.stage > 2 else None if staged else float(r["eq"].abs())
    shift = "none" if s is None else f"{s:.4f}" + (f" (i = {alm.stage_ends[2]})" if staged else "")
    floor = "–" if s is None else f"{exact_mse(max(s, 0.3)):.4f}"  # (below 0.3 the cap and f(1) conflict)
    return float((f - y).square().mean()), floor, viol, shift, [lv.status for lv in alm.report().levels]


def main(argv: list[str] | None = None) -> None:
    torch.set_num_threads(1)
    makes = {
        "HierarchicalALM (defaults: ShiftAware)": lambda o, b: HierarchicalALM(o, b),
        "HierarchicalALM, method=IALM()": lambda o, b: HierarchicalALM(o, b, method=IALM()),
        "StagedALM (defaults)": lambda o, b: StagedALM(o, b),
        "StagedALM, penalty 300": lambda o, b: StagedALM(o, b, penalty=300.0),
        "StagedALM, stages of 5, objective kept": lambda o, b: StagedALM(
            o, b, max_stage_iterations=5, objective_weight=1.0
        ),
        "StagedALM, window 3": lambda o, b: StagedALM(o, b, window=3),
    }
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--outer", type=int, default=30)
    ap.add_argument("--methods", nargs="+", default=[n for n in makes if n != "StagedALM, window 3"], choices=makes)
    args = ap.parse_args(argv)
    makes = {n: makes[n] for n in args.methods}
    print(f"exact lexicographic MSE (function space): {exact_mse():.4f}; {args.outer} outer x 200 Adam steps\n")
    print("| method | seed | MSE | exact MSE at its shift | monotone violation | cap violation | "
          "equality shift (exact 0.3) | statuses |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for name, make in makes.items():
        for seed in (0, 1, 2):
            mse, floor, viol, shift, statuses = run(seed, make, outer=args.outer)
            print(f"| {name} | {seed} | {mse:.4f} | {floor} | {viol[0]:.2e} | {viol[1]:.2e} | {shift} | "
                  f"{', '.join(statuses)} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
