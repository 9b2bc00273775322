r"""Stages: the lexicographic answer level by level, through frozen closest-feasible shifts (the method of
:class:`~lexalm.StagedALM`).

An accelerated variant of :class:`~lexalm.HierarchicalALM`'s paper method. With penalty ratios alone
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
of itself; an entry that moves one way through the window (or stops moving) is extrapolated geometrically,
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
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from .. import functional as F
from .._checks import bounded_int, caller_level, finite_real, flag, positive_finite, positive_int
from ..cones import row_norms
from ..method import Advance, View
from ..multipliers import Checked
from ..problem import Problem
from ..report import RowStats
from ..residuals import Rows, table_shape
from ..state import Decision
from ..status import Limit, Status, decide
from ..tables import TablesView, Write
from ..update import ChunkResult
from .evidence import Calm, Notes, calm_window, gradient_norm, largest, row_max_abs
from .stage_state import Capped, Pin, Progress, StagedState

__all__ = ["MAX_BOOST", "PIN_ROUNDOFF", "PROGRESS", "RISES", "STALL_WARNING", "Stages"]

PIN_ROUNDOFF = 1e-2  # the pin grows while its round-off in the gradient stays below this part of grad_tol
PROGRESS = 0.5  # a stationary update whose constraints above miss more than this part of the last raises the penalty
MAX_BOOST = 1e3  # the default max_penalty, as a factor on ``penalty``
RISES = 3  # growths in a row after which the parameters moved more: the pin pushes, its last growths are taken back
STALL_WARNING = 50  # a stage without max_stage_iterations warns once after this many outer iterations


class Stages:
    r"""The stages of :class:`StagedALM` as a method (:mod:`lexalm.method`; see the module text).

    Args:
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
            parameters at the last :meth:`~StagedALM.step` before the outer update (or, if the
            base optimizer was stepped directly, their ``.grad`` at the update) is
            at most ``grad_tol``, or at most 1e-3 of the largest seen in the stage.
            A stalled solver (an estimate that stops changing because the iterate
            stopped moving) does not pass. Gradients zeroed in place after
            :meth:`~StagedALM.step` do no harm; after a direct step of the base optimizer they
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
            its cap reads "not settled" in the report; :attr:`StagedALM.capped` gives the estimate's last change and
            the gradient's ratio to its largest, which say how far from settled it was.
        max_penalty: The most a slow stage raises its penalty to (default ``1000 * penalty``; ``penalty``: never
            raised). After a stationary inner solve whose shifted constraints above still miss by more than ``tol`` and
            by more than half of what they missed at the stage's last stationary update, the stage's penalty goes up by
            10: a stage contracts by about :math:`w/(w+\gamma\sigma^2)`, :math:`\sigma` the smallest singular value of
            the active constraints above (one-sided rows counted one way), not :math:`w/(w+\gamma)`. Each stage starts
            again at ``penalty``; a raise empties the calm window (estimates at two penalties are no window). The raise
            follows the stationarity test (``grad_tol``), not the optimizer: a few steps of SGD or Adam never pass it,
            but a full-batch SGD run to its gradient tolerance does, and a fixed step can then be too long for the
            raised penalty (give ``max_penalty=penalty``); in float32 a ``grad_tol`` of 1e-6 is seldom met.
        raise_last: Raise the last stage's penalty too, by the same rule (off by default: the shifted problem's ALM
            then keeps ``penalty``): an answer whose multipliers are large (a steep trade-off with the objective)
            builds them at :math:`\gamma` times the violation per update, slowly at a bounded penalty.
        advice, owner: What the warning of a stage that does not settle advises and whose it says it is (the
            method that runs these stages; not settings, so not checked on a load).
    """

    name = "Stages"
    schedules = True
    key = "stages"
    tables = ("shifts", "estimates")
    observes_steps = True

    def __init__(
        self,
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
        raise_last: bool = False,
        advice: str = "set max_stage_iterations, or solve the inner problems to stationarity",
        owner: str = "StagedALM",
    ) -> None:
        self.advice, self.owner = advice, owner  # what its warnings say (not a setting: not checked on load)
        self.raise_last = flag(raise_last, "raise_last")
        self.stage_penalty = positive_finite(penalty, "penalty")
        self.max_penalty = MAX_BOOST * self.stage_penalty if max_penalty is None else positive_finite(
            max_penalty, "max_penalty")  # fmt: skip
        if self.max_penalty < self.stage_penalty or not math.isfinite(self.max_penalty):
            raise ValueError(f"max_penalty must be finite and at least penalty ({penalty:g}), got {max_penalty!r} "
                             f"({self.max_penalty:g})")  # fmt: skip
        self.distance_weight = positive_finite(distance_weight, "distance_weight")
        self.objective_weight = finite_real(objective_weight, "objective_weight")
        if self.objective_weight < 0:
            raise ValueError(f"objective_weight must be finite and >= 0, got {objective_weight!r}")
        self.tol, self.grad_tol = positive_finite(tol, "tol"), positive_finite(grad_tol, "grad_tol")
        self.window, self.rtol = bounded_int(window, "window", 3), positive_finite(rtol, "rtol")
        bad = (f"max_stage_iterations must be a positive int, None or one of those per level, got "
               f"{max_stage_iterations!r}")  # fmt: skip
        if not (max_stage_iterations is None or isinstance(max_stage_iterations, int)) and (
            not isinstance(max_stage_iterations, Sequence) or isinstance(max_stage_iterations, str)
        ):
            raise TypeError(bad)
        caps = max_stage_iterations if isinstance(max_stage_iterations, Sequence) else [max_stage_iterations]
        for cap in caps:
            if cap is not None:
                try:
                    positive_int(cap, "max_stage_iterations")
                except (TypeError, ValueError):
                    raise ValueError(bad) from None
        self.max_stage_iterations = max_stage_iterations

    def caps(self, levels: int) -> list[int | None]:
        """Each level's stage cap (``None``: none)."""
        caps = self.max_stage_iterations
        if caps is None or isinstance(caps, int):
            return [caps] * levels
        if len(caps) != levels:
            raise ValueError(f"max_stage_iterations gives {len(caps)} values for {levels} levels")
        return list(caps)

    def __repr__(self) -> str:
        return f"Stages(penalty={self.stage_penalty:g}, window={self.window}, tol={self.tol:g})"

    def settings(self) -> dict[str, Any]:
        """What a state dict records of the settings (the evidence a stage gathered is only meaningful under them)."""
        caps = self.max_stage_iterations
        return {"penalty": self.stage_penalty, "max_penalty": self.max_penalty, "distance_weight": self.distance_weight,
                "objective_weight": self.objective_weight, "tol": self.tol, "grad_tol": self.grad_tol,
                "window": self.window, "rtol": self.rtol, "raise_last": self.raise_last,
                "max_stage_iterations": list(caps) if isinstance(caps, Sequence) else caps}  # fmt: skip

    def _check_settings(self, saved: object, levels: int) -> None:
        """A state dict's settings against these: a difference is refused, naming it; none recorded (a state dict
        of lexalm before 0.4) is said, since it cannot be checked."""
        ours = self.settings()
        if saved is None:
            warnings.warn("the StagedALM state dict records no settings (written by an older lexalm): its stages "
                          "continue under this StagedALM's settings, which cannot be checked against those it ran "
                          "with", UserWarning, stacklevel=caller_level())  # fmt: skip
            return
        if not isinstance(saved, Mapping) or set(saved) != set(ours):
            raise ValueError(f"state dict stage settings must give {sorted(ours)}, got {saved!r:.120}")
        same = {"max_stage_iterations": lambda a, b: _per_level(a, levels) == _per_level(b, levels)}
        differ = [f"{k} {saved[k]!r} there, {v!r} here" for k, v in ours.items()
                  if not same.get(k, lambda a, b: a == b)(saved[k], v)]  # fmt: skip
        if differ:
            raise ValueError(
                "the state dict's StagedALM ran with other settings: "
                + "; ".join(differ)
                + " (the stage's evidence was gathered under them; build the StagedALM with the same)"
            )

    # ------------------------------------------------------------------ the method
    def initial(self, problem: Problem) -> StagedState:
        self.caps(len(problem.levels))  # (the caps must fit the levels)
        return StagedState()

    def in_force(self, view: View, state: StagedState, penalties: Mapping[str, float]) -> dict[str, float]:
        return dict(penalties) if state.boost == 1.0 else {n: state.boost * v for n, v in penalties.items()}

    def objective_term(self, view: View, state: StagedState, objective: Tensor) -> Tensor:
        return objective if state.stage == len(view.problem.levels) else self.objective_weight * objective

    def term(self, view: View, state: StagedState, name: str, rows: Rows) -> Tensor:
        level, block, reduction = view.problem.level_of[name], view.problem.blocks[name], view.problem.reduction(name)
        if level < state.stage:
            c = rows.values - view.tables.gather("shifts", name, rows)
            lam = view.tables.gather("multipliers", name, rows)
            return F.penalty_term(c, lam, view.penalties.tensors[name], block.cone, reduction)
        if level == state.stage:
            return F.distance_term(rows.values, self.distance_weight, block.cone, reduction)
        return rows.values.new_zeros(())

    def evaluate(self, view: View, state: StagedState, name: str, rows: Rows) -> ChunkResult:
        """Above the stage: the shifted constraints' multipliers, and what they still miss (the gap). The stage's
        level: its shift estimate and how far it moved since the last outer update (the gap). Below: nothing."""
        level, block, gamma = view.problem.level_of[name], view.problem.blocks[name], view.penalties.tensors[name]
        lam = view.tables.gather("multipliers", name, rows)
        with torch.no_grad():
            c = rows.values.detach()
            violation = block.cone.displacement(c)
            if level < state.stage:
                s = view.tables.gather("shifts", name, rows)
                shifted = c.to(s.dtype) - s  # in the block's dtype, as its shift is kept: no rounding gap between them
                new = F.multiplier_update(shifted, lam, gamma, block.cone)
                left = F.shift_estimate(shifted, lam, gamma, block.cone)  # what the shifted constraint still misses
                return ChunkResult(rows.index, new, RowStats.of(violation, s + left), gap=row_max_abs(left))
            if level == state.stage:
                estimate = violation.to(block.dtype, copy=True)  # as the table keeps it (never the user's tensor)
                change = row_max_abs(estimate - view.tables.gather("estimates", name, rows))
                given = state.progress.given_before(name, rows.index, change.shape[0], change.device)
                change = torch.where(given, change, torch.full_like(change, math.inf))  # a first estimate: no change
                return ChunkResult(rows.index, lam, RowStats.of(violation, violation), estimate=estimate, gap=change)
            return ChunkResult(rows.index, lam, RowStats.of(violation, violation))

    def advance(
        self, view: View, state: StagedState, results: Mapping[str, list[ChunkResult]], gradient: Tensor | None
    ) -> Advance[StagedState]:
        """Keep the stage's estimates and evidence; end the stage on the evidence of ``tol``, a calm window or its cap.
        The warnings come once per kind and stage ("gradients" once per run), after every write."""
        writes = [w for n, chunks in results.items() for c in chunks if c.estimate is not None
                  for w in (Write.allocate("estimates", n, view.tables.shape(n)),
                            Write.rows("estimates", n, c.index, c.estimate))]  # fmt: skip
        notes = Notes(state.progress.warned)
        tables = view.tables.then(writes)
        if state.stage == len(view.problem.levels):
            if state.pin is None:  # (the gradient is read only for the pin)
                return Advance(state, tuple(writes))
            progress, stationary = state.progress.stationary(self._gradient(view, gradient, notes), self.grad_tol)
            pin, grown = self._grow_pin(view, tables, state.pin, stationary)
            boost = state.boost
            if self.raise_last and progress.grad is not None and progress.grad <= self.grad_tol:
                missing = largest(c.gap for chunks in results.values() for c in chunks if c.gap is not None)
                boost, progress = self._raised(view.problem, progress.missing, missing, boost), replace(
                    progress, missing=missing)  # fmt: skip
            progress = replace(progress, warned=frozenset(notes.warned))
            state = replace(state, progress=progress, pin=pin, boost=boost)
            return Advance(state, (*writes, *grown), tuple(notes.notes))
        state, more = self._advance_stage(view, tables, state, results, gradient, notes)
        return Advance(state, (*writes, *more), tuple(notes.notes))

    def _advance_stage(
        self,
        view: View,
        tables: TablesView,
        state: StagedState,
        results: Mapping[str, list[ChunkResult]],
        gradient: Tensor | None,
        notes: Notes,
    ) -> tuple[StagedState, list[Write]]:
        problem, stage = view.problem, state.stage
        level = problem.levels[stage]
        gaps = {n: [c for c in chunks if c.gap is not None] for n, chunks in results.items()}
        missing = largest(c.gap for n, chunks in gaps.items() if problem.level_of[n] < stage for c in chunks)
        shapes = {n: table_shape(problem.blocks[n], tables.shape(n)) for n in level}  # type: ignore[arg-type]
        progress, given, full = state.progress.see({n: [(c.index, c.gap) for c in gaps[n]] for n in level}, shapes,
                                                   self.tol)  # fmt: skip
        empty = all(shape[0] == 0 for shape in shapes.values())  # nothing to find: the stage is over
        progress, stationary = progress.stationary(self._gradient(view, gradient, notes), self.grad_tol)
        pin, writes = self._grow_pin(view, tables, state.pin, stationary)
        tables = tables.then(writes)
        boost = state.boost
        if stationary and given and not empty:
            boost = self._raised(problem, progress.missing, missing, boost)
            progress = replace(progress, missing=missing)
        evidence = empty or (given and progress.confirmed_all() and missing <= self.tol and stationary)
        calm = None
        if boost != state.boost:  # estimates at another penalty do not make a window with the next ones
            progress = replace(progress, window=())
        elif not empty and given and full:  # a window holds updates that gave every row
            progress = progress.snap({n: tables.values("estimates", n) for n in level}, self.window)
            if not evidence and not stationary:
                calm = calm_window(progress.window, self.window, self.tol, self.rtol, missing)
        cap = self.caps(len(problem.levels))[stage]
        ran = view.outer.iteration - (state.ends[-1] if state.ends else 0)
        if not evidence and cap is None and ran >= STALL_WARNING:
            notes.once("stall", self._stalled(stage, ran, progress.last_change, missing))
        progress = replace(progress, warned=frozenset(notes.warned))
        state = replace(state, progress=progress, pin=pin, boost=boost)
        if evidence or calm is not None or (cap is not None and ran >= cap):
            return self._end_stage(view, tables, state, calm, evidence, empty, missing, writes)
        return state, writes

    def _stalled(self, stage: int, ran: int, change: float, missing: float) -> str:
        return (
            f"{self.owner}: stage {stage} has not settled after {ran} outer iterations (the estimate's change "
            f"{change:.3g}, the constraints above missing {missing:.3g}, tol {self.tol:g}); inexact inner solves "
            f"never settle to tol: {self.advice}"
        )

    def _end_stage(
        self,
        view: View,
        tables: TablesView,
        state: StagedState,
        calm: Calm | None,
        evidence: bool,
        empty: bool,
        missing: float,
        writes: list[Write],
    ) -> tuple[StagedState, list[Write]]:
        """Freeze the stage's shifts (a calm window's where it ended on one) and begin the next stage."""
        stage, progress = state.stage, state.progress
        capped, calmed = dict(state.capped), dict(state.calm)
        if calm is not None:
            calmed[stage] = calm.spread
        elif not evidence:
            capped[stage] = Capped(max(progress.last_change, missing), progress.ratio())
        level = view.problem.levels[stage]
        ended: list[Write] = []
        for name in level:
            ended.append(Write.allocate("shifts", name, tables.shape(name)))  # type: ignore[arg-type]
            if tables.values("estimates", name) is not None:
                value = tables.external("estimates", name)
                if calm is not None:
                    value = calm.shifts[name].reshape(value.shape)
                ended.append(Write.rows("shifts", name, None, value.clone()))
            ended.append(Write.load("estimates", name, Checked(None, None)))
        tables = tables.then(ended)
        pin = state.pin
        if evidence and not empty:
            pin, pinned = self._pin_stage(view, tables, stage, level, pin)
            ended += pinned
        fresh = Progress(warned=progress.warned & {"gradients"})
        ends = (*state.ends, view.outer.iteration)
        return StagedState(stage + 1, ends, fresh, capped, calmed, pin), [*writes, *ended]

    def _raised(self, problem: Problem, before: float, missing: float, boost: float) -> float:
        r"""The stage's penalty factor after a stationary inner solve: where the shifted constraints above still miss
        by more than ``tol`` and by more than :data:`PROGRESS` of what they missed at the stage's last such update, it
        is multiplied by 10, up to ``max_penalty`` (and what every block's dtype holds): the ALM's rate on a stage is
        about :math:`w/(w+\gamma\sigma^2)`, :math:`\sigma` the smallest singular value of the active constraints
        above, so a slow stage needs a larger :math:`\gamma`."""
        raised = min(10 * boost, self.max_penalty / self.stage_penalty)
        if missing <= self.tol or missing <= PROGRESS * before or raised <= boost:
            return boost
        if any(self.stage_penalty * raised > torch.finfo(b.dtype).max for b in problem.blocks.values()):
            return boost
        return raised

    def _pin_stage(
        self, view: View, tables: TablesView, stage: int, level: Sequence[str], pin: Pin | None
    ) -> tuple[Pin | None, list[Write]]:
        r"""At the end of an exactly solved stage: the level's multipliers start at its distance gradient
        :math:`-w\hat s`, and the multipliers of the levels down to it, a null combination there, become the pin
        (only without the objective in the stage: with it, they cancel the objective's gradient, not each other)."""
        writes = []
        for name in level:
            writes.append(Write.allocate("multipliers", name, tables.shape(name) or tables.shape(name, "shifts")))
            writes.append(Write.rows("multipliers", name, None, -self.distance_weight * tables.values("shifts", name)))
        if self.objective_weight != 0:
            return pin, writes
        tables = tables.then(writes)
        values = {n: tables.values("multipliers", n) for n, k in view.problem.level_of.items() if k <= stage}
        combination = {n: v.clone() for n, v in values.items() if v is not None and v.numel()}
        return Pin(combination, 1.0, _copies(view.parameters())), writes

    def _grow_pin(self, view: View, tables: TablesView, pin: Pin | None, stationary: bool) -> tuple[Pin | None, list]:
        """Add the pin at its scale and double the scale, where the inner solve was stationary, the parameters moved
        by more than ``tol`` since the last update, and the doubled pin's round-off in the gradient (its largest
        entry times the dtype's eps) stays below :data:`PIN_ROUNDOFF` of ``grad_tol``. Where the parameters moved
        more after each of :data:`RISES` growths in a row than before it, the pin pushes the iterate instead of
        holding it (the combination is null only up to the stage's last gradient: on linear levels, whose pin adds
        no curvature, that part grows with the scale): those growths are taken back and the pin grows no more."""
        if pin is None:
            return None, []
        now, before, grown = _copies(view.parameters()), pin.params, pin.moved
        pin = replace(pin, params=now, moved=None)  # (a growth is judged at the next update only)
        if pin.frozen or not stationary or before is None or not pin.combination or [a.shape for a in now] != [
                b.shape for b in before]:  # fmt: skip
            return replace(pin, rises=0), []  # (parameters added or reshaped since the last update: not known)
        moved = max((float((a - b).abs().max()) for a, b in zip(now, before, strict=True) if a.numel()), default=0.0)
        rises = pin.rises + 1 if grown is not None and moved > grown else 0
        if rises >= RISES:
            taken = pin.scale * (1 - 0.5**RISES)  # the last RISES growths: scale/2 + scale/4 + ...
            return replace(pin, scale=pin.scale * 0.5**RISES, frozen=True, rises=rises), _added(tables, pin, -taken)
        pin = replace(pin, rises=rises)
        size = max(float(v.abs().max()) * torch.finfo(v.dtype).eps for v in pin.combination.values())
        if moved <= self.tol or 2 * pin.scale * size > PIN_ROUNDOFF * self.grad_tol:
            return pin, []
        return replace(pin, scale=2 * pin.scale, moved=moved), _added(tables, pin, pin.scale)

    def _gradient(self, view: View, stepped: Tensor | None, notes: Notes) -> float | None:
        return gradient_norm(view, stepped, notes, NO_GRADIENT)

    def decisions(self, view: View, state: StagedState) -> list[Decision]:
        """A level whose stage has ended has its frozen shift: infeasible if it is above ``feasibility_tol`` by more
        than what the shifted constraint still misses, feasible if below by as much; a level whose stage has not
        ended is not settled."""
        out: list[Decision] = []
        outer, tol = view.outer, view.feasibility_tol
        for k, level in enumerate(view.problem.levels):
            if outer.iteration == 0 or not outer.given(level):
                out.append(decide((), tol))
                continue
            figures = [outer.figures[n].floats() for n in level]
            now = Limit(max(f.shift_max for f in figures), math.inf)
            if k >= state.stage:
                out.append(("not settled", now, Limit(max(f.violation_max for f in figures), math.inf)))
                continue
            shifts = [view.tables.values("shifts", n) for n in level]
            frozen = max((float(row_norms(s).max()) for s in shifts if s is not None and s.numel()), default=0.0)
            if k in state.capped:  # frozen on the cap: how far it is from settled is not known
                out.append(("not settled", Limit(frozen, math.inf), Limit(frozen, math.inf)))
                continue
            shift = Limit(frozen, max(abs(now.value - frozen), state.calm.get(k, 0.0)))
            status: Status = "infeasible" if shift.lower > tol else (
                "feasible" if shift.upper <= tol else "not settled")  # fmt: skip
            out.append((status, shift, shift))
        return out

    def to(self, state: StagedState, device: torch.device) -> StagedState:
        return state.to(device)

    # ------------------------------------------------------------------ checkpoints
    def dump(self, state: StagedState) -> dict[str, Any]:
        """The settings, the stage, its history and evidence (the shift and estimate tables are the ALM's to add)."""
        return {"settings": self.settings(), **state.dump()}

    def check_saved(self, view: View, saved: Mapping[str, Any], state_dict: Mapping[str, Any]) -> StagedState:
        """The stage part of a state dict, checked (the multipliers were checked before it)."""
        levels = len(view.problem.levels)
        if not {"stage", "stage_ends"} <= set(saved):
            raise ValueError("not a StagedALM state dict (no complete 'stages' entry)")
        self._check_settings(saved.get("settings"), levels)
        stage, ends = saved["stage"], saved["stage_ends"]
        stage = bounded_int(stage, "state dict stage", 0, levels)
        if not isinstance(ends, (list, tuple)) or len(ends) != stage:
            raise ValueError(f"state dict has stage ends {ends!r} for stage {stage} (one per finished stage)")
        i = state_dict.get("outer_iteration")
        if (
            not all(isinstance(e, int) and not isinstance(e, bool) for e in ends)
            or list(ends) != sorted(ends)
            or (ends and (ends[0] < 1 or not isinstance(i, int) or ends[-1] > i))
        ):
            raise ValueError(f"state dict stage ends {list(ends)} must be increasing ints in [1, {i}]")
        progress, capped, calm = self._checked_evidence(view, saved, state_dict, stage)
        pin = self._checked_pin(view, saved.get("pin"), state_dict, stage)
        boost = saved.get("boost", 1.0)  # (absent in older state dicts: none raised)
        top = self.max_penalty / self.stage_penalty if stage < levels or self.raise_last else 1.0
        if isinstance(boost, bool) or not isinstance(boost, (int, float)) or not 1 <= boost <= top:
            raise ValueError(
                f"the state dict's stage {stage} penalty is {boost!r} times penalty; this StagedALM "
                f"allows 1 to {top:g} there (max_penalty {self.max_penalty:g}, penalty "
                f"{self.stage_penalty:g}{'' if self.raise_last else '; the last stage is never raised'})"
            )
        return StagedState(stage, tuple(ends), progress, capped, calm, pin, float(boost))

    def _checked_pin(self, view: View, saved: object, state_dict: Mapping[str, Any], stage: int) -> Pin | None:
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
        mine = view.parameters()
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
        multipliers, out, problem = state_dict.get("multipliers"), {}, view.problem
        for n, t in combination.items():
            lam = multipliers.get(n) if isinstance(multipliers, Mapping) else None
            if n not in problem.blocks or problem.level_of[n] >= stage or not isinstance(t, Tensor) or \
                    not t.is_floating_point() or not bool(torch.isfinite(t).all()) or \
                    not isinstance(lam, Tensor) or t.numel() != lam.numel():  # fmt: skip
                raise ValueError(f"state dict stage pin entry {n!r} must be a finite tensor shaped as the multipliers "
                                 f"of a block whose stage has ended (before stage {stage})")  # fmt: skip
            out[n] = t.to(view.device, problem.blocks[n].dtype).clone()
        kept = None if params is None else tuple(t.detach().to(p.device, p.dtype).clone() for t, p in zip(params, mine))
        return Pin(out, scale, kept, moved, frozen, rises)

    def _checked_window(
        self,
        view: View,
        masks: Mapping[str, Mapping[str, Any]],
        window: list,
        state_dict: Mapping[str, Any],
        stage: int,
    ) -> tuple[Mapping[str, Tensor], ...]:
        """The rows-seen and confirmed masks checked against the saved multipliers' rows, and the calm window's
        estimate tables, as the estimates table keeps them."""
        problem = view.problem
        level = set(problem.levels[stage]) if stage < len(problem.levels) else set()
        multipliers = state_dict.get("multipliers")
        lams = {n: multipliers.get(n) if isinstance(multipliers, Mapping) else None for n in level}
        for key, saved in masks.items():
            for n, mask in saved.items():
                lam = lams.get(n)
                rows = table_shape(problem.blocks[n], tuple(lam.shape))[0] if isinstance(lam, Tensor) else None
                if n not in level or not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.shape != (rows,):
                    raise ValueError(
                        f"state dict stage evidence {key!r} of {n!r} must be a bool tensor of one entry per row of a "
                        f"block of stage {stage}'s level, got {mask!r:.80}"
                    )
        for snap in window:
            if set(snap) != level or any(not isinstance(t, Tensor) or not isinstance(lams[n], Tensor)
                                         or t.numel() != lams[n].numel() for n, t in snap.items()):  # fmt: skip
                raise ValueError(f"state dict stage window entries must give one estimate table per block of stage "
                                 f"{stage}'s level ({sorted(level)}), shaped as its multipliers")  # fmt: skip
        return tuple({n: t.to(view.device, problem.blocks[n].dtype).reshape(
            table_shape(problem.blocks[n], tuple(lams[n].shape))).clone() for n, t in snap.items()}  # type: ignore
            for snap in window)  # fmt: skip

    def _checked_evidence(
        self, view: View, stages: Mapping[str, Any], state_dict: Mapping[str, Any], stage: int
    ) -> tuple[Progress, dict[int, Capped], dict[int, float]]:
        """The stage's evidence, the capped and the calm-ended stages from a state dict (absent before lexalm 0.2:
        none; no confirmed rows before 0.2.1: every row is confirmed again; no window before 0.3: it starts again)."""
        ev, capped = stages.get("evidence", {}), stages.get("capped", {})
        try:
            calm = {int(k): float(v) for k, v in dict(stages.get("calm", {})).items()}
            window = [dict(snap) for snap in stages.get("window", [])]
            masks = {key: {str(n): m for n, m in dict(ev.get(key, {})).items()} for key in ("seen", "confirmed")}
            grad, grad_max = ev.get("grad"), float(ev.get("grad_max", 0.0))
            last_change = float(ev.get("last_change", math.inf))
            warned = frozenset(str(w) for w in ev.get("warned", []))
            missing = float(ev.get("missing", math.inf))
            if not missing >= 0:
                raise ValueError(f"missing must be >= 0 or inf, got {missing!r}")
            caps = {int(k): Capped(float(v[0]), float(v[1])) for k, v in dict(capped).items()}
        except (TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"state dict stage evidence is malformed ({err})") from None
        for what, levels in (("capped", caps), ("calm", calm)):
            if any(not 0 <= k < stage for k in levels):
                raise ValueError(f"state dict marks levels {sorted(levels)} {what}; stages before {stage} have ended")
        snaps = self._checked_window(view, masks, window, state_dict, stage)
        seen, confirmed = ({n: m.cpu().clone() for n, m in masks[key].items()} for key in ("seen", "confirmed"))
        grad = None if grad is None else float(grad)
        return Progress(seen, confirmed, grad, grad_max, last_change, warned, snaps, missing), caps, calm


NO_GRADIENT = (
    "StagedALM: the parameters have no gradients at this outer update and no step ran since the last one (set to "
    "None after the step?); without them a stage cannot tell a settled shift from a stalled solver, and ends only by "
    "max_stage_iterations"
)


def _per_level(caps: object, levels: int) -> object:
    """Stage caps as one per level (a single value stands for every level)."""
    return list(caps) if isinstance(caps, (list, tuple)) else [caps] * levels


def _copies(params: Sequence[Tensor]) -> tuple[Tensor, ...]:
    return tuple(p.detach().clone() for p in params)


def _added(tables: TablesView, pin: Pin, scale: float) -> list[Write]:
    """The writes that add ``scale`` times the pin's combination to the multipliers."""
    out = []
    for name, v in pin.combination.items():
        values = tables.values("multipliers", name)
        out.append(Write.rows("multipliers", name, None, values + scale * v.reshape(values.shape)))  # type: ignore
    return out
