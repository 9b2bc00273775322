r"""The pin of :class:`~lexalm.methods.stages.Stages`: pure functions that make it at the end of an exactly solved
stage and grow it at the updates after.

Where a level, shifted, touches a curved level above it at one point, the shifted problem has no multiplier and
its ALM drifts. So a stage that ended on ``tol`` with a stationary inner solve hands its level's distance gradient
on: the level's multipliers start at :math:`-w\hat s`, and the multipliers of the levels down to it, which then
cancel in the gradient (a *null combination* :math:`\nu`), become the pin (:func:`made`). At each later update whose
parameters moved by more than ``tol``, :math:`T\nu` is added with
:math:`T = 1, 2, 4, \dots` while its round-off stays below :data:`PIN_ROUNDOFF` of ``grad_tol``; where the
parameters moved more after each of :data:`RISES` growths in a row, the pin pushes instead of holding: those growths
are taken back and it grows no more (:func:`grown`).

A growth does not wait for a stationary inner solve: under LBFGS the last stage's solves end at a gradient of
1e-6 to 1e-4, whose line search no longer sees the Lagrangian fall through the round-off of the pin's large
multipliers, so a pin that waited grew at few updates, or stopped for good where the iterate it held stopped
moving: the LBFGS driver of :class:`~lexalm.ShiftAware`'s docstring left four of the tests' seven touching cases
1e-5 to 1e-3 from the answer at 100 outer iterations; growing at every update that moves, all seven are within 1e-6
(``tests/test_shift.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import torch
from torch import Tensor

from ..method import View
from ..tables import TablesView, Write
from .stage_state import Pin

__all__ = ["PIN_ROUNDOFF", "RISES", "added", "copies", "grown", "made"]

PIN_ROUNDOFF = 1e-2  # the pin grows while its round-off in the gradient stays below this part of grad_tol
RISES = 3  # growths in a row after which the parameters moved more: the pin pushes, its last growths are taken back


def made(
    view: View, tables: TablesView, stage: int, level: Sequence[str], distance_weight: float, objective_weight: float,
    pin: Pin | None,
) -> tuple[Pin | None, list[Write]]:  # fmt: skip
    r"""At the end of an exactly solved stage: the level's multipliers start at its distance gradient
    :math:`-w\hat s` (``distance_weight``), and the multipliers of the levels down to it, a null combination there,
    become the pin (only without the objective in the stage, ``objective_weight`` 0: with it, they cancel the
    objective's gradient, not each other; ``pin`` is kept then). Returns the pin and the multipliers' writes."""
    writes = []
    for name in level:
        writes.append(Write.allocate("multipliers", name, tables.shape(name) or tables.shape(name, "shifts")))
        writes.append(Write.rows("multipliers", name, None, -distance_weight * tables.values("shifts", name)))
    if objective_weight != 0:
        return pin, writes
    tables = tables.then(writes)
    values = {n: tables.values("multipliers", n) for n, k in view.problem.level_of.items() if k <= stage}
    combination = {n: v.clone() for n, v in values.items() if v is not None and v.numel()}
    return Pin(combination, 1.0, copies(view.parameters())), writes


def grown(
    view: View, tables: TablesView, pin: Pin | None, tol: float, grad_tol: float
) -> tuple[Pin | None, list[Write]]:
    """The pin after an update, and the multipliers' writes: added at its scale, the scale doubled, where the
    parameters moved by more than ``tol`` since the last update (whether the inner solve was stationary or not), and
    the doubled pin's
    round-off in the gradient (its largest entry times the dtype's eps) stays below :data:`PIN_ROUNDOFF` of
    ``grad_tol``. Where the parameters moved more after each of :data:`RISES` growths in a row than before it, the
    pin pushes the iterate instead of holding it (the combination is null only up to the stage's last gradient: on
    linear levels, whose pin adds no curvature, that part grows with the scale): those growths are taken back and
    the pin grows no more."""
    if pin is None:
        return None, []
    now, before, last = copies(view.parameters()), pin.params, pin.moved
    pin = replace(pin, params=now, moved=None)  # (a growth is judged at the next update only)
    if pin.frozen or before is None or not pin.combination or [a.shape for a in now] != [
            b.shape for b in before]:  # fmt: skip
        return replace(pin, rises=0), []  # (parameters added or reshaped since the last update: not known)
    moved = max((float((a - b).abs().max()) for a, b in zip(now, before, strict=True) if a.numel()), default=0.0)
    rises = pin.rises + 1 if last is not None and moved > last else 0
    if rises >= RISES:
        taken = pin.scale * (1 - 0.5**RISES)  # the last RISES growths: scale/2 + scale/4 + ...
        return replace(pin, scale=pin.scale * 0.5**RISES, frozen=True, rises=rises), added(tables, pin, -taken)
    pin = replace(pin, rises=rises)
    size = max(float(v.abs().max()) * torch.finfo(v.dtype).eps for v in pin.combination.values())
    if moved <= tol or 2 * pin.scale * size > PIN_ROUNDOFF * grad_tol:
        return pin, []
    return replace(pin, scale=2 * pin.scale, moved=moved), added(tables, pin, pin.scale)


def copies(params: Sequence[Tensor]) -> tuple[Tensor, ...]:
    """Detached copies of the parameters."""
    return tuple(p.detach().clone() for p in params)


def added(tables: TablesView, pin: Pin, scale: float) -> list[Write]:
    """The writes that add ``scale`` times the pin's combination to the multipliers."""
    out = []
    for name, v in pin.combination.items():
        values = tables.values("multipliers", name)
        out.append(Write.rows("multipliers", name, None, values + scale * v.reshape(values.shape)))  # type: ignore
    return out
