"""Measure the hierarchical ALM's convergence on the reference cases, per schedule.

Run: python tests/convergence_table.py [--outer 1000]
Prints, per case and schedule, ||x_i - x*|| after 10, 100 and `outer` outer
iterations and the first i at which it falls below 1e-2, 1e-4, 1e-6 (float64,
LBFGS inner solves, reduction="sum"). The figures in README.md come from here.

Once a penalty reaches 1e6, the inner solves also stop when LBFGS changes the loss by less than 1e-14 of its value
(``ROUNDING``): there float64 rounding stalls the line search short of the gradient tolerance, and an outer
iteration would take thousands of evaluations (the default schedules get there after a few hundred outer
iterations).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from problems import CASES, run_alm, soc_ball_case

from lexalm import schedules as S

ROUNDING = 1e-14


def families(n: int) -> dict[str, list]:
    if n == 2:
        return {
            "paper: 15, 5/(i+1)": [S.Constant(15), S.Harmonic(5)],
            "15(i+1), 5/(i+1)": [S.Polynomial(15, 1), S.Harmonic(5)],
            "default: 15(i+1)^2, 5/(i+1)": S.default_schedules(2),
            "15(i+1)^2, 5": [S.Polynomial(15, 2), S.Constant(5)],
        }
    return {
        "0.1.0's default: 15(i+1), 15, 5/(i+1)": [S.Polynomial(15, 1), S.Constant(15), S.Harmonic(5)],
        "default: 15(i+1)^4, 15(i+1)^2, 5/(i+1)": S.default_schedules(3),
        "15(i+1)^2, 15(i+1), 5": [S.Polynomial(15, 2), S.Polynomial(15, 1), S.Constant(5)],
    }


def first_below(errs: list[float], tol: float) -> str:
    return next((str(i + 1) for i, e in enumerate(errs) if e <= tol), f">{len(errs)}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--outer", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"| case | schedule (high → low) | err@10 | err@100 | err@{args.outer} | i: 1e-2 | 1e-4 | 1e-6 |")
    print("|---|---|---|---|---|---|---|---|")
    for case in [*CASES, soc_ball_case()]:
        answer = torch.tensor(case.answer, dtype=torch.float64)
        for label, sched in families(case.num_levels).items():
            t = time.perf_counter()
            _, xs = run_alm(case, sched, args.outer, rounding=ROUNDING)
            errs = [float((x - answer).norm()) for x in xs]
            cells = [f"{errs[i]:.2e}" for i in (9, 99, args.outer - 1)]
            hits = [first_below(errs, tol) for tol in (1e-2, 1e-4, 1e-6)]
            print(f"| {case.name} | {label} | {' | '.join(cells)} | {' | '.join(hits)} |", flush=True)
            print(f"  ({time.perf_counter() - t:.1f}s)", file=sys.stderr)


if __name__ == "__main__":
    main()
