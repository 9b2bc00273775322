"""Convergence: outer iterations from which the error stays within 1e-2, 1e-4 and 1e-6 of the exact answer.

Every reference case and seeded random 3-level QPs, for the paper's schedule and each schedule family lexalm
ships, with (near) exact inner solves (LBFGS, float64), budget 1000; and :class:`lexalm.StagedALM` (penalty
1e3, Newton inner solves, budget 100), also on six random problems whose infeasible level touches a curved one and
on twenty differential-IK stacks of a 7-joint arm (``problems.ik_case``).
The iteration counts go to the benchmark's ``extra_info`` (``benchmarks/run.py`` prints them); a run that does
not get there within the budget says so. With ``--benchmark-disable`` (the CI smoke run) the budget is 5 outer
iterations.
"""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from problems import CASES, ik_case, random_case, reached, run_alm, run_staged, soc_ball_case, touching_case

from lexalm import schedules as S

BUDGET = 1000
STAGED_BUDGET = 100
STAGED = "staged, penalty 1e3"
TOLS = (1e-2, 1e-4, 1e-6)


def families(levels: int) -> dict:
    if levels == 2:
        return {
            "paper 15 | 5/(i+1)": [S.Constant(15), S.Harmonic(5)],
            "polynomial 15(i+1) | 5/(i+1)": [S.Polynomial(15, 1), S.Harmonic(5)],
            "default 15(i+1)^2 | 5/(i+1)": S.default_schedules(2),
            "polynomial 15(i+1)^2 | 5": [S.Polynomial(15, 2), S.Constant(5)],
            "geometric 15*1.5^i cap 1e4 | 5": [S.Geometric(15, 1.5, cap=1e4), S.Constant(5)],
        }
    return {
        "0.1.0's default 15(i+1) | 15 | 5/(i+1)": [S.Polynomial(15, 1), S.Constant(15), S.Harmonic(5)],
        "default 15(i+1)^4 | 15(i+1)^2 | 5/(i+1)": S.default_schedules(3),
        "polynomial 15(i+1)^2 | 15(i+1) | 5": [S.Polynomial(15, 2), S.Polynomial(15, 1), S.Constant(5)],
        "geometric caps 1e4 | 1e3 | 5": [S.Geometric(15, 1.5, cap=1e4), S.Geometric(15, 1.2, cap=1e3), S.Constant(5)],
    }


PROBLEMS = {c.name: c for c in [*CASES, soc_ball_case()]}
RUNS = [(name, label) for name, case in PROBLEMS.items() for label in families(case.num_levels)]
RUNS += [(f"qp3-{seed}", label) for seed in range(3) for label in families(3)]
TOUCHING = {c.name: c for c in (touching_case(seed, soc) for seed in range(3) for soc in (False, True))}
IK = {c.name: c for c in (ik_case(seed) for seed in range(20))}
RUNS += [(name, STAGED) for name in [*PROBLEMS, "qp3-0", "qp3-1", "qp3-2", *TOUCHING, *IK]]


@pytest.mark.parametrize("problem, schedule", RUNS, ids=[f"{p}:{s.split()[0]}" for p, s in RUNS])
def test_convergence(benchmark, problem, schedule):
    case = {**PROBLEMS, **TOUCHING, **IK}.get(problem) or random_case(int(problem.split("-")[1]), 3)
    budget = 5 if benchmark.disabled else STAGED_BUDGET if schedule == STAGED else BUDGET
    answer = torch.tensor(case.answer, dtype=torch.float64)
    errs: list[float] = []

    def run():
        if schedule == STAGED:
            _, xs = run_staged(case, budget)
        else:
            _, xs = run_alm(case, families(case.num_levels)[schedule], budget)
        errs[:] = [float((x - answer).norm()) for x in xs]

    benchmark.group = "convergence"
    benchmark.pedantic(run, rounds=1, iterations=1)
    hits = {f"{t:g}": reached(errs, t) or f">{budget}" for t in TOLS}
    benchmark.extra_info.update({"problem": problem, "schedule": schedule, "final_error": errs[-1], **hits})
