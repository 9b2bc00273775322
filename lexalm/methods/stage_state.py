"""The state records of :class:`~lexalm.methods.stages.Stages`: frozen, replaced whole at every update and load."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor

__all__ = ["Capped", "Pin", "Progress", "StagedState"]


class Capped(NamedTuple):
    """How far from settled a stage was when its cap ended it.

    Attributes:
        change: The largest change of the estimate (or shortfall of a shifted constraint above) at its last update;
            ``inf`` where a row had not been given twice.
        gradient_ratio: The gradient norm at that update over the largest in the stage (``nan``: no gradients).
    """

    change: float
    gradient_ratio: float


@dataclass(frozen=True)
class Progress:
    """What a stage has shown so far: per block, the rows given in it and the rows confirmed (their estimate calm
    between their last two updates); the gradient norms at its updates; the warnings given; the calm window."""

    seen: Mapping[str, Tensor] = field(default_factory=dict)
    confirmed: Mapping[str, Tensor] = field(default_factory=dict)
    grad: float | None = None
    grad_max: float = 0.0
    last_change: float = math.inf
    warned: frozenset[str] = frozenset()
    window: tuple[Mapping[str, Tensor], ...] = ()  # the level's estimates at its last updates that gave every row
    missing: float = math.inf  # what the shifted constraints above missed at the stage's last stationary update

    def given_before(self, name: str, index: Tensor | None, rows: int, device: torch.device) -> Tensor:
        """Which of the rows (``index``; ``None``: all ``rows``) an earlier update of the stage gave."""
        mask = self.seen.get(name)
        if mask is None:
            return torch.zeros(rows, dtype=torch.bool, device=device)
        return (mask if index is None else mask[index.cpu()]).to(device)

    def see(
        self, given: Mapping[str, list[tuple[Tensor | None, Tensor]]], shapes: Mapping[str, tuple[int, ...]], tol: float
    ) -> tuple[Progress, bool, bool]:
        """With the rows given (per chunk: its index and each row's change) marked, and confirmed where they changed
        by at most ``tol``; whether the update gave rows; whether it gave every row of the level."""
        seen, confirmed = dict(self.seen), dict(self.confirmed)
        changes, full = [], True
        for name, chunks in given.items():
            rows = shapes[name][0]
            seen[name] = mask = seen[name].clone() if name in seen else torch.zeros(rows, dtype=torch.bool)
            confirmed[name] = ok = confirmed[name].clone() if name in confirmed else torch.zeros(rows, dtype=torch.bool)
            now = torch.zeros(rows, dtype=torch.bool)
            for index, change in chunks:
                at, change = (slice(None) if index is None else index.cpu()), change.cpu()
                mask[at] = now[at] = True
                ok[at] = change <= tol
                if change.numel():
                    changes.append(change.amax())
            full = full and bool(now.all())
        last = float(torch.stack(changes).amax()) if changes else self.last_change
        return replace(self, seen=seen, confirmed=confirmed, last_change=last), bool(changes), full

    def confirmed_all(self) -> bool:
        return all(bool(m.all()) for m in self.confirmed.values())

    def snap(self, estimates: Mapping[str, Tensor | None], window: int) -> Progress:
        """With a copy of the level's estimates kept; the last ``window`` are kept."""
        if any(v is None for v in estimates.values()):
            return self
        snap = {n: v.clone() for n, v in estimates.items()}  # type: ignore[union-attr]
        return replace(self, window=(*self.window, snap)[-window:])

    def stationary(self, grad: float | None, grad_tol: float) -> tuple[Progress, bool]:
        """With one update's gradient norm taken; whether the inner solve ended stationary."""
        grad_max = self.grad_max if grad is None else max(self.grad_max, grad)
        stationary = grad is not None and (grad <= grad_tol or grad <= 1e-3 * grad_max)
        return replace(self, grad=grad, grad_max=grad_max), stationary

    def ratio(self) -> float:
        return math.nan if self.grad is None or self.grad_max == 0 else self.grad / self.grad_max

    def to(self, device: torch.device) -> Progress:
        window = tuple({n: t.to(device) for n, t in snap.items()} for snap in self.window)
        return replace(self, window=window)


@dataclass(frozen=True)
class Pin:
    """The multipliers' null combination at the end of the last exactly solved stage, the scale it is added at
    next, and the parameters at the last outer update (to tell whether the iterate still moves)."""

    combination: Mapping[str, Tensor]
    scale: float = 1.0
    params: tuple[Tensor, ...] | None = None
    moved: float | None = None  # how far the parameters had moved when it grew at the last update (None: it did not)
    frozen: bool = False  # whether growths were taken back: it grows no more
    rises: int = 0  # how many growths in a row the parameters moved more after than before


@dataclass(frozen=True)
class StagedState:
    """:class:`Stages`' state, replaced whole at every update and load.

    Attributes:
        stage: The level whose shift is being found; the number of levels in the last (shifted-problem) stage.
        ends: The outer iteration at which each finished stage ended.
        progress: The evidence gathered in the current stage.
        capped: The levels whose stage ended on its cap, and how far from settled each was.
        calm: The levels whose stage ended on a calm window, and the uncertainty of the frozen shift.
        pin: The null combination of the last exactly solved stage, if any.
        boost: The current stage's penalty over ``penalty``.
    """

    stage: int = 0
    ends: tuple[int, ...] = ()
    progress: Progress = field(default_factory=Progress)
    capped: Mapping[int, Capped] = field(default_factory=dict)
    calm: Mapping[int, float] = field(default_factory=dict)
    pin: Pin | None = None
    boost: float = 1.0

    def to(self, device: torch.device) -> StagedState:
        pin = self.pin
        if pin is not None:
            pin = replace(pin, combination={n: t.to(device) for n, t in pin.combination.items()})
        return replace(self, progress=self.progress.to(device), pin=pin)

    def dump(self) -> dict[str, Any]:
        """The entries of a state dict (:meth:`Stages.check_saved` reads them back)."""
        progress, pin = self.progress, self.pin
        return {
            "stage": self.stage,
            "stage_ends": list(self.ends),
            "evidence": {"grad": progress.grad, "grad_max": progress.grad_max, "last_change": progress.last_change,
                         "warned": sorted(progress.warned), "missing": progress.missing,
                         "seen": {n: m.clone() for n, m in progress.seen.items()},
                         "confirmed": {n: m.clone() for n, m in progress.confirmed.items()}},
            "capped": {str(k): list(v) for k, v in self.capped.items()},
            "calm": {str(k): v for k, v in self.calm.items()},
            "window": [{n: t.clone() for n, t in snap.items()} for snap in progress.window],
            "boost": self.boost,
            "pin": None if pin is None else {
                "combination": {n: t.clone() for n, t in pin.combination.items()}, "scale": pin.scale,
                "params": None if pin.params is None else [t.clone() for t in pin.params],
                "moved": pin.moved, "frozen": pin.frozen, "rises": pin.rises},
        }  # fmt: skip
