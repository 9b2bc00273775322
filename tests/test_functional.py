"""The functional core against hand-computed values."""

import torch

from lexalm import cones
from lexalm import functional as F


def test_the_functional_core_matches_a_hand_computed_example():
    # c = (1, -2), lam = (-1, 0), gamma = 2, K = R_-^2:
    # z = c - lam/gamma = (1.5, -2); d = max(z, 0) = (1.5, 0)
    c = torch.tensor([1.0, -2.0])
    lam = torch.tensor([-1.0, 0.0])
    term = F.penalty_term(c, lam, 2.0, cones.Nonpositive(), "sum")
    # (gamma/2)||d||^2 - ||lam||^2 / (2 gamma) = 2.25 - 0.25
    assert torch.isclose(term, torch.tensor(0.5 * 2 * 1.5**2 - 1 / 4))
    assert torch.isclose(F.penalty_term(c, lam, 2.0, cones.Nonpositive(), "mean"), term / 2)
    new = F.multiplier_update(c, lam, 2.0, cones.Nonpositive())
    assert torch.equal(new, torch.tensor([-3.0, 0.0]))
    # shift estimate: c - P_K(z) = (1, -2) - (0, -2) = (1, 0)
    assert torch.equal(F.shift_estimate(c, lam, 2.0, cones.Nonpositive()), torch.tensor([1.0, 0.0]))
    assert torch.equal((lam - new) / 2.0, torch.tensor([1.0, 0.0]))


def test_gradient_is_gamma_times_displacement_for_every_cone():
    g = torch.Generator().manual_seed(3)
    for cone, shape in ((cones.Nonpositive(), (6, 2)), (cones.Zero(), (6,)), (cones.SecondOrder(), (6, 3)),
                        (cones.Box(-0.5, 0.2), (6, 2))):  # fmt: skip
        c = torch.randn(shape, generator=g, dtype=torch.float64, requires_grad=True)
        lam = F.multiplier_update(
            torch.randn(shape, generator=g, dtype=torch.float64), torch.zeros(shape, dtype=torch.float64), 1.0, cone
        )
        F.penalty_term(c, lam, 3.0, cone).backward()
        d = F.penalized_displacement(c.detach(), lam, 3.0, cone)
        assert torch.allclose(c.grad, 3.0 * d, atol=1e-12), cone
        value = 1.5 * d.square().sum() - lam.square().sum() / 6
        assert torch.isclose(F.penalty_term(c.detach(), lam, 3.0, cone), value), cone


def test_penalty_term_gradient_by_hand():
    empty = torch.zeros(0, 3)
    assert F.penalty_term(empty, empty, 1.0, cones.Zero(), "mean") == 0
    c = torch.tensor([3.0], requires_grad=True)
    F.penalty_term(c, torch.zeros(1), 4.0, cones.Zero()).backward()
    assert torch.equal(c.grad, torch.tensor([12.0]))  # d/dc 2 c^2


def test_mean_reduction_is_the_sum_with_inputs_scaled_by_1_over_n():
    g = torch.Generator().manual_seed(0)
    c, lam = torch.randn(5, 2, generator=g, dtype=torch.float64), -torch.rand(5, 2, generator=g, dtype=torch.float64)
    n, gamma = c.shape[0], 3.0
    mean = F.penalty_term(c, lam, gamma, cones.Nonpositive(), "mean")
    assert torch.isclose(mean, F.penalty_term(c, lam / n, gamma / n, cones.Nonpositive(), "sum"))
    upd = F.multiplier_update(c, lam, gamma, cones.Nonpositive())
    assert torch.allclose(upd / n, F.multiplier_update(c, lam / n, gamma / n, cones.Nonpositive()))
