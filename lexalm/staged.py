r"""StagedALM: the lexicographic answer level by level, through frozen closest-feasible shifts.

The accelerated variant of :class:`~lexalm.HierarchicalALM`. With penalty ratios alone
the distance to the lexicographic answer tracks :math:`\nu\,\gamma_{low}/\gamma_{high}`,
so 1e-6 needs ratios of 1e-6 or thousands of outer iterations. Here every stage is a
*feasible* problem, which the ALM solves at its usual rate with one constant penalty.
Stage :math:`m` (levels numbered from 0, the highest priority) finds level :math:`m`'s
optimal shift:

.. math::
    \min_u\; \omega f(u) + \frac{w}{2}\sum_{b\in m} \operatorname{dist}^2\bigl(C_b(u), \mathcal K_b\bigr)
    \quad\text{s.t.}\quad C_b(u) - \hat s_b \in \mathcal K_b \;\text{ for the blocks of levels } < m,

the constraints by the ALM with penalty :math:`\gamma`. Its solutions all share one shift
:math:`s_b = C_b(u) - P_{\mathcal K_b}(C_b(u))` (the closest-feasible shift of the level given
the ones above: the minimum-norm point of a convex set). When that estimate stops changing
(by at most ``tol`` between outer iterations, the shifted constraints within ``tol``), it
is frozen as :math:`\hat s_b` and the next stage begins. The last stage, :math:`m = N`, is
the ALM on :math:`\min f` subject to every level shifted by its frozen shift: a feasible
problem whose solution is the lexicographic answer when the shifts are exact.

A stochastic inner loop (a few steps of SGD or Adam) never makes the estimate stop
changing to ``tol`` nor the gradient vanish. For it a stage also ends on a *calm window*:
over the last ``window`` outer updates that gave every row of the level, every
entry of the estimate stays within :math:`\tau = \max(\text{tol},\ \text{rtol}\cdot\max|\bar s|)`
of itself; an entry that moves one way through the window is extrapolated geometrically,
:math:`|\Delta_{last}|\,\rho/(1-\rho)` with :math:`\rho = (|\Delta_{last}|/|\Delta_{first}|)^{1/(W-2)}`,
and must be within :math:`\tau` of its limit; the shifted constraints above miss by at
most :math:`\tau`; and the estimate moved at all (a bit-identical window is a stalled
solver, unless it is exactly 0, the least shift there is). The frozen shift is then the
window's mean (an entry with a trend: its newest value) and the report's uncertainty the
window's spread plus the remainder. This is a heuristic (a drift slower than the noise
over the window passes it), not a guarantee; the exact rule above is unchanged.

Where a level, shifted, touches a curved level above it at one point (two tangent balls; a
half-space shifted onto a cone), the shifted problem has no multiplier and its ALM drifts. So a
stage that ended on ``tol`` with a stationary inner solve hands its level's distance gradient on:
the level's multipliers start at :math:`-w\hat s`, and the multipliers of the levels down to it,
which then cancel in the gradient (a *null combination* :math:`\nu`), become a *pin*: at each
later update with a stationary inner solve whose parameters moved by more than ``tol``,
:math:`T\nu` is added with :math:`T = 1, 2, 4, \dots` while its round-off stays below
:data:`PIN_ROUNDOFF` of ``grad_tol``; where the parameters moved more after each of :data:`RISES`
growths in a row, the pin pushes instead of holding: those growths are taken back and it grows
no more. It pins the directions in which curved levels part (see the theory page).

A stage contracts by about :math:`w/(w+\gamma\sigma^2)`, :math:`\sigma` the smallest singular value
of the active constraints above (a one-sided row counted only in the direction it blocks). After a
stationary inner solve whose shifted constraints above still miss by more than ``tol`` and by more
than :data:`PROGRESS` of what they missed at the stage's last such update, the stage's penalty goes
up by 10 (to at most ``max_penalty``); the next stage starts again at ``penalty``. Any stationary
solve can raise it (a full-batch SGD too).

With ``objective_weight`` :math:`\omega = 0` (the default) a stage's shift is exact; a
positive :math:`\omega` keeps the objective in play during the stages (useful when the
inner solves are a few steps of Adam on a network that should not forget its task) at the
price of an :math:`O(\omega/w)` error in the shifts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import functional as F
from ._checks import finite_real, positive_finite
from .alm import HierarchicalALM, _own
from .block import ConstraintBlock
from .cones import row_norms
from .multipliers import MultiplierTable
from .report import RowStats
from .residuals import Rows, table_shape
from .schedules import Constant
from .status import Limit, Status, decide
from .stopping import grad_sq_norm
from .update import ChunkResult, Note

__all__ = ["STALL_WARNING", "Calm", "Capped", "StagedALM", "calm_window"]

PIN_ROUNDOFF = 1e-2  # the pin grows while its round-off in the gradient stays below this part of grad_tol
PROGRESS = 0.5  # a stationary update whose constraints above miss more than this part of the last raises the penalty
MAX_BOOST = 1e3  # the default max_penalty, as a factor on ``penalty``
RISES = 3  # growths in a row after which the parameters moved more: the pin pushes, its last growths are taken back
STALL_WARNING = 50  # a stage without max_stage_iterations warns once after this many outer iterations


class Capped(NamedTuple):
    """How far from settled a stage was when its cap ended it.

    Attributes:
        change: The largest change of the estimate (or shortfall of a shifted constraint above) at its last update;
            ``inf`` where a row had not been given twice.
        gradient_ratio: The gradient norm at that update over the largest in the stage (``nan``: no gradients).
    """

    change: float
    gradient_ratio: float


class StagedALM(HierarchicalALM):
    r"""Level-by-level shifts, then the shifted problem: the lexicographic answer in tens of outer iterations.

    The user's loop is the same as for :class:`~lexalm.HierarchicalALM` (minimize
    :meth:`lagrangian`, then :meth:`update_multipliers` or :meth:`outer_update`);
    what the Lagrangian contains changes with :attr:`stage` (see the module text).

    Args:
        optimizer: The base optimizer.
        blocks: The constraint blocks; their ``penalty`` must be ``None`` (one
            constant ``penalty`` serves every shifted constraint).
        penalty: :math:`\gamma`, the ALM penalty of the shifted constraints.
        distance_weight: :math:`w`, the weight of the current stage's squared distance.
            The ALM's linear rate on a stage is about :math:`w/(w+\gamma\sigma^2)` (see ``max_penalty``).
        objective_weight: :math:`\omega`, the objective's weight during stages
            ``0..N-1`` (1 in the last stage).
        tol: A stage ends on evidence that its shift has settled: every row of its
            blocks is *confirmed* (its estimate changed by at most ``tol``, max abs,
            between the last two outer updates that gave it in this stage, the last
            one included), the update gave rows of the stage and the shifted
            constraints above it are within ``tol`` over the rows it gave, and the
            inner solve ended at a stationary point (see ``grad_tol``). A level
            with no rows at all ends its stage at once, with an empty shift.
        grad_tol: The inner solve's stationarity: the gradient norm of the
            parameters at the last :meth:`step` before the outer update (or, if the
            base optimizer was stepped directly, their ``.grad`` at the update) is
            at most ``grad_tol``, or at most 1e-3 of the largest seen in the stage.
            A stalled solver (an estimate that stops changing because the iterate
            stopped moving) does not pass. Gradients zeroed in place after
            :meth:`step` do no harm; after a direct step of the base optimizer they
            would read as stationary, so leave them (or set them to ``None``: then,
            without gradients, a stage ends only by ``max_stage_iterations``, and a
            warning says so).
        window: The calm window's length in outer updates (see the module text), used only when the inner solve
            was not stationary at the update; at least 3. Updates that give only some of the level's rows (by
            index) do not count: with only those, a stage ends on ``tol`` or on its cap.
        rtol: The calm window's relative tolerance :math:`\tau/\max|\bar s|`.
        max_stage_iterations: End a stage after this many outer iterations
            whatever the evidence: an int, or one per level. Inexact inner solves
            (a few steps of SGD or Adam) settle by the calm window, or never (a
            slow drift, a stalled solver): a stage that runs :data:`STALL_WARNING`
            outer iterations without a cap warns. A level whose stage ended on
            its cap reads "not settled" in the report; :attr:`capped` gives the estimate's last change and the
            gradient's ratio to its largest, which say how far from settled it was.
        max_penalty: The most a slow stage raises its penalty to (default ``1000 * penalty``; ``penalty``: never
            raised). After a stationary inner solve whose shifted constraints above still miss by more than ``tol`` and
            by more than half of what they missed at the stage's last stationary update, the stage's penalty goes up by
            10: a stage contracts by about :math:`w/(w+\gamma\sigma^2)`, :math:`\sigma` the smallest singular value of
            the active constraints above (one-sided rows counted one way), not :math:`w/(w+\gamma)`. Each stage starts
            again at ``penalty``; a raise empties the calm window (estimates at two penalties are no window). The raise
            follows the stationarity test (``grad_tol``), not the optimizer: a few steps of SGD or Adam never pass it,
            but a full-batch SGD run to its gradient tolerance does, and a fixed step can then be too long for the
            raised penalty (give ``max_penalty=penalty``); in float32 a ``grad_tol`` of 1e-6 is seldom met.
        **kwargs: As for :class:`~lexalm.HierarchicalALM` (``device``,
            ``multipliers``, ``feasibility_tol``, ``check_values``).

    Example:
        Case 7 of the reference cases: :math:`x_0+x_1\ge 2` over
        :math:`(x_0+x_1\le 0,\ x_2\le -1)`, objective :math:`\tfrac12\lVert x-(1,2,3)\rVert^2`;
        the answer is :math:`(0.5, 1.5, -1)`.

        >>> import torch
        >>> from lexalm import ConstraintBlock, StagedALM, cones
        >>> x = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64, requires_grad=True)
        >>> alm = StagedALM(torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe",
        ...                                   tolerance_grad=1e-12, tolerance_change=1e-15), [
        ...     ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=torch.float64),
        ...     ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=torch.float64)])
        >>> def residuals(x):
        ...     return {"high": (x[0] + x[1] - 2).reshape(1), "low": torch.stack([x[0] + x[1], x[2] + 1])}
        >>> def closure():
        ...     alm.zero_grad()
        ...     loss = alm.lagrangian(0.5 * (x - torch.tensor([1.0, 2.0, 3.0])).square().sum(), residuals(x))
        ...     loss.backward()
        ...     return loss
        >>> for _ in range(15):
        ...     _ = alm.step(closure)
        ...     alm.update_multipliers(residuals(x.detach()))
        >>> alm.stage, [round(v, 6) for v in x.tolist()], [round(v, 6) for v in alm.shift("low").tolist()]
        (2, [0.5, 1.5, -1.0], [2.0, 0.0])
    """

    def __init__(
        self,
        optimizer: Optimizer,
        blocks: Iterable[ConstraintBlock],
        *,
        penalty: float = 1e3,
        distance_weight: float = 1.0,
        objective_weight: float = 0.0,
        tol: float = 1e-9,
        grad_tol: float = 1e-6,
        window: int = 5,
        rtol: float = 1e-2,
        max_stage_iterations: int | Sequence[int] | None = None,
        max_penalty: float | None = None,
        **kwargs: Any,
    ) -> None:
        blocks = tuple(blocks)
        for b in blocks:
            if isinstance(b, ConstraintBlock) and b.penalty is not None:
                raise ValueError(
                    f"block {b.name!r}: StagedALM uses one constant penalty (penalty=) for every shifted constraint; "
                    "leave the block's penalty unset"
                )
        constant = Constant(positive_finite(penalty, "penalty"))
        self.stage_penalty = constant.value
        self.max_penalty = (
            MAX_BOOST * constant.value if max_penalty is None else positive_finite(max_penalty, "max_penalty")
        )
        if self.max_penalty < self.stage_penalty or not math.isfinite(self.max_penalty):
            raise ValueError(f"max_penalty must be finite and at least penalty ({penalty:g}), got {max_penalty!r} "
                             f"({self.max_penalty:g})")  # fmt: skip
        self._boost = 1.0  # the current stage's penalty over ``penalty``
        self.distance_weight = positive_finite(distance_weight, "distance_weight")
        self.objective_weight = finite_real(objective_weight, "objective_weight")
        if self.objective_weight < 0:
            raise ValueError(f"objective_weight must be finite and >= 0, got {objective_weight!r}")
        self.tol = positive_finite(tol, "tol")
        self.grad_tol = positive_finite(grad_tol, "grad_tol")
        if isinstance(window, bool) or not isinstance(window, int) or window < 3:
            raise ValueError(f"window must be an int >= 3, got {window!r}")
        self.window = window
        self.rtol = positive_finite(rtol, "rtol")
        super().__init__(
            optimizer,
            [replace(b, penalty=constant) if isinstance(b, ConstraintBlock) else b for b in blocks],
            check_schedules=False,
            **kwargs,
        )
        if self._sync is not None:
            raise ValueError(
                "StagedALM does not synchronize its stages and shift tables across processes yet; "
                "use HierarchicalALM under torch.distributed, or process_group=None for independent runs"
            )
        levels = len(self._levels)
        bad = (
            f"max_stage_iterations must be a positive int, None or one of those per level, got {max_stage_iterations!r}"
        )
        if max_stage_iterations is None or isinstance(max_stage_iterations, int):
            caps = [max_stage_iterations] * levels
        elif not isinstance(max_stage_iterations, Sequence) or isinstance(max_stage_iterations, str):
            raise TypeError(bad)
        else:
            caps = list(max_stage_iterations)
            if len(caps) != levels:
                raise ValueError(f"max_stage_iterations gives {len(caps)} values for {levels} levels")
        if any(c is not None and (isinstance(c, bool) or not isinstance(c, int) or c < 1) for c in caps):
            raise ValueError(bad)
        self._caps: list[int | None] = caps
        self._stage = 0
        self._stage_ends: list[int] = []
        self._progress = _Progress()  # the evidence gathered in the current stage
        self._capped: dict[int, Capped] = {}  # the levels whose stage ended on its cap
        self._calm: dict[int, float] = {}  # the levels whose stage ended on a calm window, and its spread
        self._shifts = {b.name: MultiplierTable(b, self._device, "shifts") for b in self.blocks}  # frozen shifts ŝ
        self._estimates = {b.name: MultiplierTable(b, self._device, "estimates") for b in self.blocks}  # the stage's
        self._pin: _Pin | None = None  # the null combination of the last exactly solved stage

    # ------------------------------------------------------------------ accessors
    @property
    def stage(self) -> int:
        """The level whose shift is being found; ``len(levels)`` in the last (shifted-problem) stage."""
        return self._stage

    @property
    def stage_ends(self) -> list[int]:
        """The outer iteration at which each finished stage ended."""
        return list(self._stage_ends)

    @property
    def capped(self) -> dict[int, Capped]:
        """The levels whose stage ended on ``max_stage_iterations``, and how far from settled each was."""
        return dict(self._capped)

    @property
    def calm(self) -> dict[int, float]:
        """The levels whose stage ended on a calm window, and the uncertainty of the frozen shift (the window's
        spread plus any trend's remainder; max abs over the entries)."""
        return dict(self._calm)

    def step(self, closure: Callable[[], Any] | None = None) -> Any:
        """One step of the base optimizer; the parameters' gradient norm then is the stage's stationarity figure
        (kept as a tensor: read at the outer update, no host synchronization here)."""
        loss = super().step(closure)
        params = [p for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
        self._progress.step_grad = grad_sq_norm(params) if params else None
        return loss

    def shift(self, name: str) -> Tensor:
        """A block's frozen shift :math:`\\hat s` (zeros until its level's stage ends), in the block's shape."""
        return self._shifts[self._known(name)].external().clone()

    def to(self, device: torch.device | str) -> StagedALM:
        super().to(device)
        for table in (*self._shifts.values(), *self._estimates.values()):
            table.to(self._device)
        return self

    def _stage_start(self) -> int:
        """The outer iteration at which the current stage began."""
        return self._stage_ends[-1] if self._stage_ends else 0

    # ------------------------------------------------------------------ the variant's hooks
    def _objective_term(self, objective: Tensor) -> Tensor:
        return objective if self._stage == len(self._levels) else self.objective_weight * objective

    def _term(self, name: str, rows: Rows) -> Tensor:
        level, block = self._level_of[name], self._blocks[name]
        if level < self._stage:
            c = rows.values - self._shifts[name].gather(rows)
            lam = self._tables[name].gather(rows)
            term = F.penalty_term(c, lam, self._penalties.tensors[name], block.cone, _own(block))
            return self._scaled(name, rows, term)
        if level == self._stage:
            return self._scaled(name, rows, F.distance_term(rows.values, self.distance_weight, block.cone, _own(block)))
        return rows.values.new_zeros(())

    def _evaluate(self, name: str, rows: Rows) -> ChunkResult:
        """Above the stage: the shifted constraints' multipliers, and what they still miss (the gap). The stage's
        level: its shift estimate and how far it moved since the last outer update (the gap). Below: nothing."""
        level, block, gamma = self._level_of[name], self._blocks[name], self._penalties.tensors[name]
        lam = self._tables[name].gather(rows)
        with torch.no_grad():
            c = rows.values.detach()
            violation = block.cone.displacement(c)
            if level < self._stage:
                s = self._shifts[name].gather(rows)
                shifted = c.to(s.dtype) - s  # in the block's dtype, as its shift is kept: no rounding gap between them
                new = F.multiplier_update(shifted, lam, gamma, block.cone)
                left = F.shift_estimate(shifted, lam, gamma, block.cone)  # what the shifted constraint still misses
                return ChunkResult(rows.index, new, RowStats.of(violation, s + left), gap=_row_max_abs(left))
            if level == self._stage:
                estimate = violation.to(block.dtype, copy=True)  # as the table keeps it (never the user's tensor)
                change = _row_max_abs(estimate - self._estimates[name].gather(rows))
                given = self._progress.given_before(name, rows.index, change.shape[0], change.device)
                change = torch.where(given, change, torch.full_like(change, math.inf))  # a first estimate: no change
                return ChunkResult(rows.index, lam, RowStats.of(violation, violation), estimate=estimate, gap=change)
            return ChunkResult(rows.index, lam, RowStats.of(violation, violation))

    def _advance(self, results: Mapping[str, list[ChunkResult]]) -> list[Note]:
        """Keep the stage's estimates and evidence; end the stage on the evidence of ``tol`` or on its cap. Returns
        the warnings to give (once per kind and stage; "gradients" once per run), after every write."""
        progress = self._progress  # (a stage that ends starts a new one: its warnings are this one's)
        self._advance_stage(results)
        notes, progress.notes = progress.notes, []
        return notes

    def _advance_stage(self, results: Mapping[str, list[ChunkResult]]) -> None:
        for name, chunks in results.items():
            for chunk in chunks:
                if chunk.estimate is not None:
                    table = self._estimates[name]
                    table.allocate(self._tables[name].shape)  # type: ignore[arg-type]
                    table.write(chunk.index, chunk.estimate)
        if self._stage == len(self._levels):
            if self._pin is not None:  # (the gradient is read only for the pin)
                self._grow_pin(self._progress.stationary(self._gradient(), self.grad_tol))
            return
        level = self._levels[self._stage]
        gaps = {n: [c for c in chunks if c.gap is not None] for n, chunks in results.items()}
        above = [c.gap.amax() for n, chunks in gaps.items() if self._level_of[n] < self._stage for c in chunks
                 if c.gap.numel()]  # fmt: skip
        missing = float(torch.stack(above).amax()) if above else 0.0  # what the shifted constraints still miss
        shapes = {n: table_shape(self._blocks[n], self._tables[n].shape) for n in level}  # type: ignore[arg-type]
        given = self._progress.see({n: [(c.index, c.gap) for c in gaps[n]] for n in level}, shapes, self.tol)
        empty = all(shape[0] == 0 for shape in shapes.values())  # nothing to find: the stage is over
        stationary = self._progress.stationary(self._gradient(), self.grad_tol)
        self._grow_pin(stationary)
        raised = stationary and given and not empty and self._raise_penalty(missing)
        evidence = empty or (given and self._progress.confirmed_all() and missing <= self.tol and stationary)
        calm = None
        if raised:  # estimates at another penalty do not make a window with the next ones
            self._progress.window.clear()
        elif not empty and given and self._progress.full:  # a window holds updates that gave every row
            self._progress.snap({n: self._estimates[n].values for n in level}, self.window)
            if not evidence and not stationary:
                calm = calm_window(self._progress.window, self.window, self.tol, self.rtol, missing)
        cap = self._caps[self._stage]
        ran = self.outer_iteration - self._stage_start()
        if not evidence and cap is None and ran >= STALL_WARNING:
            self._progress.note_once(
                "stall",
                f"StagedALM: stage {self._stage} has not settled after {ran} outer iterations (the estimate's change "
                f"{self._progress.last_change:.3g}, the constraints above missing {missing:.3g}, tol {self.tol:g}); "
                "inexact inner solves never settle to tol: set max_stage_iterations, or solve the inner problems "
                "to stationarity",
            )
        if evidence or calm is not None or (cap is not None and ran >= cap):
            if calm is not None:
                self._calm[self._stage] = calm.spread
            elif not evidence:
                self._capped[self._stage] = Capped(max(self._progress.last_change, missing), self._progress.ratio())
            for name in level:
                estimate = self._estimates[name]
                self._shifts[name].allocate(self._tables[name].shape)  # type: ignore[arg-type]
                if estimate.values is not None:
                    value = estimate.external()
                    if calm is not None:
                        value = calm.shifts[name].reshape(value.shape)
                    self._shifts[name].write(None, value.clone())
                estimate.clear()
            if evidence and not empty:
                self._pin_stage(level)
            self._stage += 1
            self._stage_ends.append(self.outer_iteration)
            self._progress = _Progress(warned=self._progress.warned & {"gradients"})
            self._set_boost(1.0)

    def _raise_penalty(self, missing: float) -> bool:
        r"""After a stationary inner solve: where the shifted constraints above still miss by more than ``tol`` and
        by more than :data:`PROGRESS` of what they missed at the stage's last such update, the stage's penalty is
        multiplied by 10, up to ``max_penalty`` (and what every block's dtype holds): the ALM's rate on a stage is
        about :math:`w/(w+\gamma\sigma^2)`, :math:`\sigma` the smallest singular value of the active constraints
        above, so a slow stage needs a larger :math:`\gamma`."""
        before, self._progress.missing = self._progress.missing, missing
        boost = min(10 * self._boost, self.max_penalty / self.stage_penalty)
        if missing <= self.tol or missing <= PROGRESS * before or boost <= self._boost:
            return False
        if any(self.stage_penalty * boost > torch.finfo(b.dtype).max for b in self._blocks.values()):
            return False
        self._set_boost(boost)
        return True

    def _set_boost(self, boost: float) -> None:
        if boost != self._boost:
            self._boost = boost
            self._penalties.set(self._in_force(self._penalties_at(self.outer_iteration)))

    def _in_force(self, penalties: dict[str, float]) -> dict[str, float]:
        return penalties if self._boost == 1.0 else {n: self._boost * v for n, v in penalties.items()}

    def _pin_stage(self, level: Sequence[str]) -> None:
        r"""At the end of an exactly solved stage: the level's multipliers start at its distance gradient
        :math:`-w\hat s`, and the multipliers of the levels down to it, a null combination there, become the pin
        (only without the objective in the stage: with it, they cancel the objective's gradient, not each other)."""
        for name in level:
            self._tables[name].allocate(self._tables[name].shape or self._shifts[name].shape)  # type: ignore[arg-type]
            self._tables[name].write(None, -self.distance_weight * self._shifts[name].values)  # type: ignore[operator]
        if self.objective_weight != 0:
            return
        combination = {n: t.values.clone() for n, t in self._tables.items()
                       if self._level_of[n] <= self._stage and t.values is not None and t.values.numel()}  # fmt: skip
        self._pin = _Pin(combination, 1.0, self._parameters())

    def _grow_pin(self, stationary: bool) -> None:
        """Add the pin at its scale and double the scale, where the inner solve was stationary, the parameters moved
        by more than ``tol`` since the last update, and the doubled pin's round-off in the gradient (its largest
        entry times the dtype's eps) stays below :data:`PIN_ROUNDOFF` of ``grad_tol``. Where the parameters moved
        more after each of :data:`RISES` growths in a row than before it, the pin pushes the iterate instead of
        holding it (the combination is null only up to the stage's last gradient: on linear levels, whose pin adds
        no curvature, that part grows with the scale): those growths are taken back and the pin grows no more."""
        pin = self._pin
        if pin is None:
            return
        now, before = self._parameters(), pin.params
        pin.params, grown, pin.moved = now, pin.moved, None  # (a growth is judged at the next update only)
        if pin.frozen or not stationary or before is None or not pin.combination or [a.shape for a in now] != [
                b.shape for b in before]:  # fmt: skip
            pin.rises = 0
            return  # (parameters added or reshaped since the last update: their movement is not known)
        moved = max((float((a - b).abs().max()) for a, b in zip(now, before, strict=True) if a.numel()), default=0.0)
        pin.rises = pin.rises + 1 if grown is not None and moved > grown else 0
        if pin.rises >= RISES:
            taken = pin.scale * (1 - 0.5**RISES)  # the last RISES growths: scale/2 + scale/4 + ...
            pin.scale, pin.frozen = pin.scale * 0.5**RISES, True
            self._add_pin(-taken)
            return
        size = max(float(v.abs().max()) * torch.finfo(v.dtype).eps for v in pin.combination.values())
        if moved <= self.tol or 2 * pin.scale * size > PIN_ROUNDOFF * self.grad_tol:
            return
        self._add_pin(pin.scale)
        pin.scale, pin.moved = 2 * pin.scale, moved

    def _add_pin(self, scale: float) -> None:
        """Add ``scale`` times the pin's combination to the multipliers."""
        for name, v in self._pin.combination.items():  # type: ignore[union-attr]
            table = self._tables[name]
            table.write(None, table.values + scale * v.reshape(table.values.shape))  # type: ignore[union-attr]

    def _parameters(self) -> list[Tensor]:
        return [p.detach().clone() for g in self.optimizer.param_groups for p in g["params"]]

    def _gradient(self) -> float | None:
        """The gradient norm at the last :meth:`step` since the last update, else of the parameters' ``.grad`` now
        (as a custom solver leaves it); None (with a warning, once) when there is none."""
        stepped, self._progress.step_grad = self._progress.step_grad, None
        if stepped is not None:
            return math.sqrt(float(stepped))
        params = [p for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
        if params:
            return math.sqrt(float(grad_sq_norm(params)))
        self._progress.note_once(
            "gradients",
            "StagedALM: the parameters have no gradients at this outer update and no StagedALM.step ran since the "
            "last one (set to None after the step?); without them a stage cannot tell a settled shift from a "
            "stalled solver, and ends only by max_stage_iterations",
        )
        return None

    def _decisions(self) -> list[tuple[Status, Limit, Limit]]:
        """A level whose stage has ended has its frozen shift: infeasible if it is above ``feasibility_tol`` by more
        than what the shifted constraint still misses, feasible if below by as much; a level whose stage has not
        ended is not settled."""
        out = []
        last = self._state.figures
        for k, level in enumerate(self._levels):
            if self.outer_iteration == 0 or not all(n in last for n in level) or all(last[n].rows == 0 for n in level):
                out.append(decide((), self.feasibility_tol))
                continue
            figures = [last[n].floats() for n in level]
            now = Limit(max(f[3] for f in figures), math.inf)
            if k >= self._stage:
                out.append(("not settled", now, Limit(max(f[1] for f in figures), math.inf)))
                continue
            frozen = max(float(row_norms(self._shifts[n].values).max()) if self._shifts[n].values is not None
                         and self._shifts[n].values.numel() else 0.0 for n in level)  # fmt: skip
            if k in self._capped:  # frozen on the cap: how far it is from settled is not known
                out.append(("not settled", Limit(frozen, math.inf), Limit(frozen, math.inf)))
                continue
            shift = Limit(frozen, max(abs(now.value - frozen), self._calm.get(k, 0.0)))
            status: Status = "infeasible" if shift.lower > self.feasibility_tol else (
                "feasible" if shift.upper <= self.feasibility_tol else "not settled")  # fmt: skip
            out.append((status, shift, shift))
        return out

    # ------------------------------------------------------------------ checkpoints
    def _dump(self) -> dict[str, Any]:
        """:meth:`HierarchicalALM.state_dict` plus the stage, its history and the shift tables."""
        state = super()._dump()
        state["stages"] = {
            "stage": self._stage,
            "stage_ends": list(self._stage_ends),
            "shifts": {n: t.dump() for n, t in self._shifts.items()},
            "estimates": {n: t.dump() for n, t in self._estimates.items()},
            "evidence": {"grad": self._progress.grad, "grad_max": self._progress.grad_max,
                         "last_change": self._progress.last_change, "warned": sorted(self._progress.warned),
                         "missing": self._progress.missing,
                         "seen": {n: m.clone() for n, m in self._progress.seen.items()},
                         "confirmed": {n: m.clone() for n, m in self._progress.confirmed.items()}},
            "capped": {str(k): list(v) for k, v in self._capped.items()},
            "calm": {str(k): v for k, v in self._calm.items()},
            "window": [{n: t.clone() for n, t in snap.items()} for snap in self._progress.window],
            "boost": self._boost,
            "pin": None if self._pin is None else {
                "combination": {n: t.clone() for n, t in self._pin.combination.items()}, "scale": self._pin.scale,
                "params": None if self._pin.params is None else [t.clone() for t in self._pin.params],
                "moved": self._pin.moved, "frozen": self._pin.frozen, "rises": self._pin.rises},
        }  # fmt: skip
        return state

    def _loader(self, state_dict: Mapping[str, Any]) -> Callable[[], None]:
        """What HierarchicalALM checks (so a wrong multiplier is named as such), then the stage part, before anything
        is written."""
        method = state_dict.get("method") if isinstance(state_dict, Mapping) else None
        if method is not None and method != type(self).__name__:
            raise ValueError(f"the state dict was written by a {method}; this is a {type(self).__name__}")
        base = super()._loader(state_dict)
        stages = state_dict.get("stages") if isinstance(state_dict, Mapping) else None
        keys = {"stage", "stage_ends", "shifts", "estimates"}
        if not isinstance(stages, Mapping) or not keys <= set(stages):
            raise ValueError("not a StagedALM state dict (no complete 'stages' entry)")
        stage, ends = stages["stage"], stages["stage_ends"]
        if isinstance(stage, bool) or not isinstance(stage, int) or not 0 <= stage <= len(self._levels):
            raise ValueError(f"state dict stage must be an int in [0, {len(self._levels)}], got {stage!r}")
        if not isinstance(ends, (list, tuple)) or len(ends) != stage:
            raise ValueError(f"state dict has stage ends {ends!r} for stage {stage} (one per finished stage)")
        i = state_dict.get("outer_iteration")
        if (
            not all(isinstance(e, int) and not isinstance(e, bool) for e in ends)
            or list(ends) != sorted(ends)
            or (ends and (ends[0] < 1 or not isinstance(i, int) or ends[-1] > i))
        ):
            raise ValueError(f"state dict stage ends {list(ends)} must be increasing ints in [1, {i}]")
        checked = {}
        for key, tables in (("shifts", self._shifts), ("estimates", self._estimates)):
            saved = dict(stages[key])
            if set(saved) != set(tables):
                raise ValueError(f"state dict {key} are for blocks {sorted(saved)}, this StagedALM's: {sorted(tables)}")
            checked[key] = {n: tables[n].check(v) for n, v in saved.items()}
        progress, capped, calm = self._checked_evidence(state_dict, stage)
        pin = self._checked_pin(state_dict, stages.get("pin"), stage)
        boost = stages.get("boost", 1.0)  # (absent in older state dicts: none raised)
        top = self.max_penalty / self.stage_penalty if stage < len(self._levels) else 1.0  # (the last stage: none)
        if isinstance(boost, bool) or not isinstance(boost, (int, float)) or not 1 <= boost <= top:
            raise ValueError(f"the state dict's stage {stage} penalty is {boost!r} times penalty; this StagedALM "
                             f"allows 1 to {top:g} there (max_penalty {self.max_penalty:g}, penalty "
                             f"{self.stage_penalty:g}; the last stage is never raised)")  # fmt: skip

        def write() -> None:
            base()
            for key, tables in (("shifts", self._shifts), ("estimates", self._estimates)):
                for n, value in checked[key].items():
                    tables[n].load(value)
            self._stage, self._stage_ends = stage, list(ends)
            self._progress, self._capped, self._calm, self._pin = progress, capped, calm, pin
            self._set_boost(float(boost))

        return write

    def _checked_pin(self, state_dict: Mapping[str, Any], saved: object, stage: int) -> _Pin | None:
        """The pin from a state dict (absent in older ones: none): tables shaped as the multipliers of blocks of
        ended stages, a scale >= 1, and the parameters at the last update (shaped as the optimizer's)."""
        if saved is None:
            return None
        try:
            combination, scale = dict(saved["combination"]), float(saved["scale"])  # type: ignore[index]
            params = saved.get("params")  # type: ignore[union-attr]
            moved, rises = saved.get("moved"), int(saved.get("rises", 0))  # type: ignore[union-attr]
            moved = None if moved is None else float(moved)
            frozen = saved.get("frozen", False)  # type: ignore[union-attr]
        except (TypeError, ValueError, KeyError, AttributeError) as err:
            raise ValueError(f"state dict stage pin is malformed ({err!r})") from None
        mine = [p for g in self.optimizer.param_groups for p in g["params"]]
        if params is not None and (
            not isinstance(params, (list, tuple))
            or len(params) != len(mine)
            or any(not isinstance(t, Tensor) or t.shape != p.shape for t, p in zip(params, mine, strict=False))
        ):
            raise ValueError(f"state dict stage pin parameters must be {len(mine)} tensors shaped as the optimizer's "
                             "parameters")  # fmt: skip
        if not (math.isfinite(scale) and scale >= 1):
            raise ValueError(f"state dict stage pin scale must be finite and >= 1, got {scale!r}")
        if not ((moved is None or moved >= 0) and rises >= 0 and isinstance(frozen, bool)):
            raise ValueError(f"state dict stage pin has moved {moved!r}, rises {rises!r}, frozen {frozen!r}: want "
                             "None or a number >= 0, an int >= 0 and a bool")  # fmt: skip
        multipliers, out = state_dict.get("multipliers"), {}
        for n, t in combination.items():
            lam = multipliers.get(n) if isinstance(multipliers, Mapping) else None
            if n not in self._blocks or self._level_of[n] >= stage or not isinstance(t, Tensor) or \
                    not t.is_floating_point() or not bool(torch.isfinite(t).all()) or \
                    not isinstance(lam, Tensor) or t.numel() != lam.numel():  # fmt: skip
                raise ValueError(f"state dict stage pin entry {n!r} must be a finite tensor shaped as the multipliers "
                                 f"of a block whose stage has ended (before stage {stage})")  # fmt: skip
            out[n] = t.to(self._device, self._blocks[n].dtype).clone()
        kept = None if params is None else [t.detach().to(p.device, p.dtype).clone() for t, p in zip(params, mine)]
        return _Pin(out, scale, kept, moved, frozen, rises)

    def _checked_evidence(
        self, state_dict: Mapping[str, Any], stage: int
    ) -> tuple[_Progress, dict[int, Capped], dict[int, float]]:
        """The stage's evidence, the capped and the calm-ended stages from a state dict (absent before lexalm 0.2:
        none; no confirmed rows before 0.2.1: every row is confirmed again; no window before 0.3: it starts again)."""
        stages = state_dict["stages"]
        ev, capped = stages.get("evidence", {}), stages.get("capped", {})
        try:
            calm = {int(k): float(v) for k, v in dict(stages.get("calm", {})).items()}
            window = [dict(snap) for snap in stages.get("window", [])]
            masks = {key: {str(n): m for n, m in dict(ev.get(key, {})).items()} for key in ("seen", "confirmed")}
            grad, grad_max = ev.get("grad"), float(ev.get("grad_max", 0.0))
            last_change, warned = float(ev.get("last_change", math.inf)), {str(w) for w in ev.get("warned", [])}
            missing = float(ev.get("missing", math.inf))
            if not missing >= 0:
                raise ValueError(f"missing must be >= 0 or inf, got {missing!r}")
            caps = {int(k): Capped(float(v[0]), float(v[1])) for k, v in dict(capped).items()}
        except (TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"state dict stage evidence is malformed ({err})") from None
        for what, levels in (("capped", caps), ("calm", calm)):
            if any(not 0 <= k < stage for k in levels):
                raise ValueError(f"state dict marks levels {sorted(levels)} {what}; stages before {stage} have ended")
        level = set(self._levels[stage]) if stage < len(self._levels) else set()
        multipliers = state_dict.get("multipliers")
        for key, saved in masks.items():
            for n, mask in saved.items():
                lam = multipliers.get(n) if isinstance(multipliers, Mapping) and n in level else None
                rows = table_shape(self._blocks[n], tuple(lam.shape))[0] if isinstance(lam, Tensor) else None
                if n not in level or not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.shape != (rows,):
                    raise ValueError(
                        f"state dict stage evidence {key!r} of {n!r} must be a bool tensor of one entry per row of a "
                        f"block of stage {stage}'s level, got {mask!r:.80}"
                    )
        seen, confirmed = ({n: m.cpu().clone() for n, m in masks[key].items()} for key in ("seen", "confirmed"))
        lams = {n: multipliers.get(n) if isinstance(multipliers, Mapping) else None for n in level}
        for snap in window:
            if set(snap) != level or any(not isinstance(t, Tensor) or not isinstance(lams[n], Tensor)
                                         or t.numel() != lams[n].numel() for n, t in snap.items()):  # fmt: skip
                raise ValueError(f"state dict stage window entries must give one estimate table per block of stage "
                                 f"{stage}'s level ({sorted(level)}), shaped as its multipliers")  # fmt: skip
        progress = _Progress(seen, confirmed, None if grad is None else float(grad), grad_max, last_change, warned,
                             window=[{n: t.to(self._device, self._blocks[n].dtype).reshape(
                                 table_shape(self._blocks[n], tuple(lams[n].shape))).clone()
                                 for n, t in snap.items()} for snap in window], missing=missing)  # fmt: skip
        return progress, caps, calm


@dataclass
class _Progress:
    """What a stage has shown so far: per block, the rows given in it and the rows confirmed (their estimate calm
    between their last two updates); the gradient norms at its updates; the warnings given."""

    seen: dict[str, Tensor] = field(default_factory=dict)
    confirmed: dict[str, Tensor] = field(default_factory=dict)
    grad: float | None = None
    grad_max: float = 0.0
    last_change: float = math.inf
    warned: set[str] = field(default_factory=set)
    step_grad: Tensor | None = None  # the squared gradient norm at the last step since the update (not saved)
    full: bool = False  # whether the last update gave every row of the level (not saved: set by every update)
    window: list[dict[str, Tensor]] = field(default_factory=list)  # the level's estimates at its last updates
    missing: float = math.inf  # what the shifted constraints above missed at the stage's last stationary update
    notes: list[Note] = field(default_factory=list)  # warnings for the update's end (not saved)

    def given_before(self, name: str, index: Tensor | None, rows: int, device: torch.device) -> Tensor:
        """Which of the rows (``index``; ``None``: all ``rows``) an earlier update of the stage gave."""
        mask = self.seen.get(name)
        if mask is None:
            return torch.zeros(rows, dtype=torch.bool, device=device)
        return (mask if index is None else mask[index.cpu()]).to(device)

    def see(self, given: Mapping[str, list[tuple[Tensor | None, Tensor]]], shapes: Mapping[str, tuple[int, ...]],
            tol: float) -> bool:  # fmt: skip
        """Mark the rows given (per chunk: its index and each row's change) and confirm those that changed by at most
        ``tol``; True when the update gave rows. ``self.full`` says whether it gave every row of the level."""
        changes, self.full = [], True
        for name, chunks in given.items():
            seen = self.seen.setdefault(name, torch.zeros(shapes[name][0], dtype=torch.bool))
            confirmed = self.confirmed.setdefault(name, torch.zeros(shapes[name][0], dtype=torch.bool))
            now = torch.zeros(shapes[name][0], dtype=torch.bool)
            for index, change in chunks:
                at, change = (slice(None) if index is None else index.cpu()), change.cpu()
                seen[at] = now[at] = True
                confirmed[at] = change <= tol
                if change.numel():
                    changes.append(change.amax())
            self.full = self.full and bool(now.all())
        if changes:
            self.last_change = float(torch.stack(changes).amax())
        return bool(changes)

    def confirmed_all(self) -> bool:
        return all(bool(m.all()) for m in self.confirmed.values())

    def snap(self, estimates: Mapping[str, Tensor | None], window: int) -> None:
        """Keep a copy of the level's estimates; the last ``window`` are kept."""
        if any(v is None for v in estimates.values()):
            return
        self.window.append({n: v.clone() for n, v in estimates.items()})  # type: ignore[union-attr]
        del self.window[:-window]

    def stationary(self, grad: float | None, grad_tol: float) -> bool:
        """Take one update's gradient norm; whether the inner solve ended stationary."""
        self.grad = grad
        if grad is not None:
            self.grad_max = max(self.grad_max, grad)
        return grad is not None and (grad <= grad_tol or grad <= 1e-3 * self.grad_max)

    def ratio(self) -> float:
        return math.nan if self.grad is None or self.grad_max == 0 else self.grad / self.grad_max

    def note_once(self, kind: str, message: str, category: type[Warning] = RuntimeWarning) -> None:
        """Keep a warning of ``kind`` to give after the update's writes, unless one was given."""
        if kind not in self.warned:
            self.notes.append((message, category))
            self.warned.add(kind)


@dataclass
class _Pin:
    """The multipliers' null combination at the end of the last exactly solved stage, the scale it is added at
    next, and the parameters at the last outer update (to tell whether the iterate still moves)."""

    combination: dict[str, Tensor]
    scale: float = 1.0
    params: list[Tensor] | None = None
    moved: float | None = None  # how far the parameters had moved when it grew at the last update (None: it did not)
    frozen: bool = False  # whether growths were taken back: it grows no more
    rises: int = 0  # how many growths in a row the parameters moved more after than before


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
        trend = (steps > 0).all(0) | (steps < 0).all(0)  # an entry that moves one way: extrapolate it
        first, last = steps[0].abs(), steps[-1].abs()
        rho = (last / first) ** (1 / (len(steps) - 1))
        remaining = torch.where(rho < 1, last * rho / (1 - rho), torch.full_like(rho, math.inf))
        left = max(left, float(torch.where(trend, remaining, torch.zeros_like(rho)).max()))
        value = torch.where(trend, t[-1], t.mean(0))  # the newest where it moves one way, else the mean
        shifts[n] = value.to(snaps[-1][n].dtype).reshape(snaps[-1][n].shape)
    if spread == 0.0 or spread > tau or left > tau or missing > tau:  # bit-identical: a solver that stopped moving
        return None
    return Calm(shifts, spread + left)


def _row_max_abs(t: Tensor) -> Tensor:
    """Each row's largest absolute entry (shape ``(R, ...)`` to ``(R,)``)."""
    return t.abs() if t.ndim == 1 else t.abs().flatten(1).amax(dim=1)
