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
later update whose parameters moved by more than ``tol`` (stationary or not: the pin is what makes the
solve reachable), :math:`T\nu` is added with :math:`T = 1, 2, 4, \dots` while its round-off stays below
:data:`PIN_ROUNDOFF` of ``grad_tol``; where the parameters moved more after each of :data:`RISES`
growths in a row, the pin pushes instead of holding: those growths are taken back and it grows
no more (:mod:`lexalm.methods.pin`). It pins the directions in which curved levels part (see the theory page).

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
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from .. import functional as F
from .._checks import bounded_int, finite_real, flag, positive_finite, positive_int
from ..checkpoint import caps_setting
from ..chunks import ChunkResult
from ..method import Advance, Method, View
from ..multipliers import Checked
from ..problem import Problem
from ..report import Freeze, MethodInfo, RowStats
from ..residuals import Rows, table_shape
from ..status import Decision, frozen_decisions
from ..tables import TablesView, Write
from . import pin as pins
from .evidence import Calm, Notes, calm_window, gradient_norm, largest, largest_shift, row_max_abs
from .pin import PIN_ROUNDOFF, RISES
from .stage_state import Capped, Progress, StagedState

__all__ = ["MAX_BOOST", "PIN_ROUNDOFF", "PROGRESS", "RISES", "STALL_WARNING", "Stages"]

PROGRESS = 0.5  # a stationary update whose constraints above miss more than this part of the last raises the penalty
MAX_BOOST = 1e3  # the default max_penalty, as a factor on ``penalty``
STALL_WARNING = 50  # a stage without max_stage_iterations warns once after this many outer iterations


class Stages(Method[StagedState]):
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
        self.max_stage_iterations = _checked_caps(max_stage_iterations)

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
        return {"penalty": self.stage_penalty, "max_penalty": self.max_penalty, "distance_weight": self.distance_weight,
                "objective_weight": self.objective_weight, "tol": self.tol, "grad_tol": self.grad_tol,
                "window": self.window, "rtol": self.rtol, "raise_last": self.raise_last,
                "max_stage_iterations": caps_setting(self.max_stage_iterations)}  # fmt: skip

    def stages(self, view: View) -> Stages:
        """The stages that run a :class:`StagedState` (its ``validate`` asks the loading method): these."""
        return self

    def boost_limit(self, stage: int, levels: int) -> tuple[float, str]:
        """The most a stage's penalty may be raised, as a factor on ``penalty``, and why."""
        if stage >= levels and not self.raise_last:
            return 1.0, "the last stage is never raised"
        top = self.max_penalty / self.stage_penalty
        return top, f"max_penalty {self.max_penalty:g}, penalty {self.stage_penalty:g}"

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
                new, left = F.multiplier_step(shifted, lam, gamma, block.cone)  # left: what the shifted one misses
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
            grad = gradient_norm(view, gradient, notes, NO_GRADIENT)
            progress, _ = state.progress.stationary(grad, self.grad_tol)
            pin, grown = pins.grown(view, tables, state.pin, self.tol, self.grad_tol)
            boost = state.boost
            if self.raise_last and progress.grad is not None and progress.grad <= self.grad_tol:
                missing = largest(c.gap for chunks in results.values() for c in chunks if c.gap is not None)
                boost, progress = _raised(self, view.problem, progress.missing, missing, boost), replace(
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
        progress, stationary = progress.stationary(gradient_norm(view, gradient, notes, NO_GRADIENT), self.grad_tol)
        pin, writes = pins.grown(view, tables, state.pin, self.tol, self.grad_tol)
        tables = tables.then(writes)
        boost = state.boost
        if stationary and given and not empty:
            boost = _raised(self, problem, progress.missing, missing, boost)
            progress = replace(progress, missing=missing)
        evidence = empty or (given and progress.confirmed_all() and missing <= self.tol and stationary)
        progress, calm = self._windowed(progress, tables, level, boost != state.boost, not empty and given and full,
                                        not evidence and not stationary, missing)  # fmt: skip
        cap = self.caps(len(problem.levels))[stage]
        ran = view.outer.iteration - (state.ends[-1] if state.ends else 0)
        if not evidence and cap is None and ran >= STALL_WARNING:
            notes.once("stall", _stalled(self, stage, ran, progress.last_change, missing))
        progress = replace(progress, warned=frozenset(notes.warned))
        state = replace(state, progress=progress, pin=pin, boost=boost)
        if evidence or calm is not None or (cap is not None and ran >= cap):
            return self._end_stage(view, tables, state, calm, evidence, empty, missing, writes)
        return state, writes

    def _windowed(
        self, progress: Progress, tables: TablesView, level: Sequence[str], raised: bool, full: bool, test: bool,
        missing: float,
    ) -> tuple[Progress, Calm | None]:  # fmt: skip
        """The calm window after an update: emptied where the penalty was ``raised`` (estimates at another penalty
        make no window with the next ones), else the level's estimates kept where the update gave every row
        (``full``), and, where ``test`` (no other evidence), whether it is calm."""
        if raised:
            return replace(progress, window=()), None
        if not full:
            return progress, None
        progress = progress.snap({n: tables.values("estimates", n) for n in level}, self.window)
        return progress, calm_window(progress.window, self.window, self.tol, self.rtol, missing) if test else None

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
            pin, pinned = pins.made(view, tables, stage, level, self.distance_weight, self.objective_weight, pin)
            ended += pinned
        fresh = Progress(warned=progress.warned & {"gradients"})
        ends = (*state.ends, view.outer.iteration)
        return StagedState(stage + 1, ends, fresh, capped, calmed, pin), [*writes, *ended]

    def info(self, view: View, state: StagedState) -> MethodInfo:
        """The stage in words, and each ended stage's freeze (why: settled to ``tol``, a calm window, or its cap)."""
        freezes = tuple(Freeze(k, i, "cap" if k in state.capped else "calm" if k in state.calm else "settled")
                        for k, i in enumerate(state.ends))  # fmt: skip
        return MethodInfo(stage_phase(state.stage, len(view.problem.levels)),
                          state.stage if state.stage < len(view.problem.levels) else None, "", freezes,
                          self.name)  # fmt: skip

    def decisions(self, view: View, state: StagedState) -> list[Decision]:
        """The status rule of frozen shifts (:func:`lexalm.status.frozen_decisions`), each frozen level read by its
        largest frozen row shift."""
        levels = view.problem.levels
        frozen = [largest_shift(view.tables, level) for level in levels[: state.stage]]
        return frozen_decisions(view.outer, levels, state.stage, frozen, state.calm, state.capped,
                                view.feasibility_tol)  # fmt: skip


NO_GRADIENT = (
    "StagedALM: the parameters have no gradients at this outer update and no step ran since the last one (set to "
    "None after the step?); without them a stage cannot tell a settled shift from a stalled solver, and ends only by "
    "max_stage_iterations"
)


def _raised(stages: Stages, problem: Problem, before: float, missing: float, boost: float) -> float:
    r"""A stage's penalty factor after a stationary inner solve: where the shifted constraints above still miss by
    more than ``tol`` and by more than :data:`PROGRESS` of what they missed at the stage's last such update, it is
    multiplied by 10, up to ``max_penalty`` (and what every block's dtype holds): the ALM's rate on a stage is about
    :math:`w/(w+\gamma\sigma^2)`, :math:`\sigma` the smallest singular value of the active constraints above, so a
    slow stage needs a larger :math:`\gamma`."""
    raised = min(10 * boost, stages.max_penalty / stages.stage_penalty)
    if missing <= stages.tol or missing <= PROGRESS * before or raised <= boost:
        return boost
    if any(stages.stage_penalty * raised > torch.finfo(b.dtype).max for b in problem.blocks.values()):
        return boost
    return raised


def _stalled(stages: Stages, stage: int, ran: int, change: float, missing: float) -> str:
    return (
        f"{stages.owner}: stage {stage} has not settled after {ran} outer iterations (the estimate's change "
        f"{change:.3g}, the constraints above missing {missing:.3g}, tol {stages.tol:g}); inexact inner solves "
        f"never settle to tol: {stages.advice}"
    )


def _checked_caps(caps: object) -> int | Sequence[int | None] | None:
    """``max_stage_iterations`` checked: a positive int, ``None``, or one of those per level."""
    bad = f"max_stage_iterations must be a positive int, None or one of those per level, got {caps!r}"
    if not (caps is None or isinstance(caps, int)) and (not isinstance(caps, Sequence) or isinstance(caps, str)):
        raise TypeError(bad)
    for cap in caps if isinstance(caps, Sequence) else [caps]:
        if cap is not None:
            try:
                positive_int(cap, "max_stage_iterations")
            except (TypeError, ValueError):
                raise ValueError(bad) from None
    return caps  # type: ignore[return-value]


def stage_phase(stage: int, levels: int) -> str:
    """A stage in words: which level's least violation is being found, or the shifted problem."""
    if stage >= levels:
        return f"stage {stage}: the shifted problem (every level's shift frozen), the objective minimized"
    above = f", levels 0-{stage - 1} held to their frozen shifts" if stage > 1 else (
        ", level 0 held to its frozen shift" if stage == 1 else "")  # fmt: skip
    return f"stage {stage}: level {stage}'s least violation being found{above}"
