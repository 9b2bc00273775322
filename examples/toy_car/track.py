"""Stadium track geometry: two straights and two semicircles, driven counter-clockwise.

Progress ``s`` starts at the left end of the bottom straight and runs
counter-clockwise over ``[0, length)``: bottom straight (heading east), right
semicircle, top straight (heading west), left semicircle. The lateral offset is
positive to the left of the direction of travel (toward the inside), so the
outer lane has a negative offset. All functions are batched over tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Track:
    straight: float = 7.0  # length of each straight [m]
    radius: float = 2.5  # centerline radius of the turns [m]

    @property
    def arc(self) -> float:
        return math.pi * self.radius

    @property
    def length(self) -> float:
        return 2 * self.straight + 2 * self.arc

    def centerline(self, s: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Point, heading and curvature of the centerline at progress ``s``: ``(x, y, heading, curvature)``."""
        S, R, A = self.straight, self.radius, self.arc
        s = torch.remainder(s, self.length)
        half = S / 2
        seg = (s >= S).long() + (s >= S + A).long() + (s >= 2 * S + A).long()
        # bottom straight
        x0, y0, h0 = s - half, torch.full_like(s, -R), torch.zeros_like(s)
        # right turn, centre (S/2, 0), angle from -pi/2
        th1 = (s - S) / R - math.pi / 2
        x1, y1, h1 = half + R * torch.cos(th1), R * torch.sin(th1), th1 + math.pi / 2
        # top straight, heading west
        u = s - S - A
        x2, y2, h2 = half - u, torch.full_like(s, R), torch.full_like(s, math.pi)
        # left turn, centre (-S/2, 0), angle from pi/2
        th3 = (s - 2 * S - A) / R + math.pi / 2
        x3, y3, h3 = -half + R * torch.cos(th3), R * torch.sin(th3), th3 + math.pi / 2
        pick = lambda *v: torch.stack(v, -1).gather(-1, seg.unsqueeze(-1)).squeeze(-1)  # noqa: E731
        curv = torch.where((seg == 1) | (seg == 3), torch.full_like(s, 1 / R), torch.zeros_like(s))
        return pick(x0, x1, x2, x3), pick(y0, y1, y2, y3), pick(h0, h1, h2, h3), curv

    def point(self, s: Tensor, lateral: Tensor | float) -> tuple[Tensor, Tensor]:
        """The point at progress ``s`` and lateral offset ``lateral`` (positive to the left)."""
        x, y, h, _ = self.centerline(s)
        return x - lateral * torch.sin(h), y + lateral * torch.cos(h)

    def project(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """Progress and lateral offset of points ``(x, y)`` (nearest centerline point)."""
        S, R, A = self.straight, self.radius, self.arc
        half = S / 2
        # straights
        s_bot, l_bot = x + half, y + R
        s_top, l_top = S + A + (half - x), R - y
        # right turn
        th_r = torch.atan2(y, x - half)
        s_r, l_r = S + R * (th_r + math.pi / 2), R - torch.hypot(x - half, y)
        # left turn: angle in [pi/2, 3pi/2]
        th_l = torch.remainder(torch.atan2(y, x + half), 2 * math.pi)
        s_l, l_l = 2 * S + A + R * (th_l - math.pi / 2), R - torch.hypot(x + half, y)
        right, left, bottom = x > half, x < -half, y < 0
        s = torch.where(right, s_r, torch.where(left, s_l, torch.where(bottom, s_bot, s_top)))
        lat = torch.where(right, l_r, torch.where(left, l_l, torch.where(bottom, l_bot, l_top)))
        return torch.remainder(s, self.length), lat

    def max_curvature_ahead(self, s: Tensor, preview: float, samples: int = 5) -> Tensor:
        """The largest centerline curvature over ``[s, s + preview]``."""
        offsets = torch.linspace(0, preview, samples, dtype=s.dtype, device=s.device)
        return self.centerline(s.unsqueeze(-1) + offsets)[3].amax(-1)
