"""The state records of :class:`~lexalm.methods.stages.Stages`: frozen, replaced whole at every update and load.

A checkpoint writes and reads them by :mod:`lexalm.records` (their types say what a value must be; each
``validate`` what the types cannot: a stage within the levels, masks and tables shaped as the state dict's
multipliers).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Annotated

import torch
from torch import Tensor

from ..records import BLOCKS, HOST, NONFINITE, PARAMETERS, Invalid

if TYPE_CHECKING:
    from ..checkpoint import Loading

__all__ = ["Capped", "Pin", "Progress", "StagedState"]


@dataclass(frozen=True)
class Capped:
    """How far from settled a stage was when its cap ended it.

    Attributes:
        change: The largest change of the estimate (or shortfall of a shifted constraint above) at its last update;
            ``inf`` where a row had not been given twice.
        gradient_ratio: The gradient norm at that update over the largest in the stage (``nan``: no gradients).
    """

    change: Annotated[float, NONFINITE]
    gradient_ratio: Annotated[float, NONFINITE]


@dataclass(frozen=True)
class Progress:
    """What a stage has shown so far: per block, the rows given in it and the rows confirmed (their estimate calm
    between their last two updates; both masks on the host); the gradient norms at its updates (not finite where a
    gradient overflowed); the warnings given; the calm window; what the shifted constraints above missed."""

    seen: Annotated[Mapping[str, Tensor], HOST] = field(default_factory=dict)
    confirmed: Annotated[Mapping[str, Tensor], HOST] = field(default_factory=dict)
    grad: Annotated[float | None, NONFINITE] = None
    grad_max: Annotated[float, NONFINITE] = 0.0
    last_change: Annotated[float, NONFINITE] = math.inf  # inf: no row given twice yet
    warned: frozenset[str] = frozenset()
    window: tuple[Annotated[Mapping[str, Tensor], BLOCKS], ...] = ()  # the level's estimates at its last full updates
    missing: Annotated[float, NONFINITE] = math.inf  # what the shifted constraints above missed at the last stationary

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

    def validate(self, context: Loading) -> None:
        if not self.missing >= 0:  # (NaN would raise the penalty at every update)
            raise Invalid("missing", f"must be >= 0 or inf, got {self.missing!r}")


@dataclass(frozen=True)
class Pin:
    """The multipliers' null combination at the end of the last exactly solved stage, the scale it is added at
    next, and the parameters at the last outer update (to tell whether the iterate still moves; the user's, not
    checked finite)."""

    combination: Annotated[Mapping[str, Tensor], BLOCKS]
    scale: float = 1.0
    params: Annotated[tuple[Tensor, ...] | None, PARAMETERS, NONFINITE] = None
    moved: Annotated[float | None, NONFINITE] = None  # how far the parameters had moved when it grew last (or None)
    frozen: bool = False  # whether growths were taken back: it grows no more
    rises: int = 0  # how many growths in a row the parameters moved more after than before

    def validate(self, context: Loading) -> None:
        if not self.scale >= 1:
            raise Invalid("scale", f"must be finite and >= 1, got {self.scale!r}")
        if self.moved is not None and not self.moved >= 0:
            raise Invalid("moved", f"must be None or a number >= 0, got {self.moved!r}")
        if self.rises < 0:
            raise Invalid("rises", f"must be >= 0, got {self.rises!r}")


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

    def validate(self, context: Loading) -> None:
        """Against the loading ALM (``context``): the stage within its levels, one end per ended stage, increasing
        in [1, i]; capped and calm levels ended; the evidence of the stage's level and the pin of ended ones shaped
        as the state dict's multipliers; the penalty's boost within what the method that runs these stages allows
        (``context.method.stages(view)``: :class:`Stages` itself, or the method's own)."""
        view = context.view
        levels, i, stage = len(view.problem.levels), view.outer.iteration, self.stage
        if not 0 <= stage <= levels:
            raise Invalid("stage", f"must be in [0, {levels}] (one per level, then the shifted problem), got {stage}")
        ends = list(self.ends)
        if len(ends) != stage:
            raise Invalid("ends", f"{ends} must give one end per finished stage ({stage})")
        if ends != sorted(ends) or (ends and (ends[0] < 1 or ends[-1] > i)):
            raise Invalid("ends", f"{ends} must be increasing ints in [1, {i}]")
        for what, marked in (("capped", self.capped), ("calm", self.calm)):
            if any(not 0 <= k < stage for k in marked):
                raise Invalid(what, f"marks levels {sorted(marked)}; only stages before {stage} have ended")
        _check_evidence(self.progress, context, stage)
        _check_pin(self.pin, context, stage)
        top, why = context.method.stages(view).boost_limit(stage, levels)
        if not 1 <= self.boost <= top:
            raise Invalid("boost", f"must be in [1, {top:g}] at stage {stage}, got {self.boost!r} ({why})")


def _check_evidence(progress: Progress, context: Loading, stage: int) -> None:
    """The rows-seen and confirmed masks: bool, one entry per row of a block of the stage's level; the calm
    window's tables: one per block of the level, shaped as its multipliers' table."""
    problem = context.view.problem
    level = list(problem.levels[stage]) if stage < len(problem.levels) else []
    for key in ("seen", "confirmed"):
        for n, mask in getattr(progress, key).items():
            table = context.table(n)
            if n not in level or mask.dtype != torch.bool or table is None or tuple(mask.shape) != table[:1]:
                raise Invalid(f"progress.{key}[{n!r}]", f"must be a bool tensor of one entry per row of a block of "
                              f"stage {stage}'s level, got {mask!r:.80}")  # fmt: skip
    for k, snap in enumerate(progress.window):
        if set(snap) != set(level) or any(tuple(t.shape) != context.table(n) for n, t in snap.items()):
            raise Invalid(f"progress.window[{k}]", f"must give one estimate table per block of stage {stage}'s level "
                          f"({sorted(level)}), shaped as its multipliers")  # fmt: skip


def _check_pin(pin: Pin | None, context: Loading, stage: int) -> None:
    """The pin's tables: of blocks whose stage has ended, shaped as their multipliers."""
    for n, t in (pin.combination if pin is not None else {}).items():
        table = context.table(n)
        if context.view.problem.level_of[n] >= stage or table is None or t.numel() != math.prod(table):
            raise Invalid(f"pin.combination[{n!r}]", f"must be a finite tensor shaped as the multipliers of a block "
                          f"whose stage has ended (before stage {stage})")  # fmt: skip
