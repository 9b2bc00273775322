"""The paper's IALM (``method=IALM()``, its default schedules) and lexalm's default at the quickstart's budget (30
outer x 200 Adam steps): what they reach, measured against the exact lexicographic answers of tests/practical.py.
The whole table over seeds and loops is benchmarks/practical.py's (docs/source/theory.rst)."""

from __future__ import annotations

import statistics

import pytest
import torch
from practical import PROBLEMS, outcome, train

from lexalm import IALM

pytestmark = pytest.mark.convergence


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_the_paper_method_reads_the_quickstart_s_hierarchy_on_three_seeds():
    """Three seeds: the cap (satisfiable) holds and the floor's shift is within 10% on each; no final status is
    wrong, and at least two of the three runs read both levels right. Which runs read "not settled" depends on
    the CPU's rounding (seed 0 on an AVX2 machine: the cap's fitted limit straddles tol, a late spike widens the
    floor's fit; right on the AMX machine of earlier sittings). The cap is read infeasible at no update (before
    the rule asked the violations' fit too, seed 2 read it so at updates 13-14, its shift's fit lifted by a
    spike while its violation fell toward 0)."""
    problem = PROBLEMS["quickstart"]()
    verdicts = []
    for seed in (0, 1, 2):
        _, reports, _ = train(problem, seed=seed, method=IALM())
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
    _, reports, _ = train(problem, seed=0, method=IALM())
    o = outcome(problem, reports)
    assert o["above"] <= 1e-3  # (the equality's shift is 11% off on this seed: the theory page's table)
    assert o["statuses"] == ["feasible", "feasible", "infeasible"]


def test_a_noisy_feasible_level_is_never_called_infeasible():
    """The minibatch problem, seed 2: the cap's shift estimate (2e-2, the minibatches' noise on its boundary rows)
    never settles, while its violation is 0 at some updates; before the rule asked the violations' fit too, the
    cap read infeasible at updates 10-14. Now it reads not settled throughout, and the floor infeasible."""
    problem = PROBLEMS["minibatch"]()
    _, reports, _ = train(problem, seed=2, method=IALM())
    assert "infeasible" not in [r.levels[0].status for r in reports]
    assert reports[-1].levels[1].status == "infeasible"


def test_the_default_s_multipliers_stop_growing_once_the_floor_s_shift_is_frozen():
    """lexalm's default (ShiftAware) on the quickstart, three seeds: the floor's shift within 10% of sqrt(26) 0.3 and
    read infeasible, no final status wrong, and once the floor is certified and shifted the multipliers are flat over
    the run's last third (the paper's IALM's grow every update: by 4-9% per 10 updates on these problems). What it
    does not reach here is in benchmarks/practical.py's table (docs/source/theory.rst): the cap at 1e-3 on every
    seed, the objective within 2%."""
    problem = PROBLEMS["quickstart"]()
    for seed in (0, 1, 2):
        alm, reports, _ = train(problem, seed=seed)
        o = outcome(problem, reports)
        assert abs(o["shift_error"]) <= 0.1, seed
        assert o["verdict"] != "wrong" and o["statuses"][1] == "infeasible", (seed, o["statuses"])
        frozen = [i for level, i, _ in alm.method_state.ladder.freezes if level == 1]
        assert frozen and frozen[0] <= 20, (seed, alm.method_state.ladder.freezes)
        assert flat(reports), seed
    _, paper, _ = train(problem, seed=0, method=IALM())
    assert growing(paper, 11)  # the paper's method, for contrast: its multipliers grow to the end


def flat(reports: list) -> bool:
    """Whether the multipliers' norm (both levels) is flat over the last third of the run: its median over the last 5
    updates within 10% of its median over the 5 before (after the freeze the levels' multipliers start again from 0
    and settle; a median, as one noisy update can spike it)."""
    norms = [sum(lv.multiplier_norm for lv in r.levels) for r in reports]
    return statistics.median(norms[-5:]) <= 1.1 * statistics.median(norms[-10:-5])


def growing(reports: list, frozen: int) -> bool:
    """Whether the multipliers' norm (both levels) over the last 5 updates is above 1.1 times its mean over updates
    frozen + 4 to frozen + 8 (after a freeze the level's multipliers start again from 0 and settle)."""
    norms = [sum(lv.multiplier_norm for lv in r.levels) for r in reports]
    return sum(norms[-5:]) / 5 > 1.1 * sum(norms[frozen + 3 : frozen + 8]) / 5
