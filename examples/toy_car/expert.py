"""The expert: pure pursuit with curvature-dependent speed tracking, OU noise, emergency braking.

Nominal: steer toward the point ``lookahead`` ahead on the outer lane
(``tau = clip(2 L sin(alpha) / l_d, +-tau_limit)``), track
``v_ref = min(v_max, sqrt(lat_acc / kappa))`` with ``kappa`` the largest
centerline curvature over the preview, ``a = clip(gain (v_ref - v), +-accel_limit)``,
both channels perturbed by Ornstein-Uhlenbeck noise. While the pedestrian is
visible: ``tau = 0`` and a constant braking value drawn per rollout from
``brake_range`` until ``v < stop_speed``, then hold at rest; after it has gone,
drive on.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from .config import EnvConfig, ExpertConfig
from .env import make_track


class Expert:
    """A stateful batched policy: call it on the env's tensordict; it writes ``action``.

    Its noise and braking draws restart for every row whose ``step_count`` is 0.
    """

    def __init__(self, cfg: ExpertConfig, env_cfg: EnvConfig, seed: int = 0, device: str = "cpu") -> None:
        self.cfg, self.env_cfg = cfg, env_cfg
        self.track = make_track(env_cfg)
        self.rng = torch.Generator(device=device).manual_seed(seed)
        self.noise: torch.Tensor | None = None
        self.brake: torch.Tensor | None = None

    def _restart(self, fresh: torch.Tensor, like: torch.Tensor) -> None:
        cfg = self.cfg
        B = like.shape[0]
        std = torch.tensor([cfg.ou_std_a, cfg.ou_std_tau], dtype=like.dtype, device=like.device)
        noise = torch.randn((B, 2), generator=self.rng, dtype=like.dtype, device=like.device) * std
        lo, hi = cfg.brake_range
        brake = lo + (hi - lo) * torch.rand((B,), generator=self.rng, dtype=like.dtype, device=like.device)
        if self.noise is None or self.noise.shape[0] != B:
            self.noise, self.brake = noise, brake
        else:
            self.noise = torch.where(fresh.unsqueeze(-1), noise, self.noise)
            self.brake = torch.where(fresh, brake, self.brake)

    def nominal(self, state: torch.Tensor, progress: torch.Tensor) -> torch.Tensor:
        cfg, ec = self.cfg, self.env_cfg
        x, y, psi, v = state.unbind(-1)
        tx, ty = self.track.point(progress + cfg.lookahead, ec.lane_offset)
        dx, dy = tx - x, ty - y
        ld = torch.hypot(dx, dy).clamp(min=1e-6)
        sin_alpha = (-torch.sin(psi) * dx + torch.cos(psi) * dy) / ld
        tau = (2 * ec.wheelbase * sin_alpha / ld).clamp(-cfg.tau_limit, cfg.tau_limit)
        kappa = self.track.max_curvature_ahead(progress, cfg.preview)
        v_ref = torch.where(kappa > 0, (cfg.lat_acc / kappa.clamp(min=1e-9)).sqrt(), torch.full_like(v, math.inf))
        v_ref = v_ref.clamp(max=cfg.v_max)
        a = (cfg.speed_gain * (v_ref - v)).clamp(-cfg.accel_limit, cfg.accel_limit)
        return torch.stack([a, tau], -1)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        cfg = self.cfg
        state = td.get("state")
        fresh = td.get("step_count").squeeze(-1) == 0
        self._restart(fresh, state)
        action = self.nominal(state, td.get("progress").squeeze(-1)) + self.noise
        theta, dt = cfg.ou_theta, self.env_cfg.dt
        std = torch.tensor([cfg.ou_std_a, cfg.ou_std_tau], dtype=state.dtype, device=state.device)
        eps = torch.randn(self.noise.shape, generator=self.rng, dtype=state.dtype, device=state.device)
        self.noise = self.noise - theta * self.noise * dt + std * math.sqrt(2 * theta * dt) * eps
        visible = td.get("ped_visible").squeeze(-1)
        v = state[..., 3]
        brake = torch.where(v >= cfg.stop_speed, self.brake, -v / dt)  # then hold at rest
        emergency = torch.stack([brake, torch.zeros_like(brake)], -1)
        td.set("action", torch.where(visible.unsqueeze(-1), emergency, action))
        return td
