r"""ShiftAware: the default method — every level held, each level's least violation found and shifted away, then
the shifted (feasible) problem solved.

The lexicographic answer is the solution of a *feasible* problem: every level shifted by its least violation given
the levels above (the shift, the minimum-norm point of a convex set, is unique). ``ShiftAware`` finds the shifts and
makes each infeasible level a feasible constraint once its shift is known, so that no multiplier grows without bound
(an infeasible level's multipliers do, under the paper's IALM, and drown the objective). Every penalty is bounded and
in units of the tolerance: with :math:`u = (10^{-3}/\text{tol})^2`, residuals and ``feasibility_tol`` scaled together
give the same iterates.

**Two regimes**, chosen by the evidence of the inner solves. It starts in the *inexact* one and switches, for good,
to the *exact* one at the first outer update whose inner solve ended stationary (gradient norm at most 1e-6) on
float64 parameters; the exact regime's stages then start from the top level (what the inexact rules froze is not
kept), and a warning says so, with the new penalties (a fixed-step optimizer must suit them):

- *Inexact inner solves* (Adam, SGD, minibatches): :class:`~lexalm.methods.ladder.Ladder` — every level in force
  from the first update, each weighted for itself (a fixed ladder of penalties of each level's mean over its own
  rows, whatever its blocks' reductions), per-row evidence, infeasibility certified by a calm shift estimate *and*
  the level's violation stationary given the levels above (:mod:`lexalm.methods.certificate`), then held until the
  levels above are quiet and shifted away (:class:`~lexalm.cones.Enlarged` by its estimated shift).
- *Exact inner solves*: :class:`~lexalm.methods.stages.Stages` (the objective off during the stages, so every frozen
  shift is exact; the ALM on each feasible stage problem converges linearly), with penalty :math:`10^3 u`, distance
  weight :math:`u`, evidence tolerance :math:`10^{-6}\,\text{tol}`, and the shifted problem's penalty raised where it
  is slow (``raise_last``).

What is proved: in the exact regime, what :class:`~lexalm.methods.stages.Stages` has (each stage a feasible convex
problem, the last one the lexicographic answer when the shifts are exact). What is a heuristic: when to switch
regimes, and the inexact regime's certificate thresholds and hold (:mod:`lexalm.methods.ladder`). Measured in the
documentation (theory page) and ``benchmarks/practical.py``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from .._checks import bounded_int, positive_finite
from ..chunks import ChunkResult
from ..method import Advance, Method, View
from ..multipliers import Checked
from ..problem import Problem
from ..report import Freeze, MethodInfo
from ..residuals import Rows
from ..state import Decision
from ..tables import Write
from .evidence import Notes, gradient_norm
from .ladder import Ladder, unit
from .shift_state import ShiftState
from .stage_state import Progress, StagedState
from .stages import Stages, stage_phase

__all__ = ["ShiftAware", "ShiftState", "unit"]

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
    r"""Every level held from the start, each level's least violation found and shifted away, then the shifted
    problem (see the module text); the default method of :class:`~lexalm.HierarchicalALM`.

    Args:
        inexact: The inexact regime (:class:`~lexalm.methods.ladder.Ladder`, its defaults if not given).
        exact_penalty: The exact regime's penalty (:class:`~lexalm.methods.stages.Stages`' ``penalty``), in units of
            :math:`u`.
        window, rtol: The exact regime's calm window (:class:`~lexalm.methods.stages.Stages`').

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
    tables = ("shifts", "estimates", "seen")
    observes_steps = True
    probes = True
    GRAD_TOL = 1e-6  # an inner solve this stationary (float64) switches to the exact regime

    def __init__(self, *, inexact: Ladder | None = None, exact_penalty: float = 1e3, window: int = 4,
                 rtol: float = 0.04) -> None:  # fmt: skip
        if inexact is not None and not isinstance(inexact, Ladder):
            raise TypeError(f"inexact must be a lexalm.Ladder (the inexact regime), got {type(inexact).__name__}")
        self.inexact = Ladder() if inexact is None else inexact
        self.exact_penalty = positive_finite(exact_penalty, "exact_penalty")
        self.window, self.rtol = bounded_int(window, "window", 3), positive_finite(rtol, "rtol")
        self._exact_stages: dict[float, Stages] = {}

    def settings(self) -> dict[str, Any]:
        return {"exact_penalty": self.exact_penalty, "window": self.window, "rtol": self.rtol,
                "inexact": self.inexact.settings()}  # fmt: skip

    def __repr__(self) -> str:
        return f"ShiftAware(inexact={self.inexact!r}, exact_penalty={self.exact_penalty:g})"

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
        return ShiftState(ladder=self.inexact.initial(problem))

    def in_force(self, view: View, state: ShiftState, penalties: Mapping[str, float]) -> dict[str, float]:
        if state.exact:
            return {n: state.stages.boost * self.exact_penalty * unit(view) for n in penalties}
        return self.inexact.in_force(view, state.ladder, penalties)

    def objective_term(self, view: View, state: ShiftState, objective: Tensor) -> Tensor:
        return self.stages(view).objective_term(view, state.stages, objective) if state.exact else objective

    def term(self, view: View, state: ShiftState, name: str, rows: Rows) -> Tensor:
        if state.exact:
            return self.stages(view).term(view, state.stages, name, rows)
        return self.inexact.term(view, state.ladder, name, rows)

    def evaluate(self, view: View, state: ShiftState, name: str, rows: Rows) -> ChunkResult:
        if state.exact:
            return self.stages(view).evaluate(view, state.stages, name, rows)
        return self.inexact.evaluate(view, state.ladder, name, rows)

    def probe(self, view: View, state: ShiftState, rows: Mapping[str, Rows], before: Any, sync: Any = None) -> Any:
        return before if state.exact else self.inexact.probe(view, state.ladder, rows, before, sync)

    def conclude(self, view: View, state: ShiftState, probe: Any, sync: Any = None) -> Any:
        return probe if state.exact else self.inexact.conclude(view, state.ladder, probe, sync)

    def info(self, view: View, state: ShiftState) -> MethodInfo:
        """The regime, and in it where the method stands (the inexact regime's held and frozen levels, the exact
        regime's stage), with every freeze of the run."""
        if not state.exact:
            info = self.inexact.info(view, state.ladder)
            return replace(info, name=self.name, freezes=tuple(Freeze(k, i, why) for k, i, why in state.freezes)
                           + info.freezes)  # fmt: skip
        levels, stage = len(view.problem.levels), state.stages.stage
        freezes = tuple(Freeze(k, i, why) for k, i, why in state.freezes)
        return MethodInfo(stage_phase(stage, levels), stage if stage < levels else None, "exact", freezes, self.name)

    def decisions(self, view: View, state: ShiftState) -> list[Decision]:
        if state.exact:
            return self.stages(view).decisions(view, state.stages)
        return self.inexact.decisions(view, state.ladder)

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
        done = self.inexact.advance(view, state.ladder, results, gradient)
        return Advance(replace(state, ladder=done.state), done.writes, (*notes.notes, *done.notes))

    def _to_exact(self, view: View, state: ShiftState, notes: tuple) -> Advance[ShiftState]:
        """Switch to the exact regime: the stages start from the top level (no multipliers, shifts or estimates: a
        shift frozen by the inexact rules, with its margin, is not kept), and the switch is said."""
        writes: list[Write] = []
        for n in view.problem.blocks:
            writes += [Write.load(kind, n, Checked(None, None)) for kind in ("estimates", "shifts", "seen")]
            values = view.tables.values("multipliers", n)
            if values is not None:
                writes.append(Write.rows("multipliers", n, None, torch.zeros_like(values)))
        u = unit(view)
        stages = self.stages(view)
        said = (
            f"{OWNER}: the inner solve ended stationary (gradient norm <= "
            f"{self.GRAD_TOL:g}) on float64 parameters at outer iteration {view.outer.iteration}, so from here its "
            f"stages are those of exact inner solves, started from the top level: penalty "
            f"{self.exact_penalty * u:g}, raised up to {stages.max_penalty:g} where a stage is slow (the inexact "
            f"regime's were at most {self.inexact.penalty * u:g}); a fixed-step optimizer (SGD) needs a step below "
            "2 / curvature at these penalties",
            RuntimeWarning,
        )
        fresh = StagedState(progress=Progress(warned=state.stages.progress.warned))
        return Advance(ShiftState(fresh, True, self.inexact.initial(view.problem), ()), tuple(writes), (*notes, said))
