"""The evidence rules the staged methods share: pure functions of an update's figures (no state).

:func:`calm_window` (has a window of estimates settled under a stochastic inner loop?), :func:`largest`,
:func:`row_max_abs`, :func:`gradient_norm` (the inner solve's stationarity figure) and :class:`Notes` (an update's
warnings, each kind once).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ..cones import row_norms
from ..method import View
from ..stopping import grad_sq_norm
from ..tables import TablesView

__all__ = ["Calm", "Notes", "calm_window", "gradient_norm", "largest", "largest_shift", "row_max_abs"]


class Notes:
    """The warnings of one update, each kind once per stage (``"gradients"`` once per run)."""

    def __init__(self, warned: frozenset[str]) -> None:
        self.warned, self.notes = set(warned), []

    def once(self, kind: str, message: str, category: type[Warning] = RuntimeWarning) -> None:
        if kind not in self.warned:
            self.notes.append((message, category))
            self.warned.add(kind)


def gradient_norm(view: View, stepped: Tensor | None, notes: Notes, missing: str) -> float | None:
    """The gradient norm at the last step since the last update (``stepped``, its square), else of the parameters'
    ``.grad`` now (as a custom solver leaves it); None, with the warning ``missing`` (once), when there is none."""
    if stepped is not None:
        return math.sqrt(float(stepped))
    params = [p for p in view.parameters() if p.grad is not None]
    if params:
        return math.sqrt(float(grad_sq_norm(params)))
    notes.once("gradients", missing)
    return None


def largest(gaps: Iterable[Tensor]) -> float:
    """The largest entry of any of ``gaps`` (0 for none)."""
    tops = [g.amax() for g in gaps if g.numel()]
    return float(torch.stack(tops).amax()) if tops else 0.0


def largest_shift(tables: TablesView, level: Sequence[str]) -> float:
    """The largest row norm of a level's frozen shifts (0 for none)."""
    shifts = [tables.values("shifts", n) for n in level]
    return max((float(row_norms(s).max()) for s in shifts if s is not None and s.numel()), default=0.0)


class Calm(NamedTuple):
    """A calm window's verdict: the shifts to freeze (the window's mean, or its last estimate where the estimate
    is converging monotonically) and the uncertainty the report gives them."""

    shifts: dict[str, Tensor]
    spread: float


def calm_window(
    snaps: Sequence[Mapping[str, Tensor]], window: int, tol: float, rtol: float, missing: float
) -> Calm | None:
    r"""Whether a window of a level's estimates has settled under a stochastic inner loop (see the module text).

    Args:
        snaps: The level's estimate tables at its last outer updates, oldest first.
        window: How many are needed.
        tol: The absolute floor of :math:`\tau`.
        rtol: :math:`\tau`'s part of the window's largest mean estimate.
        missing: What the shifted constraints above still miss.

    Returns:
        The shifts to freeze and their uncertainty, or ``None`` if the window is not calm.
    """
    if len(snaps) < window:
        return None
    stacks = {n: torch.stack([s[n] for s in snaps]).flatten(1).double() for n in snaps[0]}
    scale = max((float(t.mean(0).abs().max()) for t in stacks.values() if t.numel()), default=0.0)
    if scale == 0.0:  # exactly zero throughout: no shift is smaller
        return Calm({n: snaps[-1][n].clone() for n in stacks}, 0.0)
    tau, spread, left = max(tol, rtol * scale), 0.0, 0.0
    shifts = {}
    for n, t in stacks.items():
        if not t.numel():
            shifts[n] = snaps[-1][n].clone()
            continue
        spread = max(spread, float((t.amax(0) - t.amin(0)).max()))
        steps = t.diff(dim=0)
        # an entry that moves one way (or stops: a converged tail is no noise to average) is extrapolated; averaged,
        # a window still converging geometrically freezes a value dragged toward its first, unconverged estimates
        moving = (steps != 0).any(0)
        trend = moving & ((steps >= 0).all(0) | (steps <= 0).all(0))
        first, last = steps[0].abs(), steps[-1].abs()
        rho = (last / first) ** (1 / (len(steps) - 1))
        remaining = torch.where(rho < 1, last * rho / (1 - rho), torch.full_like(rho, math.inf))
        left = max(left, float(torch.where(trend, remaining, torch.zeros_like(rho)).max()))
        value = torch.where(trend, t[-1], t.mean(0))  # the newest where it moves one way, else the mean
        shifts[n] = value.to(snaps[-1][n].dtype).reshape(snaps[-1][n].shape)
    if spread == 0.0 or spread > tau or left > tau or missing > tau:  # bit-identical: a solver that stopped moving
        return None
    return Calm(shifts, spread + left)


def row_max_abs(t: Tensor) -> Tensor:
    """Each row's largest absolute entry (shape ``(R, ...)`` to ``(R,)``)."""
    return t.abs() if t.ndim == 1 else t.abs().flatten(1).amax(dim=1)
