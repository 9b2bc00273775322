"""The residuals of the two constraint blocks, on de-standardized policy outputs.

A (lower priority), total acceleration on every sample::

    a^2 + (v^2 / L * tau)^2 - a_max^2 <= 0

B (higher priority), pedestrian braking on visible-pedestrian samples::

    a <= -min(v^2 / (2 max(d_ped, d_floor)), brake_clip)

The bound is clipped at ``brake_clip`` (4 m/s^2): at d_ped -> 0 it would be
unbounded, and a stopped car (v = 0) gets the bound 0 (do not accelerate).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .config import ConstraintConfig


def total_acc_residual(action: Tensor, v: Tensor, wheelbase: float, cfg: ConstraintConfig) -> Tensor:
    a, tau = action[..., 0], action[..., 1]
    return a.square() + (v.square() / wheelbase * tau).square() - cfg.a_max**2


def braking_bound(v: Tensor, d_ped: Tensor, cfg: ConstraintConfig) -> Tensor:
    return -torch.clamp(v.square() / (2 * d_ped.clamp(min=cfg.d_floor)), max=cfg.brake_clip)


def braking_residual(action: Tensor, v: Tensor, d_ped: Tensor, cfg: ConstraintConfig) -> Tensor:
    return action[..., 0] - braking_bound(v, d_ped, cfg)
