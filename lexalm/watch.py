r"""The inner loop's stability watch: a step too long for the penalties, said while the iterate can still be saved.

A fixed step :math:`\eta` on a quadratic of curvature :math:`L` is stable only for :math:`\eta L < 2` (with heavy-ball
momentum :math:`\beta`, :math:`\eta L < 2(1+\beta)`); beyond it the error is multiplied by
:math:`|1-\eta L| > 1` at every step, and the Lagrangian, a sum of squares there, by its square. A descent method
lowers the Lagrangian within an inner loop in expectation, and minibatch noise moves it up at single steps only (a
batch with an outlier). So, every :data:`BLOCK` steps, the block's Lagrangians are compared with the loop's scale,
the largest :math:`|\mathcal L|` of its first :data:`BLOCK` steps:

.. math::
    \min_{t \in \text{block}} \mathcal L_t \;\ge\; \text{RISE} \cdot \max_{t < \text{BLOCK}} |\mathcal L_t|
    \quad\text{or}\quad \mathcal L_t \text{ not finite}

is an unstable step, warned of once per inner loop (:class:`UnstableStepWarning`, naming the base optimizer's
learning rate and the penalties in force). Every step of the block must have risen (one outlier batch does not
warn), and risen: a Lagrangian that falls below zero (an objective being maximized) never warns. Measured with
``python benchmarks/practical.py --seeds 0`` (nine problems, seven loops; and ``--method ialm``): every run that
diverged was warned of first (the default's 3, the paper method's 14, the oracle's 9), no run of the default or the
oracle that did not; 11 of the paper method's 49 others were, 9 of them Adam overshooting its growing penalties and
recovering: an unstable step that does not diverge (the warning says which optimizer does what). The closed-form
bounds are ``tests/test_watch.py``'s.

The watch reads the Lagrangian a training step uses: the last one whose backward ran before the step (a hook on
it), computed eagerly (not inside ``torch.compile`` or a ``torch.func`` transform: there it does not watch); one
computed for a log and never differentiated is not watched. It costs one host synchronization every :data:`BLOCK`
steps.

What it does not see (a red team's small scripts): a divergence confined to the rows some batches give (parameters
per sample, rows by index: one step of a block rises, not four); one slower than 10x an inner loop, as every update
restarts the scale, and any in inner loops of fewer than 8 steps, which are never compared; and where it can warn
though the step is stable: batches of one sample from a heavy-tailed loss (the first 4 steps' largest is now and then
small), and data whose loss grows in the order given (unshuffled, sorted by difficulty).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["BLOCK", "RISE", "UnstableStepWarning", "Watch", "risen"]

BLOCK = 4
"""Steps per comparison (one host synchronization each)."""
RISE = 10.0
"""How far above the loop's first steps every Lagrangian of a block must rise to be read as unstable."""


class UnstableStepWarning(RuntimeWarning):
    """The Lagrangian rose far above its inner loop's start, or is not finite: a step too long for the penalties.

    ``warnings.simplefilter("error", lexalm.UnstableStepWarning)`` stops the run there instead.
    """


def risen(scale: float, block: list[float]) -> bool:
    """Whether ``block``'s Lagrangians are unstable against the loop's ``scale`` (see the module text): one is not
    finite, or the smallest is at least ``RISE * scale`` (never while ``scale`` is 0)."""
    if not all(math.isfinite(v) for v in block):
        return True
    return scale > 0 and min(block) >= RISE * scale


class Watch:
    """One inner loop's Lagrangians, :data:`BLOCK` steps at a time (its own state; the shell calls its verbs)."""

    def __init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        """A new inner loop (an outer update or a load): its first steps set the scale again."""
        self.pending: Tensor | None = None  # the last Lagrangian whose backward ran since the last step (detached)
        self.values: list[Tensor] = []
        self.steps, self.scale, self.warned = 0, 0.0, False

    def saw(self, lagrangian: Tensor) -> None:
        """A Lagrangian (detached) whose backward ran: the step's, unless another backward follows before the step."""
        if not self.warned:
            self.pending = lagrangian

    def stepped(self) -> tuple[int, float, float] | None:
        """After a step: every :data:`BLOCK` steps, ``(steps since the loop began, the block's smallest, the scale)``
        if the block is unstable (once per loop; NaN if a value is not finite), else ``None``."""
        if self.pending is None:
            return None
        self.values.append(self.pending)
        self.pending, self.steps = None, self.steps + 1
        if len(self.values) < BLOCK:
            return None
        block = torch.stack(self.values).double().tolist()  # (one host synchronization)
        self.values, finite = [], all(math.isfinite(v) for v in block)
        if self.scale == 0 and finite:  # the first block (not all 0) sets the scale
            self.scale = max(abs(v) for v in block)
            return None
        if not risen(self.scale, block):
            return None
        self.warned = True
        return self.steps, min(block) if finite else math.nan, self.scale
