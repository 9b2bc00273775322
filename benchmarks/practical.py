"""Priorities at the quickstart's budget, lexalm's default or the paper's IALM: the tables of docs/source/theory.rst.

``python benchmarks/practical.py [--seeds 0 1 2]``: every problem of ``tests/practical.py``, constant learning rate
and a cosine within every inner loop, one row per problem, seed and loop: the largest violation of the levels above
the lowest infeasible one (target <= 1e-3), the lowest infeasible level's shift against the exact one (target within
10%), the final objective against the exact lexicographic one (cvxpy in function space; target within 2%), the final
statuses and how often a status changed after outer iteration 10. About 7 s per run, one thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from practical import PROBLEMS, outcome, train

from lexalm import IALM


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--method", choices=["default", "ialm"], default="default",
                    help="lexalm's default (ShiftAware) or the paper's IALM with its default schedules")  # fmt: skip
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    kw = {"method": IALM()} if args.method == "ialm" else {}
    print(f"method: {args.method}\n")
    print("| problem | loop | seed | violation above (<= 1e-3) | shift error (<= 10%) | objective error (<= 2%) | "
          "final statuses | changes after i = 10 |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    start = time.perf_counter()
    for name in args.problems:
        for anneal in (False, True):
            for seed in args.seeds:
                problem = PROBLEMS[name]()
                _, reports, objective = train(problem, seed=seed, anneal=anneal, **kw)
                o = outcome(problem, reports, objective)
                ok_o = "✓" if abs(o["objective_error"]) <= 0.02 else "✗"
                ok = "✓" if o["above"] <= 1e-3 else "✗"
                ok_s = "✓" if abs(o["shift_error"]) <= 0.1 else "✗"
                right = {"right": "", "undecided": " (undecided)", "wrong": " (WRONG)"}[o["verdict"]]
                print(f"| {name} | {'cosine' if anneal else 'constant'} | {seed} | {o['above']:.2e} {ok} | "
                      f"{100 * o['shift_error']:+.1f}% {ok_s} | {100 * o['objective_error']:+.1f}% {ok_o} | "
                      f"{', '.join(o['statuses'])}{right} | "
                      f"{o['changes_after_10']} |", flush=True)  # fmt: skip
    print(f"\n({time.perf_counter() - start:.0f} s, torch {torch.__version__}, 1 thread)")


if __name__ == "__main__":
    main()
