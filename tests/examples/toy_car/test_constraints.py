import torch

from examples.toy_car.config import ConstraintConfig
from examples.toy_car.constraints import braking_bound, braking_residual, total_acc_residual


def test_total_acceleration_by_hand():
    # a = 2, tau = 0.1, v = 1.5, L = 0.3: 4 + (2.25 / 0.3 * 0.1)^2 - 6.25 = 4 + 0.5625 - 6.25
    r = total_acc_residual(torch.tensor([[2.0, 0.1]]), torch.tensor([1.5]), 0.3, ConstraintConfig())
    assert torch.allclose(r, torch.tensor([-1.6875]))


def test_braking_constraint_matches_hand_computed_values():
    cfg = ConstraintConfig()
    v, d = torch.tensor([2.0, 2.0, 0.0, 1.0]), torch.tensor([0.8, 0.1, 0.5, -0.2])
    # 4 / 1.6 = 2.5; 4 / 0.2 = 20 -> clipped to 4; v = 0 -> 0; d <= 0 -> floored -> clipped
    assert torch.allclose(braking_bound(v, d, cfg), torch.tensor([-2.5, -4.0, 0.0, -4.0]))
    res = braking_residual(torch.tensor([[-2.0, 0.3], [-4.5, 0.0], [0.1, 0.0], [-1.0, 0.0]]), v, d, cfg)
    assert torch.allclose(res, torch.tensor([0.5, -0.5, 0.1, 3.0]))
