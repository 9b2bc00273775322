"""The outer update of 320,000 indexed multipliers (two blocks) against a bare tensor expression of the same math."""

import pytest
import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones

N = 320_000


def residuals():
    g = torch.Generator().manual_seed(0)
    return torch.randn(N, generator=g), torch.randn(N // 16, generator=g)


def lexalm_update():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("acc", cones.Nonpositive(), priority=1, shape=(N,)),
        ConstraintBlock("ped", cones.Nonpositive(), priority=0, penalty=15.0, shape=(N // 16,)),
    ], check_schedules=False)  # fmt: skip
    acc, ped = residuals()
    idx_acc, idx_ped = torch.arange(N), torch.arange(N // 16)

    def update():
        alm.update_multipliers({"acc": (acc, idx_acc), "ped": (ped, idx_ped)})

    return update


def bare_update():
    """Validation (finite, index range, duplicates) and the update, inline, without staging."""
    lam_acc, lam_ped = torch.zeros(N), torch.zeros(N // 16)
    acc, ped = residuals()
    idx_acc, idx_ped = torch.arange(N), torch.arange(N // 16)
    g_acc, g_ped = 5.0, 15.0

    def one(lam, c, idx, gamma):
        assert bool(torch.isfinite(c).all())
        assert int(idx.min()) >= 0 and int(idx.max()) < lam.shape[0]
        assert not bool((torch.bincount(idx, minlength=lam.shape[0]) > 1).any())
        old = lam[idx]
        z = c - old / gamma
        lam.index_copy_(0, idx, -gamma * z.clamp(min=0))

    def update():
        one(lam_acc, acc, idx_acc, g_acc)
        one(lam_ped, ped, idx_ped, g_ped)

    return update


@pytest.mark.parametrize("impl", ["bare", "lexalm"])
def test_outer_update(benchmark, impl):
    step = {"bare": bare_update, "lexalm": lexalm_update}[impl]()
    benchmark.group = "outer update, 320k + 20k indexed rows"
    benchmark(step)
