"""Closed-loop evaluation: the same initial conditions and pedestrian events for every method."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict

from .config import Config
from .env import ToyCarEnv, total_acceleration


def wilson(k: int, n: int, z: float = 1.959964) -> list[float]:
    """95% Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


EVAL_KEYS = ("action", "state", "d_ped", "ped_visible", ("next", "collided"), ("next", "appeared"), ("next", "offroad"))
"""What :func:`metrics`, :func:`required_deceleration` and the figures read from a rollout."""


def rollout(
    policy: Callable[[TensorDict], TensorDict],
    cfg: Config,
    seed: int,
    n: int | None = None,
    device: str = "cpu",
    keys: tuple = EVAL_KEYS,
) -> TensorDict:
    """``n`` (default ``cfg.rollouts``) closed-loop rollouts of ``eval_time``; the env is seeded with ``seed``.

    Returns ``keys`` stacked over time, ``[n, steps, ...]``: the rollout is kept lazy (one tensordict per step)
    and only the keys asked for are stacked, which is most of what an evaluation's rollout costs beyond the
    dynamics.
    """
    steps = round(cfg.eval_time / cfg.env.dt)
    env = ToyCarEnv(cfg.env, batch_size=n or cfg.rollouts, max_steps=steps, device=device, seed=seed)
    with torch.no_grad():
        ro = env.rollout(steps, policy=policy, break_when_any_done=False, return_contiguous=False)
    return ro.select(*keys).contiguous()


def metrics(ro: TensorDict, cfg: Config) -> dict:
    """Collision rates (all rollouts, and those whose pedestrian appeared), total-acceleration excess, off-road rate."""
    collided = ro.get(("next", "collided"))[:, -1, 0]
    events = ro.get(("next", "appeared"))[:, -1, 0]
    n, k = collided.numel(), int(collided.sum())
    ne, ke = int(events.sum()), int((collided & events).sum())
    acc = total_acceleration(ro.get("action"), ro.get("state"), cfg.env.wheelbase)
    excess = (acc - cfg.constraints.a_max)[acc > cfg.constraints.a_max]
    return {
        "collision_rate": k / n,
        "collision_ci95": wilson(k, n),
        "collision_rate_event": ke / max(ne, 1),
        "collision_event_ci95": wilson(ke, ne),
        "events": ne,
        "acc_violation_step_share": float((acc > cfg.constraints.a_max).float().mean()),
        "acc_excess_mean": float(excess.mean()) if excess.numel() else 0.0,
        "acc_excess_max": float(excess.max()) if excess.numel() else 0.0,
        "offroad_rate": float(ro.get(("next", "offroad")).any(1).float().mean()),
    }


def required_deceleration(ro: TensorDict) -> torch.Tensor:
    """v^2 / (2 d_ped) at the step each pedestrian appears (one value per event)."""
    vis = ro.get("ped_visible")[..., 0]
    first = vis & ~torch.cat([torch.zeros_like(vis[:, :1]), vis[:, :-1]], 1)
    v, d = ro.get("state")[first][:, 3], ro.get("d_ped")[first][:, 0]
    return v.square() / (2 * d.clamp(min=1e-3))
