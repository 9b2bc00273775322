r"""ShiftAware: the default method — each level's least violation found, then the shifted (feasible) problem solved.

The lexicographic answer is the solution of a *feasible* problem: every level shifted by
its least violation given the levels above (the shift, the minimum-norm point of a convex
set, is unique). ``ShiftAware`` finds the shifts level by level, top down, and makes each
level a feasible constraint once its shift is known, so that no multiplier grows without
bound (an infeasible level's multipliers do, under the paper's IALM, and drown the
objective). Every penalty is bounded and in units of the tolerance: with
:math:`u = (10^{-3}/\text{tol})^2`, residuals and ``feasibility_tol`` scaled together give the
same iterates.

**Two regimes**, chosen by the evidence of the inner solves. It starts in the *inexact* one
and switches, for good, to the *exact* one at the first outer update whose inner solve ended
stationary (gradient norm at most 1e-6) on float64 parameters; the stages then start again from
the top level (a shift frozen by the inexact rules is not kept), and a warning says so, with the
new penalties (a fixed-step optimizer must suit them):

- *Exact inner solves*: :class:`~lexalm.methods.stages.Stages` (the objective off during the stages,
  so every frozen shift is exact; the ALM on each feasible stage problem converges linearly),
  with penalty :math:`10^3 u`, distance weight :math:`u`, evidence tolerance
  :math:`10^{-6}\,\text{tol}`, and the shifted problem's penalty raised where it is slow
  (``raise_last``).
- *Inexact inner solves* (Adam, SGD): stages with the objective always on. In stage :math:`m`
  level :math:`m` is *open*, the levels above are frozen, the levels below are off. The open
  level is the ALM on its own set: its shift estimate :math:`c - P_{\mathcal K}(c - \lambda/\gamma)`
  is not biased by the objective, which the multipliers absorb (Chiche & Gilbert). Penalties:
  :math:`150\,u f_k` for a frozen level and the top level, :math:`15\,u f_k` for an open level
  with levels above (a row of it weighs a tenth of a row above; :math:`f_k` the row factors of
  :func:`lexalm.weights.level_factors`). The open level freezes

  * as **feasible** (shift 0, its multipliers kept) on a *witness*: at an update its largest row
    violation is at most :math:`10\,\text{tol}`, and so is what the frozen levels above miss;
  * as **infeasible** after a calm window and a hold: once the 2-norm of its shift estimate stays
    within :math:`\max(\text{tol}, 4\%)` of its mean over 4 updates, its multipliers are *held*
    (the levels above catch up the lag they gave way by), and once 3 held updates agree to the
    same tolerance with the levels above quiet, the shift :math:`\hat s` (the held updates' mean)
    is frozen: the level becomes the feasible constraint
    :math:`\operatorname{dist}(c_r, \mathcal K) \le \rho_r = 1.04\,\lVert\hat s_r\rVert`
    (:class:`~lexalm.cones.Enlarged`), its multipliers start again at 0 and the levels above get
    back the multipliers they had when its stage began (the push and the pull it caused are taken
    back together).

Once every level is frozen the shifted problem is an ALM on a feasible problem with bounded
penalties: its multipliers converge instead of diverging. The report reads a frozen level from
its frozen shift (infeasible when the shift exceeds the tolerance by more than its uncertainty,
feasible when within it below), a level not yet frozen "not settled".

What is proved: in the exact regime, what :class:`~lexalm.methods.stages.Stages` has (each stage a feasible
convex problem, the last one the lexicographic answer when the shifts are exact). What is a
heuristic: when to switch regimes, the witness, the calm window and the hold, the 4% margin
(it leaves the frozen level up to 4% more violation than its least, and the shifted problem
feasible where the estimate was a little low). Measured in the documentation (theory page).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from .. import functional as F
from .._checks import bounded_int, positive_finite
from ..chunks import ChunkResult
from ..cones import ConvexSet, Enlarged, row_norms
from ..method import Advance, Method, View
from ..multipliers import Checked
from ..problem import Problem
from ..report import Freeze, MethodInfo, RowStats
from ..residuals import Rows
from ..state import Decision
from ..tables import TablesView, Write
from ..weights import table_rows
from .evidence import Calm, Notes, gradient_norm, largest, row_max_abs
from .shift_state import ShiftState
from .stage_state import Progress, StagedState
from .stages import Stages, stage_phase

__all__ = ["ShiftAware", "ShiftState"]

OWNER = "ShiftAware (lexalm's default method)"
EXACT_ADVICE = (
    "it runs the stages of exact inner solves since an inner solve ended stationary in float64: solve every inner "
    "problem to stationarity (LBFGS to a small gradient), or give method=lexalm.IALM()"
)
NO_GRADIENT = (
    "ShiftAware (lexalm's default method): the parameters have no gradients at this outer update and no step ran "
    "since the last one (set to None after the step?); without them it cannot tell exact inner solves from inexact "
    "ones, and stays in its inexact regime"
)


class ShiftAware(Method[ShiftState]):
    r"""Each level's least violation found top down, then the shifted problem (see the module text); the default
    method of :class:`~lexalm.HierarchicalALM`.

    Args:
        frozen_penalty, open_penalty: The inexact regime's penalties of a frozen (and the top) level and of an open
            level below others, in units of :math:`u = (10^{-3}/\text{tol})^2`.
        exact_penalty: The exact regime's penalty (:class:`~lexalm.methods.stages.Stages`' ``penalty``), in units of
            :math:`u`.
        window, rtol: The calm window: the shift estimate's norm within ``rtol`` of its mean (and within tol) over
            ``window`` updates; the hold asks as much of ``hold`` held updates.
        hold: How many held updates decide an infeasible level's shift.
        margin: How much more than its frozen shift an infeasible level may violate a row by.
        witness: A level is read feasible (and frozen so) when its largest violation, and what the levels above
            miss, are at most ``witness`` times the tolerance at an update.

    The blocks' penalties must be unset: this method sets its own (``method=lexalm.IALM()`` for the paper's
    schedules).

    Example:
        Case 7 of the reference cases under LBFGS (exact inner solves): :math:`x_0+x_1\ge 2` over
        :math:`(x_0+x_1\le 0,\ x_2\le -1)`, objective :math:`\tfrac12\lVert x-(1,2,3)\rVert^2`; the answer is
        :math:`(0.5, 1.5, -1)`, the lower level's least violation 2:

        >>> import torch
        >>> from lexalm import ConstraintBlock, HierarchicalALM, cones
        >>> x = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64, requires_grad=True)
        >>> alm = HierarchicalALM(torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe",
        ...                                         tolerance_grad=1e-12, tolerance_change=1e-15), [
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
        >>> [round(v, 6) for v in x.tolist()], [lv.status for lv in alm.report().levels]
        ([0.5, 1.5, -1.0], ['feasible', 'infeasible'])
    """

    name = "ShiftAware"
    schedules = False
    tables = ("shifts", "estimates")
    observes_steps = True
    GRAD_TOL = 1e-6  # an inner solve this stationary (float64) switches to the exact regime

    def __init__(
        self,
        *,
        frozen_penalty: float = 150.0,
        open_penalty: float = 15.0,
        exact_penalty: float = 1e3,
        window: int = 4,
        rtol: float = 0.04,
        hold: int = 3,
        margin: float = 0.04,
        witness: float = 10.0,
    ) -> None:
        self.frozen_penalty = positive_finite(frozen_penalty, "frozen_penalty")
        self.open_penalty = positive_finite(open_penalty, "open_penalty")
        self.exact_penalty = positive_finite(exact_penalty, "exact_penalty")
        self.window, self.hold = bounded_int(window, "window", 3), bounded_int(hold, "hold", 2)
        self.rtol, self.witness = positive_finite(rtol, "rtol"), positive_finite(witness, "witness")
        self.margin = positive_finite(margin, "margin")
        self._exact_stages: dict[float, Stages] = {}

    def settings(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("frozen_penalty", "open_penalty", "exact_penalty", "window", "rtol",
                                              "hold", "margin", "witness")}  # fmt: skip

    def __repr__(self) -> str:
        return "ShiftAware(" + ", ".join(f"{k}={v:g}" for k, v in self.settings().items()) + ")"

    def stages(self, view: View) -> Stages:
        """The exact regime's stages, in the tolerance's units."""
        tol = view.feasibility_tol
        if tol not in self._exact_stages:
            u = unit(view)
            self._exact_stages[tol] = Stages(penalty=self.exact_penalty * u, distance_weight=u, tol=1e-6 * tol,
                                             grad_tol=self.GRAD_TOL, window=self.window, rtol=self.rtol,
                                             raise_last=True, owner=OWNER, advice=EXACT_ADVICE)  # fmt: skip
        return self._exact_stages[tol]

    # ------------------------------------------------------------------ the method
    def initial(self, problem: Problem) -> ShiftState:
        given = [b.name for b in problem.blocks.values() if b.penalty is not None]
        if given:
            raise ValueError(
                f"blocks {given} give a penalty: ShiftAware, the default method, sets its own bounded penalties; "
                "leave them unset, or give method=lexalm.IALM() for the paper's method with these schedules"
            )
        return ShiftState()

    def in_force(self, view: View, state: ShiftState, penalties: Mapping[str, float]) -> dict[str, float]:
        u = unit(view)
        if state.exact:
            return {n: state.stages.boost * self.exact_penalty * u for n in penalties}
        levels, stage = view.problem.levels, state.stages.stage
        factors = view.settled.factors if view.settled is not None and view.settled.factors else (1.0,) * len(levels)
        out = {}
        for n in penalties:
            k = view.problem.level_of[n]
            frozen = k < stage or k == 0 or stage >= len(levels)
            out[n] = (self.frozen_penalty if frozen else self.open_penalty) * u * factors[k]
        return out

    def objective_term(self, view: View, state: ShiftState, objective: Tensor) -> Tensor:
        return self.stages(view).objective_term(view, state.stages, objective) if state.exact else objective

    def term(self, view: View, state: ShiftState, name: str, rows: Rows) -> Tensor:
        level, stage = view.problem.level_of[name], state.stages.stage
        if level < stage and level in state.elastic:
            lam = view.tables.gather("multipliers", name, rows)
            cone = self._frozen_set(view, state, name, rows)
            return F.penalty_term(rows.values, lam, view.penalties.tensors[name], cone, view.problem.reduction(name))
        if level == stage and not state.exact:
            lam = view.tables.gather("multipliers", name, rows)
            cone, gamma = view.problem.blocks[name].cone, view.penalties.tensors[name]
            return F.penalty_term(rows.values, lam, gamma, cone, view.problem.reduction(name))
        return self.stages(view).term(view, state.stages, name, rows)

    def evaluate(self, view: View, state: ShiftState, name: str, rows: Rows) -> ChunkResult:
        level, stage = view.problem.level_of[name], state.stages.stage
        block, gamma = view.problem.blocks[name], view.penalties.tensors[name]
        if level < stage and level in state.elastic:
            lam = view.tables.gather("multipliers", name, rows)
            with torch.no_grad():
                c, cone = rows.values.detach(), self._frozen_set(view, state, name, rows)
                new = F.multiplier_update(c, lam, gamma, cone).to(block.dtype)
                left = F.shift_estimate(c, lam, gamma, cone)  # what the enlarged constraint still misses
                s = view.tables.gather("shifts", name, rows)
                stats = RowStats.of(block.cone.displacement(c), s + left)
                return ChunkResult(rows.index, new, stats, gap=row_max_abs(left))
        if level == stage and not state.exact:
            lam = view.tables.gather("multipliers", name, rows)
            with torch.no_grad():
                c = rows.values.detach()
                held = state.phase == "hold"
                new = lam.to(block.dtype, copy=True) if held else F.multiplier_update(c, lam, gamma, block.cone)
                estimate = F.shift_estimate(c, lam, gamma, block.cone).to(block.dtype)
                change = row_max_abs(estimate - view.tables.gather("estimates", name, rows))
                stats = RowStats.of(block.cone.displacement(c), estimate)
                return ChunkResult(rows.index, new.to(block.dtype), stats, estimate=estimate, gap=change)
        return self.stages(view).evaluate(view, state.stages, name, rows)

    def info(self, view: View, state: ShiftState) -> MethodInfo:
        """The regime, the open level and its phase (growing or held), and every freeze with when and why."""
        levels, stage = len(view.problem.levels), state.stages.stage
        freezes = tuple(Freeze(k, i, why) for k, i, why in state.freezes)
        if state.exact:
            phase = stage_phase(stage, levels)
        elif stage >= levels:
            phase = "every level frozen: the shifted problem, the objective minimized"
        else:
            doing = "held, the levels above catching up" if state.phase == "hold" else "updated"
            phase = f"level {stage} open (its least violation being found, its multipliers {doing})"
        regime = "exact" if state.exact else "inexact"
        return MethodInfo(phase, stage if stage < levels else None, regime, freezes, self.name)

    def decisions(self, view: View, state: ShiftState) -> list[Decision]:
        return self.stages(view).decisions(view, state.stages)

    def _frozen_set(self, view: View, state: ShiftState, name: str, rows: Rows) -> ConvexSet:
        """A frozen level's set: its cone where it was frozen feasible (its shift 0: the enlarged set is the cone,
        and the plain cone is cheaper to differentiate), else :meth:`_enlarged`."""
        level = view.problem.level_of[name]
        if any(k == level and why in ("witness", "empty") for k, _, why in state.freezes):
            return view.problem.blocks[name].cone
        return self._enlarged(view, name, rows)

    def _enlarged(self, view: View, name: str, rows: Rows) -> Enlarged:
        """A frozen level's set: its cone enlarged by its rows' frozen shift norms, times 1 + margin."""
        shift = view.tables.gather("shifts", name, rows)
        radius = row_norms(shift) * (1 + self.margin) if shift.ndim else shift.abs() * (1 + self.margin)
        return Enlarged(view.problem.blocks[name].cone, radius)

    # ------------------------------------------------------------------ advance
    def advance(
        self, view: View, state: ShiftState, results: Mapping[str, list[ChunkResult]], gradient: Tensor | None
    ) -> Advance[ShiftState]:
        if state.exact:
            before = state.stages.stage
            done = self.stages(view).advance(view, state.stages, results, gradient)
            freezes = tuple((k, view.outer.iteration, "exact") for k in range(before, done.state.stage))
            return Advance(replace(state, stages=done.state, freezes=state.freezes + freezes), done.writes,
                           done.notes)  # fmt: skip
        notes = Notes(state.stages.progress.warned)
        grad = gradient_norm(view, gradient, notes, NO_GRADIENT)
        progress = replace(state.stages.progress, warned=frozenset(notes.warned))
        progress, _ = progress.stationary(grad, self.GRAD_TOL)
        state = replace(state, stages=replace(state.stages, progress=progress))
        wide = all(p.dtype == torch.float64 for p in view.parameters())
        if wide and grad is not None and grad <= self.GRAD_TOL:  # exact inner solves: Stages from here on
            return self._to_exact(view, state, tuple(notes.notes))
        if state.stages.stage >= len(view.problem.levels):
            return Advance(state, (), tuple(notes.notes))
        state, writes = self._advance_open(view, state, results)
        return Advance(state, tuple(writes), tuple(notes.notes))

    def _to_exact(self, view: View, state: ShiftState, notes: tuple) -> Advance[ShiftState]:
        """Switch to the exact regime: the stages start again from the top level (no multipliers, shifts or
        estimates: a shift frozen by the inexact rules, with its margin, is not kept), and the switch is said."""
        writes: list[Write] = []
        for n in view.problem.blocks:
            writes += [Write.load("estimates", n, Checked(None, None)), Write.load("shifts", n, Checked(None, None))]
            values = view.tables.values("multipliers", n)
            if values is not None:
                writes.append(Write.rows("multipliers", n, None, torch.zeros_like(values)))
        u = unit(view)
        stages = self.stages(view)
        said = (
            f"{OWNER}: the inner solve ended stationary (gradient norm <= "
            f"{self.GRAD_TOL:g}) on float64 parameters at outer iteration {view.outer.iteration}, so from here its "
            f"stages are those of exact inner solves, started again from the top level: penalty "
            f"{self.exact_penalty * u:g}, raised up to {stages.max_penalty:g} where a stage is slow (the inexact "
            f"regime's were {self.frozen_penalty * u:g} and {self.open_penalty * u:g}); a fixed-step optimizer (SGD) "
            "needs a step below 2 / curvature at these penalties",
            RuntimeWarning,
        )
        fresh = StagedState(progress=Progress(warned=state.stages.progress.warned))
        state = replace(state, stages=fresh, exact=True, phase="grow", elastic=frozenset(), hold=(), start={})
        return Advance(state, tuple(writes), (*notes, said))

    def _advance_open(
        self, view: View, state: ShiftState, results: Mapping[str, list[ChunkResult]]
    ) -> tuple[ShiftState, list[Write]]:
        """The inexact regime's open level: its estimates kept; a witness, a calm window, a hold, a freeze."""
        problem, stage, tol = view.problem, state.stages.stage, view.feasibility_tol
        level = problem.levels[stage]
        writes = [w for n in level for c in results.get(n, []) if c.estimate is not None
                  for w in (Write.allocate("estimates", n, view.tables.shape(n)),
                            Write.rows("estimates", n, c.index, c.estimate))]  # fmt: skip
        tables = view.tables.then(writes)
        missing = largest(c.gap for n, chunks in results.items() if problem.level_of[n] < stage for c in chunks
                           if c.gap is not None)  # fmt: skip
        # a witness of feasibility needs every row of the level at this update (an update is evidence only for the
        # rows it gives: a level read from some rows by index is frozen by its calm window and hold instead), read
        # from the update's figures, which are every rank's under torch.distributed
        figures = view.outer.figures
        whole = all(n in figures and figures[n].rows == table_rows(problem.blocks[n], tables.shape(n)) for n in level)
        violation = max(figures[n].floats().violation_max for n in level) if whole else math.inf
        if all(table_rows(problem.blocks[n], tables.shape(n)) == 0 for n in level):  # type: ignore[arg-type]
            return self._freeze(view, tables, state, None, "empty", writes)
        if state.phase == "grow" and violation <= self.witness * tol and missing <= self.witness * tol:
            return self._freeze(view, tables, state, None, "witness", writes)
        estimates = {n: tables.values("estimates", n) for n in level}
        if state.phase == "grow":
            progress = state.stages.progress.snap(estimates, self.window)
            state = replace(state, stages=replace(state.stages, progress=progress))
            if _calm(progress.window, self.window, tol, self.rtol, 0.0) is not None:
                state = replace(state, phase="hold", hold=())  # (the lag above is expected: the hold takes it back)
            return state, writes
        hold = (*state.hold, {n: v.clone() for n, v in estimates.items() if v is not None})[-self.hold :]
        state = replace(state, hold=hold)
        calm = _calm(hold, self.hold, tol, self.rtol, missing)
        return self._freeze(view, tables, state, calm, "hold", writes) if calm is not None else (state, writes)

    def _freeze(
        self, view: View, tables: TablesView, state: ShiftState, calm: Calm | None, why: str, writes: list[Write]
    ) -> tuple[ShiftState, list[Write]]:
        """Freeze the open level (shift 0 on a witness, else the hold's mean), restart it and take back the push and
        pull of its stage (a calm freeze), and open the next level."""
        problem, stage, i = view.problem, state.stages.stage, view.outer.iteration
        frozen: list[Write] = []
        for name in problem.levels[stage]:
            values = tables.values("multipliers", name)
            if values is None:
                continue
            frozen.append(Write.allocate("shifts", name, tables.shape(name)))  # type: ignore[arg-type]
            shift = torch.zeros_like(values) if calm is None else calm.shifts[name].reshape(values.shape)
            frozen.append(Write.rows("shifts", name, None, shift.clone()))
            if calm is not None:
                frozen.append(Write.rows("multipliers", name, None, torch.zeros_like(values)))
            frozen.append(Write.load("estimates", name, Checked(None, None)))
        if calm is not None:  # the levels above: as when this stage began
            frozen += [Write.rows("multipliers", n, None, v.clone()) for n, v in state.start.items()]
        after = tables.then(frozen)
        start = {n: after.values("multipliers", n).clone() for n, k in problem.level_of.items()  # type: ignore
                 if k <= stage and after.values("multipliers", n) is not None}  # fmt: skip
        calm_spreads = {**state.stages.calm, **({stage: calm.spread} if calm is not None else {})}
        stages = StagedState(stage + 1, (*state.stages.ends, i), Progress(warned=state.stages.progress.warned),
                             state.stages.capped, calm_spreads)  # fmt: skip
        state = ShiftState(stages, False, "grow", state.elastic | {stage}, (), start,
                           (*state.freezes, (stage, i, why)))  # fmt: skip
        return state, [*writes, *frozen]


def unit(view: View) -> float:
    r"""The penalties' unit :math:`u = (10^{-3}/\text{tol})^2`: residuals and tolerance scaled together by
    :math:`\sigma` scale every penalty by :math:`1/\sigma^2`, which leaves the iterates unchanged."""
    return (1e-3 / view.feasibility_tol) ** 2


def _calm(snaps: tuple[Mapping[str, Tensor], ...], window: int, tol: float, rtol: float,
          missing: float) -> Calm | None:  # fmt: skip
    """Calm: over the last ``window`` snaps, the level's shift norm within ``max(tol, rtol * mean)`` of its mean,
    and the levels above missing by at most as much; the shifts to freeze are the snaps' mean per entry. A window
    whose norms are bit-identical and not 0 is a solver that stopped moving (float32 LBFGS repeats its iterate),
    not a settled estimate: no verdict comes of it."""
    if len(snaps) < window:
        return None
    use = snaps[-window:]
    norms = [math.sqrt(sum(float(v.double().square().sum()) for v in s.values())) for s in use]
    mean = sum(norms) / len(norms)
    spread = max(norms) - min(norms)
    tau = max(tol, rtol * mean)
    if spread > tau or missing > tau or (spread == 0.0 and mean > 0.0):  # bit-identical: a stalled solver, not calm
        return None
    return Calm({n: torch.stack([s[n] for s in use]).mean(0) for n in use[0]}, spread)
