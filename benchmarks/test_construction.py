"""Building ALMs: the construction-time schedule checks (``check_schedules=True``, the default) against none.

A Batch of 100 three-level problems builds 100 ALMs; the checks look 10,000 outer iterations ahead (the theory's
conditions, inverted levels, penalties that leave the dtype), and the schedules' values are computed once per
schedule (the cache is emptied before each round: a fresh process).
"""

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones, schedules, weights


def fresh():
    """Forget every schedule's computed values, as a new process has none."""
    for cache in (schedules._cached, schedules._sums, schedules._leaves, weights._tensor):
        cache.cache_clear()


def build(check: bool):
    params = [torch.zeros(3, requires_grad=True) for _ in range(100)]

    def run():
        for x in params:
            HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
                ConstraintBlock("top", cones.Nonnegative(), priority=0, shape=(1,)),
                ConstraintBlock("mid", cones.Nonpositive(), priority=1, shape=(200,)),
                ConstraintBlock("low", cones.Zero(), priority=2, shape=(100,)),
            ], check_schedules=check, method=IALM())  # fmt: skip

    return run


@pytest.mark.parametrize("impl", ["unchecked", "checked"])
def test_construction(benchmark, impl):
    benchmark.group = "100 three-level ALMs built"
    benchmark.pedantic(build(impl == "checked"), setup=fresh, rounds=5, iterations=1)
