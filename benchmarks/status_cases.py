"""The status rule on 1-D problems with exact inner solves, the cases the theory page quotes:
``python benchmarks/status_cases.py``. One letter per outer update (F feasible, I infeasible, - not settled), per
level, beside the truth; lexalm's defaults, LBFGS to convergence, float64, 30 outer iterations."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from problems import exact_1d

from lexalm import cones

LE, GE = cones.Nonpositive(), cones.Nonnegative()
CASES = [  # name, levels [(cone, offset)]: x - offset in the cone, objective, the truth per level
    ("x <= 100 | x >= 0, (x + 10)^2", [(LE, 100.0), (GE, 0.0)], lambda x: (x + 10).square().sum(), "FF"),
    ("x <= 1 | x >= 2 | x <= 1, x^2", [(LE, 1.0), (GE, 2.0), (LE, 1.0)], lambda x: x.square().sum(), "FIF"),
    ("x <= 0 | x >= 0.03, 1e4 (x - 1)^2", [(LE, 0.0), (GE, 0.03)], lambda x: 1e4 * (x - 1).square().sum(), "FI"),
    ("x <= 0 | x >= 0.002, (x + 1)^2", [(LE, 0.0), (GE, 0.002)], lambda x: (x + 1).square().sum(), "FI"),
    ("x <= 0 | x >= -5e-4, 100 (x + 1)^2", [(LE, 0.0), (GE, -5e-4)], lambda x: 100 * (x + 1).square().sum(), "FF"),
]
LETTER = {"feasible": "F", "infeasible": "I", "not settled": "-", "unknown": "?"}


def main() -> None:
    torch.set_num_threads(1)
    for name, levels, objective, truth in CASES:
        print(name)
        for k, statuses in enumerate(exact_1d(levels, objective)):
            print(f"  level {k} (truth {truth[k]}): {''.join(LETTER[s] for s in statuses)}")


if __name__ == "__main__":
    main()
