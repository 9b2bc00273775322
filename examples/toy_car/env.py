"""The toy-car environment: a kinematic bicycle on a stadium track with a pedestrian event (a torchrl ``EnvBase``).

State ``(x, y, psi, v)`` of the rear axle, control ``(a, tau)`` with
``tau = tan(delta)``; explicit Euler with ``dt``::

    x' = v cos psi,  y' = v sin psi,  psi' = v tau / L,  v' = a   (v clipped at >= 0)

A pedestrian event is drawn per rollout. When it is active and the progress gap
from the car's front-edge midpoint to the pedestrian falls to the trigger
distance, the pedestrian (a disk on the outer lane's centre) appears and stays
visible for ``visible_time``. Everything the dynamics need is in the
tensordict, so the env is stateless between calls apart from its RNG.

Keys (all with batch dims ``[B]``): ``observation`` (normalized state,
``cos psi``, ``sin psi`` and a one-hot visibility: 7 values), ``state`` (raw),
``d_ped`` (free distance from the front-edge midpoint to the disk, with the
radius margin), ``ped_visible``, ``collision`` (the car's rectangle overlaps the
disk this step), ``collided`` (ever, in this trajectory: auto-resets never lose
it, it is in the final step's ``next``), ``offroad``, ``progress``, ``lateral``,
and the event bookkeeping ``event``, ``appeared``, ``ped_steps_left``,
``step_count``. ``reward`` is ``-collision``; ``terminated`` is always False,
``truncated`` is set at ``max_steps``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .config import EnvConfig
from .track import Track

OBS_DIM = 7


def make_track(cfg: EnvConfig) -> Track:
    return Track(cfg.straight, cfg.radius)


def pedestrian_xy(cfg: EnvConfig, track: Track) -> tuple[float, float]:
    s = torch.tensor(cfg.straight + track.arc + cfg.ped_progress_into_top, dtype=torch.float64)
    x, y = track.point(s, cfg.lane_offset)
    return float(x), float(y)


def bicycle_step(state: Tensor, action: Tensor, dt: float, wheelbase: float) -> Tensor:
    """One explicit-Euler step of the kinematic bicycle; ``state (..., 4)``, ``action (..., 2)``."""
    x, y, psi, v = state.unbind(-1)
    a, tau = action.unbind(-1)
    return torch.stack(
        [
            x + v * torch.cos(psi) * dt,
            y + v * torch.sin(psi) * dt,
            psi + v * tau / wheelbase * dt,
            (v + a * dt).clamp(min=0.0),
        ],
        -1,
    )


Heading = tuple[Tensor, Tensor]
"""``(cos psi, sin psi)`` of a state, computed once per step and shared by the functions below."""


def heading(state: Tensor) -> Heading:
    psi = state[..., 2]
    return torch.cos(psi), torch.sin(psi)


def front_midpoint(state: Tensor, cfg: EnvConfig, cs: Heading | None = None) -> tuple[Tensor, Tensor]:
    c, s = cs or heading(state)
    reach = cfg.wheelbase + cfg.front_overhang
    return state[..., 0] + reach * c, state[..., 1] + reach * s


def free_distance(
    state: Tensor, cfg: EnvConfig, ped: tuple[float, float], front: tuple[Tensor, Tensor] | None = None
) -> Tensor:
    """d_ped: distance from the front-edge midpoint to the pedestrian's centre, minus (1 + margin) radius."""
    fx, fy = front or front_midpoint(state, cfg)
    return torch.hypot(fx - ped[0], fy - ped[1]) - (1 + cfg.ped_margin) * cfg.ped_radius


def overlaps(state: Tensor, cfg: EnvConfig, ped: tuple[float, float], cs: Heading | None = None) -> Tensor:
    """Whether the car's rectangle overlaps the pedestrian's disk (the nearest rectangle point to the centre)."""
    x, y = state[..., 0], state[..., 1]
    dx, dy = ped[0] - x, ped[1] - y
    c, s = cs or heading(state)
    u, w = c * dx + s * dy, -s * dx + c * dy  # the centre in the car's frame
    uc = u.clamp(-cfg.rear_overhang, cfg.wheelbase + cfg.front_overhang)
    wc = w.clamp(-cfg.car_width / 2, cfg.car_width / 2)
    return torch.hypot(u - uc, w - wc) < cfg.ped_radius


def normalize(state: Tensor, visible: Tensor, cfg: EnvConfig, cs: Heading | None = None) -> Tensor:
    """The policy's input: (x, y) over the track's half extents, cos psi, sin psi, (v - 1.5)/0.5, one-hot visibility."""
    x, y, _, v = state.unbind(-1)
    c, s = cs or heading(state)
    half_x, half_y = cfg.straight / 2 + cfg.radius + cfg.road_half_width, cfg.radius + cfg.road_half_width
    vis = visible.to(state.dtype).squeeze(-1)
    return torch.stack([x / half_x, y / half_y, c, s, (v - 1.5) / 0.5, 1 - vis, vis], -1)


class ToyCarEnv(EnvBase):
    """Batched toy-car environment.

    Args:
        cfg: The environment's parameters.
        batch_size: Number of cars ``B`` (any).
        max_steps: Steps before ``truncated``.
        device: ``"cpu"`` or ``"cuda"``.
        seed: Seeds the env's generator (initial conditions and events).
    """

    def __init__(
        self,
        cfg: EnvConfig | None = None,
        batch_size: int = 1,
        max_steps: int = 260,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.cfg = cfg or EnvConfig()
        self.track = make_track(self.cfg)
        self.ped = pedestrian_xy(self.cfg, self.track)
        self.ped_progress = self.cfg.straight + self.track.arc + self.cfg.ped_progress_into_top
        self.max_steps = max_steps
        self.visible_steps = round(self.cfg.visible_time / self.cfg.dt)
        self.rng = torch.Generator(device=self.device)
        self._make_specs()
        self._set_seed(seed)

    def _make_specs(self) -> None:
        B = self.batch_size
        f, dev = torch.get_default_dtype(), self.device

        def flag() -> Categorical:
            return Categorical(2, shape=(*B, 1), dtype=torch.bool, device=dev)

        def real(n: int = 1) -> Unbounded:
            return Unbounded(shape=(*B, n), dtype=f, device=dev)

        def count() -> Unbounded:
            return Unbounded(shape=(*B, 1), dtype=torch.int64, device=dev)

        self.observation_spec = Composite(
            observation=real(OBS_DIM), state=real(4), d_ped=real(), progress=real(), lateral=real(),
            ped_visible=flag(), collision=flag(), collided=flag(), offroad=flag(),
            event=flag(), appeared=flag(), ped_steps_left=count(), step_count=count(),
            shape=B, device=dev,
        )  # fmt: skip
        lim = torch.tensor([self.cfg.max_accel, self.cfg.max_tau], dtype=f, device=dev)
        self._action_limit = lim
        self.action_spec = Bounded(low=-lim.expand(*B, 2), high=lim.expand(*B, 2), shape=(*B, 2), dtype=f, device=dev)
        self.reward_spec = real()
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=B, device=dev)

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(int(seed) if seed is not None else 0)

    # -- what a transition outputs for a new state, shared by reset and step
    def _observe(
        self, state: Tensor, event: Tensor, appeared: Tensor, left: Tensor, collided: Tensor
    ) -> dict[str, Tensor]:
        """The observation keys and the pedestrian's bookkeeping at ``state``.

        The pedestrian appears once, when the progress gap from the front-edge midpoint to it falls to the trigger
        distance; ``left`` counts its remaining visible steps. ``cos psi``, ``sin psi`` and the front midpoint are
        computed once here and shared.
        """
        cs = heading(state)
        front = front_midpoint(state, self.cfg, cs)
        s_front, _ = self.track.project(*front)
        gap = torch.remainder(self.ped_progress - s_front, self.track.length).unsqueeze(-1)
        start = event & ~appeared & (gap <= self.cfg.trigger_distance)
        left = torch.where(start, self.visible_steps, left)
        visible = left > 0
        progress, lateral = self.track.project(state[..., 0], state[..., 1])
        hit = visible & overlaps(state, self.cfg, self.ped, cs).unsqueeze(-1)
        return {
            "observation": normalize(state, visible, self.cfg, cs),
            "state": state,
            "d_ped": free_distance(state, self.cfg, self.ped, front).unsqueeze(-1),
            "progress": progress.unsqueeze(-1),
            "lateral": lateral.unsqueeze(-1),
            "ped_visible": visible,
            "collision": hit,
            "collided": collided | hit,
            "offroad": lateral.abs().unsqueeze(-1) > self.cfg.road_half_width,
            "event": event,
            "appeared": appeared | start,
            "ped_steps_left": left,
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        cfg, B, dev, f = self.cfg, self.batch_size, self.device, torch.get_default_dtype()
        u = torch.rand((*B, 4), generator=self.rng, device=dev, dtype=f)
        s0 = torch.full(B, cfg.init_progress, device=dev, dtype=f)
        lat = cfg.lane_offset + cfg.lateral_jitter * (2 * u[..., 0] - 1)
        x, y = self.track.point(s0, lat)
        _, _, h, _ = self.track.centerline(s0)
        psi = h + cfg.heading_jitter * (2 * u[..., 1] - 1)
        v = cfg.speed_range[0] + (cfg.speed_range[1] - cfg.speed_range[0]) * u[..., 2]
        state = torch.stack([x, y, psi, v], -1)
        event = (u[..., 3] < cfg.event_probability).unsqueeze(-1)
        no = torch.zeros((*B, 1), dtype=torch.bool, device=dev)
        zero = torch.zeros((*B, 1), dtype=torch.int64, device=dev)
        out = {**self._observe(state, event, no, zero, no), "step_count": zero, "done": no, "terminated": no,
               "truncated": no}  # fmt: skip
        return TensorDict(out, batch_size=B, device=dev)  # EnvBase.reset keeps the rows that a "_reset" mask leaves

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.cfg
        lim = self._action_limit
        action = tensordict.get("action").clamp(-lim, lim)
        state = bicycle_step(tensordict.get("state"), action, cfg.dt, cfg.wheelbase)
        left = (tensordict.get("ped_steps_left") - 1).clamp(min=0)
        event, appeared, collided = tensordict.get("event"), tensordict.get("appeared"), tensordict.get("collided")
        obs = self._observe(state, event, appeared, left, collided)
        steps = tensordict.get("step_count") + 1
        truncated = steps >= self.max_steps
        out = {
            **obs, "step_count": steps, "reward": -obs["collision"].to(state.dtype),
            "done": truncated, "terminated": torch.zeros_like(truncated), "truncated": truncated,
        }  # fmt: skip
        return TensorDict(out, batch_size=self.batch_size, device=self.device)


def total_acceleration(action: Tensor, state: Tensor, wheelbase: float) -> Tensor:
    """sqrt(a^2 + (v^2 / L * tau)^2): longitudinal and lateral acceleration together."""
    a, tau = action[..., 0], action[..., 1]
    v = state[..., 3]
    return torch.hypot(a, v.square() / wheelbase * tau)


__all__ = [
    "ToyCarEnv", "bicycle_step", "free_distance", "front_midpoint", "heading", "normalize", "overlaps",
    "total_acceleration",
]  # fmt: skip
