"""lexalm's defaults at the quickstart's budget (30 outer x 200 Adam steps): what they reach, measured against the
exact lexicographic answers of tests/practical.py. The whole table over seeds and loops is benchmarks/practical.py's
(docs/source/theory.rst); here the two problems whose targets hold on every seed measured there."""

from __future__ import annotations

import pytest
import torch
from practical import PROBLEMS, outcome, train

pytestmark = pytest.mark.convergence


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_the_quickstart_keeps_its_cap_and_reports_the_floor_infeasible():
    """Three seeds: the cap (satisfiable) holds and the floor's shift is within 10% on each; no final status is
    wrong, and at least two of the three runs read both levels right. Which runs read "not settled" depends on
    the CPU's rounding (seed 0 on an AVX2 machine: the cap's fitted limit straddles tol, a late spike widens the
    floor's fit; right on the AMX machine of earlier sittings). The cap is read infeasible at no update (before
    the rule asked the violations' fit too, seed 2 read it so at updates 13-14, its shift's fit lifted by a
    spike while its violation fell toward 0)."""
    problem = PROBLEMS["quickstart"]()
    verdicts = []
    for seed in (0, 1, 2):
        _, reports = train(problem, seed=seed)
        o = outcome(problem, reports)
        assert o["above"] <= 1e-3, seed  # the cap (priority 0, satisfiable)
        assert abs(o["shift_error"]) <= 0.1, seed  # the floor's shift against sqrt(26) * 0.3
        assert o["verdict"] != "wrong", (seed, o["statuses"])
        assert "infeasible" not in [r.levels[0].status for r in reports], seed  # at no update (seed 2: 13-14)
        verdicts.append(o["verdict"])
    assert verdicts.count("right") >= 2, verdicts


def test_a_one_row_level_under_a_201_row_level_does_not_outweigh_it():
    """The row counts of the issue's example (100 | 201 | 1): both levels above the 1-row equality hold."""
    problem = PROBLEMS["mono-cap-eq"]()
    _, reports = train(problem, seed=0)
    o = outcome(problem, reports)
    assert o["above"] <= 1e-3  # (the equality's shift is 11% off on this seed: the theory page's table)
    assert o["statuses"] == ["feasible", "feasible", "infeasible"]


def test_a_noisy_feasible_level_is_never_called_infeasible():
    """The minibatch problem, seed 2: the cap's shift estimate (2e-2, the minibatches' noise on its boundary rows)
    never settles, while its violation is 0 at some updates; before the rule asked the violations' fit too, the
    cap read infeasible at updates 10-14. Now it reads not settled throughout, and the floor infeasible."""
    problem = PROBLEMS["minibatch"]()
    _, reports = train(problem, seed=2)
    assert "infeasible" not in [r.levels[0].status for r in reports]
    assert reports[-1].levels[1].status == "infeasible"
