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

With ``objective_weight`` :math:`\omega = 0` (the default) a stage's shift is exact; a
positive :math:`\omega` keeps the objective in play during the stages (useful when the
inner solves are a few steps of Adam on a network that should not forget its task) at the
price of an :math:`O(\omega/w)` error in the shifts.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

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
from .update import ChunkResult

__all__ = ["StagedALM"]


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
            The ALM's linear rate on a stage is about :math:`w/(w+\gamma)`.
        objective_weight: :math:`\omega`, the objective's weight during stages
            ``0..N-1`` (1 in the last stage).
        tol: A stage ends on evidence that its shift has settled: every row of its
            blocks was given during the stage, the shift estimate changed by at most
            ``tol`` (max abs over rows) since the last outer update, the shifted
            constraints above it are within ``tol``, and the inner solve
            ended at a stationary point (see ``grad_tol``). An update that gives the
            stage's blocks no rows is no evidence.
        grad_tol: The inner solve's stationarity: at the outer update the gradient
            norm of the parameters' last Lagrangian is at most ``grad_tol``, or at
            most 1e-3 of the largest seen in the stage. A stalled solver (an
            estimate that stops changing because the iterate stopped moving) does
            not pass; without gradients (zeroed after the last step) a stage ends
            only by ``max_stage_iterations``, and a warning says so.
        max_stage_iterations: End a stage after this many outer iterations
            whatever the evidence: an int, or one per level (for inexact inner
            solves, which never settle to ``tol``). A level whose stage ended so
            reads "not settled" in the report, with the estimate's last change and
            the gradient's ratio, which say how far from settled it was.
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
        max_stage_iterations: int | Sequence[int] | None = None,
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
        self.distance_weight = positive_finite(distance_weight, "distance_weight")
        self.objective_weight = finite_real(objective_weight, "objective_weight")
        if self.objective_weight < 0:
            raise ValueError(f"objective_weight must be finite and >= 0, got {objective_weight!r}")
        self.tol = positive_finite(tol, "tol")
        self.grad_tol = positive_finite(grad_tol, "grad_tol")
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
        if max_stage_iterations is None or isinstance(max_stage_iterations, int):
            caps = [max_stage_iterations] * levels
        else:
            caps = list(max_stage_iterations)
            if len(caps) != levels:
                raise ValueError(f"max_stage_iterations gives {len(caps)} values for {levels} levels")
        if any(c is not None and (isinstance(c, bool) or not isinstance(c, int) or c < 1) for c in caps):
            raise ValueError(f"max_stage_iterations must be positive ints, got {max_stage_iterations!r}")
        self._caps: list[int | None] = caps
        self._stage = 0
        self._stage_ends: list[int] = []
        self._progress = _Progress()  # the evidence gathered in the current stage
        self._capped: dict[int, tuple[float, float]] = {}  # level -> (last change, gradient ratio) at a cap's end
        self._shifts = {b.name: MultiplierTable(b, self._device, "shifts") for b in self.blocks}  # frozen shifts ŝ
        self._estimates = {b.name: MultiplierTable(b, self._device, "estimates") for b in self.blocks}  # the stage's

    # ------------------------------------------------------------------ accessors
    @property
    def stage(self) -> int:
        """The level whose shift is being found; ``len(levels)`` in the last (shifted-problem) stage."""
        return self._stage

    @property
    def stage_ends(self) -> list[int]:
        """The outer iteration at which each finished stage ended."""
        return list(self._stage_ends)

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
                new = F.multiplier_update(c - s, lam, gamma, block.cone)
                left = F.shift_estimate(c - s, lam, gamma, block.cone)  # what the shifted constraint still misses
                return ChunkResult(rows.index, new, RowStats.of(violation, s + left), gap=_max_abs(left))
            if level == self._stage:
                estimate = violation.to(block.dtype, copy=True)  # as the table keeps it (never the user's tensor)
                estimated = self.outer_iteration > self._stage_start()  # an earlier outer update of this stage left one
                change = _max_abs(estimate - self._estimates[name].gather(rows)) if estimated else math.inf
                return ChunkResult(rows.index, lam, RowStats.of(violation, violation), estimate=estimate, gap=change)
            return ChunkResult(rows.index, lam, RowStats.of(violation, violation))

    def _advance(self, results: Mapping[str, list[ChunkResult]]) -> None:
        """Keep the stage's estimates and evidence; end the stage on the evidence of ``tol`` or on its cap."""
        for name, chunks in results.items():
            for chunk in chunks:
                if chunk.estimate is not None:
                    table = self._estimates[name]
                    table.allocate(self._tables[name].shape)  # type: ignore[arg-type]
                    table.write(chunk.index, chunk.estimate)
        if self._stage == len(self._levels):
            return
        level = self._levels[self._stage]
        given = self._progress.see({n: [c.index for c in results[n] if c.multipliers.numel()] for n in level},
                                   {n: table_shape(self._blocks[n], self._tables[n].shape) for n in level})  # fmt: skip
        worst = max((c.gap for chunks in results.values() for c in chunks if c.gap is not None), default=math.inf)
        grad = self._gradient()
        evidence = self._progress.record(worst <= self.tol and given, grad, self.grad_tol)
        cap = self._caps[self._stage]
        capped = cap is not None and self.outer_iteration - self._stage_start() >= cap
        if evidence or capped:
            if not evidence:
                self._capped[self._stage] = (worst, self._progress.ratio())
            for name in level:
                estimate = self._estimates[name]
                self._shifts[name].allocate(estimate.shape)  # type: ignore[arg-type]
                self._shifts[name].write(None, estimate.external().clone())
                estimate.clear()
            self._stage += 1
            self._stage_ends.append(self.outer_iteration)
            self._progress = _Progress()

    def _gradient(self) -> float | None:
        """The norm of the parameters' gradients now (those of the last inner step's Lagrangian), or None."""
        params = [p for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
        if not params:
            if not self._progress.warned:
                warnings.warn(
                    "StagedALM: the parameters have no gradients at this outer update (zeroed after the last step?);"
                    " without them a stage cannot tell a settled shift from a stalled solver, and ends only by "
                    "max_stage_iterations",
                    RuntimeWarning,
                    stacklevel=5,
                )
                self._progress.warned = True
            return None
        return math.sqrt(float(grad_sq_norm(params)))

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
            shift = Limit(frozen, abs(now.value - frozen))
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
            "evidence": {"calm": self._progress.calm, "grad": self._progress.grad, "grad_max": self._progress.grad_max,
                         "seen": {n: m.clone() for n, m in self._progress.seen.items()}},
            "capped": {str(k): list(v) for k, v in self._capped.items()},
        }  # fmt: skip
        return state

    def _load(self, state_dict: Mapping[str, Any]) -> None:
        """The stage part is checked before anything is written, then the rest as by HierarchicalALM."""
        method = state_dict.get("method") if isinstance(state_dict, Mapping) else None
        if method is not None and method != type(self).__name__:
            raise ValueError(f"the state dict was written by a {method}; this is a {type(self).__name__}")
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
        progress, capped = self._checked_evidence(stages)
        super()._load(state_dict)
        for key, tables in (("shifts", self._shifts), ("estimates", self._estimates)):
            for n, value in checked[key].items():
                tables[n].load(value)
        self._stage, self._stage_ends = stage, list(ends)
        self._progress, self._capped = progress, capped

    def _checked_evidence(self, stages: Mapping[str, Any]) -> tuple[_Progress, dict[int, tuple[float, float]]]:
        """The stage's evidence and the capped stages from a state dict (absent before lexalm 0.2: none)."""
        ev, capped = stages.get("evidence", {}), stages.get("capped", {})
        try:
            seen = {str(n): m.cpu().bool().clone() for n, m in dict(ev.get("seen", {})).items()}
            calm, grad, grad_max = int(ev.get("calm", 0)), ev.get("grad"), float(ev.get("grad_max", 0.0))
            caps = {int(k): (float(v[0]), float(v[1])) for k, v in dict(capped).items()}
        except (TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"state dict stage evidence is malformed ({err})") from None
        if not set(seen) <= set(self._blocks) or any(not 0 <= k < len(self._levels) for k in caps):
            raise ValueError("state dict stage evidence names other blocks or levels")
        return _Progress(seen, calm, None if grad is None else float(grad), grad_max), caps


@dataclass
class _Progress:
    """What a stage has shown so far: the rows of its blocks given, how many updates in a row were calm (every gap
    within ``tol``), and the gradient norms at its updates."""

    seen: dict[str, Tensor] = field(default_factory=dict)
    calm: int = 0
    grad: float | None = None
    grad_max: float = 0.0
    warned: bool = False

    def see(self, given: Mapping[str, list[Tensor | None]], shapes: Mapping[str, tuple[int, ...]]) -> bool:
        """Mark the rows given; True when this update gave rows and every row has now been given in the stage."""
        any_rows = False
        for name, indices in given.items():
            mask = self.seen.get(name)
            if mask is None:
                mask = self.seen[name] = torch.zeros(shapes[name][0], dtype=torch.bool)
            for index in indices:
                any_rows = True
                mask[slice(None) if index is None else index.cpu()] = True
        return any_rows and all(bool(m.all()) for m in self.seen.values())

    def record(self, calm: bool, grad: float | None, grad_tol: float) -> bool:
        """Take one update's evidence; True when the stage has settled."""
        self.calm = self.calm + 1 if calm else 0
        self.grad = grad
        if grad is not None:
            self.grad_max = max(self.grad_max, grad)
        stationary = grad is not None and (grad <= grad_tol or grad <= 1e-3 * self.grad_max)
        return self.calm >= 1 and stationary

    def ratio(self) -> float:
        return math.nan if self.grad is None or self.grad_max == 0 else self.grad / self.grad_max


def _max_abs(t: Tensor) -> float:
    return float(t.abs().max()) if t.numel() else 0.0
