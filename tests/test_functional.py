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


def test_multiplier_step_is_the_update_and_the_shift_estimate_bit_for_bit_for_every_cone():
    g = torch.Generator().manual_seed(5)
    for cone, shape in ((cones.Nonpositive(), (7, 2)), (cones.Nonnegative(), (7,)), (cones.Zero(), (7,)),
                        (cones.SecondOrder(), (7, 3)), (cones.Box(-0.5, 0.2), (7, 2)),
                        (cones.Enlarged(cones.SecondOrder(), torch.rand(7, generator=g)), (7, 3))):  # fmt: skip
        for dtype in (torch.float32, torch.float64):
            c, lam = torch.randn(shape, generator=g, dtype=dtype), 3 * torch.randn(shape, generator=g, dtype=dtype)
            gamma = torch.tensor(2.7, dtype=dtype)
            new, shift = F.multiplier_step(c, lam, gamma, cone)
            assert torch.equal(new, F.multiplier_update(c, lam, gamma, cone)), (cone, dtype)
            assert torch.equal(shift, F.shift_estimate(c, lam, gamma, cone)), (cone, dtype)
    # by hand: z = c - lam/gamma = (1.5, -2); lam+ = -2 max(z, 0) = (-3, 0); shift = c - min(z, 0) = (1, 0)
    step = F.multiplier_step(torch.tensor([1.0, -2.0]), torch.tensor([-1.0, 0.0]), 2.0, cones.Nonpositive())
    assert step.multipliers.tolist() == [-3.0, 0.0] and step.shift.tolist() == [1.0, 0.0]


def test_multiplier_step_leaves_its_inputs_alone():
    c, lam = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([-1.0, 0.0, -4.0])
    c0, lam0 = c.clone(), lam.clone()
    F.multiplier_step(c, lam, torch.tensor(2.0), cones.Nonpositive())
    assert torch.equal(c, c0) and torch.equal(lam, lam0)
