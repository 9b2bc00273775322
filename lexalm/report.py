r"""Diagnostics: per block and per level, which levels are infeasible and by how much.

A report holds each block's figures (violation and closest-feasible shift estimate,
:math:`\max_r \lVert c_r - P_{\mathcal K}(c_r - \lambda_r/\gamma)\rVert
= \max_r \lVert\lambda_r - \lambda^{+}_r\rVert/\gamma`, in 2-norm and max over rows)
and each level's status with its limit shift and violation. The statuses come from
the history of the level's figures over the run (:mod:`lexalm.status`), not from one
value: a feasible level above an infeasible one also has growing multipliers and a
violation that falls only with the penalty ratio, and reads "not settled" until its
figures' trend says where they go.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, get_args

import torch
from torch import Tensor

from .functional import row_norms
from .status import Status

__all__ = ["BlockReport", "Figures", "Freeze", "LevelReport", "MethodInfo", "Report", "RowStats", "assemble", "build"]


class Figures(NamedTuple):
    """A block's four report figures over some rows, as floats (:meth:`RowStats.floats`)."""

    violation_norm: float
    violation_max: float
    shift_norm: float
    shift_max: float


NORMS, MAXES = [0, 2], [1, 3]
"""Where :attr:`RowStats.values` holds the 2-norms and the maxima (the order of :class:`Figures`)."""


@dataclass(frozen=True)
class RowStats:
    r"""The report's figures of some rows of one block, kept as one tensor so that reading them is one host sync.

    Attributes:
        values: The :class:`Figures` ``[violation 2-norm, max violation, shift 2-norm, max shift]`` over the rows
            (zeros for none),
            where a row's violation is :math:`\operatorname{dist}(c_r, \mathcal K)` and its shift the
            closest-feasible shift estimate's norm; the 2-norms are computed scaled, so that rows of 1e20 do not
            overflow float32.
        rows: How many rows they cover.

    Example:
        >>> import torch
        >>> from lexalm.report import RowStats
        >>> a = RowStats.of(torch.tensor([[3.0, 4.0]]), torch.tensor([[0.0, 1.0]]))
        >>> a.values.tolist(), a.rows
        ([5.0, 5.0, 1.0, 1.0], 1)
        >>> [round(v, 4) for v in a.merge(RowStats.of(torch.tensor([[6.0, 8.0]]), torch.tensor([[0.0, 0.5]]))).floats()]
        [11.1803, 10.0, 1.118, 1.0]
    """

    values: Tensor
    rows: int

    @classmethod
    def of(cls, violation: Tensor, shift: Tensor) -> RowStats:
        """The figures of rows with displacements ``violation`` and shift vectors ``shift``, each ``(R, ...)``."""
        if violation.shape[0] == 0:
            return cls(torch.zeros(4, dtype=violation.dtype, device=violation.device), 0)
        return cls(torch.stack([*_figures(violation), *_figures(shift)]), violation.shape[0])

    def merge(self, other: RowStats) -> RowStats:
        """The figures of the union of two disjoint row sets."""
        a, b = self.values, other.values
        merged = torch.stack([torch.hypot(a[0], b[0]), torch.maximum(a[1], b[1]), torch.hypot(a[2], b[2]),
                              torch.maximum(a[3], b[3])])  # fmt: skip
        return RowStats(merged, self.rows + other.rows)

    def to(self, device: torch.device | str) -> RowStats:
        return RowStats(self.values.to(device), self.rows)

    def floats(self) -> Figures:
        """The four figures as floats (one host sync)."""
        return self.floats_of(self.values.tolist())

    @staticmethod
    def floats_of(values: Sequence[float]) -> Figures:
        """:class:`Figures` of a :attr:`values` already read to the host (one sync for many blocks)."""
        a, b, c, d = values
        return Figures(a, b, c, d)


def _figures(x: Tensor) -> tuple[Tensor, Tensor]:
    """The 2-norm over the rows of ``x`` (``(R, ...)``, ``R > 0``) and its largest row norm. The norm is taken of
    the row norms scaled by their largest, so that it neither overflows nor underflows; one tensor of ``R`` row
    norms is made, divided in place, and freed before the caller's next."""
    norms = row_norms(x)
    top = norms.amax()
    scale = torch.where(top > 0, top, torch.ones_like(top))
    return scale * torch.linalg.vector_norm(norms.div_(scale)), top


@dataclass(frozen=True)
class BlockReport:
    """One block's figures.

    Attributes:
        name, priority, level: The block and its level (0 = highest).
        penalty: The penalty :math:`\\gamma_i` the next inner loop uses.
        rows: How many rows the figures cover (those given at the last update).
        violation_norm: :math:`(\\sum_r \\operatorname{dist}(c_r,\\mathcal K)^2)^{1/2}`.
        violation_max: :math:`\\max_r \\operatorname{dist}(c_r,\\mathcal K)`.
        shift_norm, shift_max: The closest-feasible shift estimate, 2-norm over rows and row max.
        multiplier_norm: :math:`\\lVert\\lambda\\rVert_2` over the whole table.

    Example:
        >>> from lexalm.report import BlockReport
        >>> BlockReport("a", 0, 0, 15.0, 2, 3.0, 2.0, 3.0, 2.0, 10.0).violation_max
        2.0
    """

    name: str
    priority: int
    level: int
    penalty: float
    rows: int
    violation_norm: float
    violation_max: float
    shift_norm: float
    shift_max: float
    multiplier_norm: float

    @classmethod
    def from_stats(
        cls, name: str, priority: int, level: int, penalty: float, stats: RowStats | None, multiplier_norm: float
    ) -> BlockReport:
        """A block's report from its :class:`RowStats` (``None``: not given, figures NaN)."""
        v = (math.nan,) * 4 if stats is None else stats.floats()
        return cls(name, priority, level, penalty, 0 if stats is None else stats.rows, *v, multiplier_norm)


@dataclass(frozen=True)
class LevelReport:
    """One level's figures (2-norms and maxes over its blocks) and its status.

    Example:
        >>> from lexalm.report import BlockReport, LevelReport
        >>> b = BlockReport("a", 0, 0, 15.0, 2, 3.0, 2.0, 3.0, 2.0, 10.0)
        >>> c = BlockReport("b", 0, 0, 15.0, 1, 4.0, 4.0, 4.0, 4.0, 1.0)
        >>> level = LevelReport(0, 0, (b, c), "infeasible")
        >>> level.violation_norm, level.violation_max, level.feasible
        (5.0, 4.0, False)"""

    level: int
    priority: int
    blocks: tuple[BlockReport, ...]
    status: Status
    shift_limit: float = math.nan
    shift_limit_error: float = math.inf
    violation_limit: float = math.nan
    violation_limit_error: float = math.inf

    @property
    def violation_norm(self) -> float:
        return math.hypot(*(b.violation_norm for b in self.blocks))

    @property
    def violation_max(self) -> float:
        return max(b.violation_max for b in self.blocks)

    @property
    def shift_norm(self) -> float:
        return math.hypot(*(b.shift_norm for b in self.blocks))

    @property
    def shift_max(self) -> float:
        return max(b.shift_max for b in self.blocks)

    @property
    def multiplier_norm(self) -> float:
        return math.hypot(*(b.multiplier_norm for b in self.blocks))

    @property
    def feasible(self) -> bool:
        return self.status == "feasible"


REASONS = {
    "witness": "read feasible at an update (a witness)",
    "hold": "infeasible, its shift calm over held updates",
    "certified": "infeasible: its violation stationary given the levels above, then held until they were quiet",
    "empty": "no rows",
    "exact": "settled under exact inner solves",
    "settled": "settled to the stages' tol",
    "calm": "its shift calm over a window of updates",
    "cap": "its stage cap (max_stage_iterations) reached: not settled",
}
"""What each reason a method gives for a freeze (:class:`Freeze`) says in a report."""


@dataclass(frozen=True)
class Freeze:
    """A level's shift frozen by a method: at which outer iteration and why (a key of :data:`REASONS`)."""

    level: int
    iteration: int
    why: str


@dataclass(frozen=True)
class MethodInfo:
    """Where a method stands, beside the levels' statuses (as OSQP's ``info`` beside its ``status``).

    Attributes:
        phase: What the method is doing, in words (e.g. "level 1 open: its least violation being found").
        open_level: The level whose shift is being found (``None``: none, every level is frozen).
        regime: The method's regime (:class:`~lexalm.ShiftAware`: ``"inexact"`` or ``"exact"``; ``""``: it has one).
        freezes: Every freeze of the run so far, in order.
        name: The method's name.
    """

    phase: str
    open_level: int | None = None
    regime: str = ""
    freezes: tuple[Freeze, ...] = ()
    name: str = "method"

    def lines(self) -> list[str]:
        """The report's lines for it."""
        regime = f" ({self.regime} regime)" if self.regime else ""
        out = [f"{self.name}{regime}: {self.phase}"]
        out += [f"  level {f.level} frozen at outer iteration {f.iteration}: {REASONS.get(f.why, f.why)}"
                for f in self.freezes]  # fmt: skip
        return out

    def to_dict(self) -> dict[str, float]:
        """``method/open_level`` (while a level is open), ``method/exact_regime`` (where it has a regime) and each
        frozen level's ``method/level{k}/frozen_at`` (its last freeze)."""
        out = {} if self.open_level is None else {"method/open_level": float(self.open_level)}
        if self.regime:
            out["method/exact_regime"] = float(self.regime == "exact")
        for f in self.freezes:
            out[f"method/level{f.level}/frozen_at"] = float(f.iteration)
        return out


@dataclass(frozen=True)
class Report:
    """The diagnostics of a :class:`~lexalm.HierarchicalALM`; ``print`` it for a table.

    Attributes:
        outer_iteration: The outer counter ``i`` when the report was made.
        levels: Highest priority first.
        tol: The status rule's tolerance on the shift estimate.
        source: ``"last update"`` or ``"residuals"`` (figures from residuals passed to ``report``).
        method: The class of the ALM that made it.
        info: Where the ALM's method stands (:class:`MethodInfo`; ``None``: the method says nothing, as the paper's).

    Example:
        >>> import torch
        >>> from lexalm import ConstraintBlock, HierarchicalALM, cones
        >>> x = torch.zeros(1, requires_grad=True)
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ...     ConstraintBlock("a", cones.Nonpositive(), shape=(2,), reduction="sum")])
        >>> alm.update_multipliers({"a": torch.tensor([1.0, -1.0])})
        >>> rep = alm.report()
        >>> rep.levels[0].status, rep.block("a").violation_max  # one update: too early to tell
        ('not settled', 1.0)
        >>> rep.to_dict()["level0/a/violation_norm"]
        1.0
    """

    outer_iteration: int
    levels: tuple[LevelReport, ...]
    tol: float
    source: str
    method: str = "HierarchicalALM"
    info: MethodInfo | None = None

    def __iter__(self) -> Iterator[LevelReport]:
        return iter(self.levels)

    def block(self, name: str) -> BlockReport:
        for level in self.levels:
            for b in level.blocks:
                if b.name == name:
                    return b
        raise KeyError(f"no block {name!r} in this report")

    @property
    def infeasible_levels(self) -> list[int]:
        return [lv.level for lv in self.levels if lv.status == "infeasible"]

    def to_dict(self) -> dict[str, float]:
        """A flat dict of scalars (``"level0/pedestrian/violation_max"``, ``"level0/infeasible"``, ...)."""
        out: dict[str, float] = {"outer_iteration": float(self.outer_iteration)}
        fields = ("penalty", "violation_norm", "violation_max", "shift_norm", "shift_max", "multiplier_norm")
        for lv in self.levels:
            for b in lv.blocks:
                for f in fields:
                    out[f"level{lv.level}/{b.name}/{f}"] = float(getattr(b, f))
            out[f"level{lv.level}/violation_norm"] = lv.violation_norm
            out[f"level{lv.level}/shift_max"] = lv.shift_max
            out[f"level{lv.level}/shift_limit"] = lv.shift_limit
            out[f"level{lv.level}/violation_limit"] = lv.violation_limit
            for status in get_args(Status):  # one flag per status, "unknown" too
                out[f"level{lv.level}/{status.replace(' ', '_')}"] = float(lv.status == status)
        return {**out, **(self.info.to_dict() if self.info is not None else {})}

    def __str__(self) -> str:
        head = ("level", "block", "penalty", "rows", "viol ‖·‖₂", "viol max", "shift ‖·‖₂", "shift max", "‖λ‖₂")
        rows = []
        for lv in self.levels:
            for b in lv.blocks:
                rows.append(
                    (
                        str(lv.level),
                        b.name,
                        f"{b.penalty:.4g}",
                        str(b.rows),
                        *(
                            f"{x:.3e}"
                            for x in (b.violation_norm, b.violation_max, b.shift_norm, b.shift_max, b.multiplier_norm)
                        ),
                    )
                )
        widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head))]
        fmt = "  ".join(f"{{:<{w}}}" if k < 2 else f"{{:>{w}}}" for k, w in enumerate(widths))
        lines = [f"{self.method} report at outer iteration {self.outer_iteration} ({self.source})"]
        lines += [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
        lines += [fmt.format(*r) for r in rows]
        lines.append("")
        for lv in self.levels:
            lines.append(f"level {lv.level} (priority {lv.priority}): {self._describe(lv)}")
        return "\n".join(lines + (self.info.lines() if self.info is not None else []))

    def _describe(self, lv: LevelReport) -> str:
        """A level's status line. Its intervals are those of the largest row's figures, which the status rule fits
        (:mod:`lexalm.status`); the 2-norms of the table are not fitted."""
        shift = _limit(lv.shift_limit, lv.shift_limit_error)
        violation = _limit(lv.violation_limit, lv.violation_limit_error)
        if lv.status == "infeasible":
            return (f"infeasible: violation {lv.violation_norm:.4g} being minimized (shift ≈ {lv.shift_norm:.4g}, "
                    f"2-norms over its rows); largest row shift {_num(lv.shift_max)}, its limit {shift} (the interval "
                    "is the largest row's: the status rule fits it, not the 2-norm)")  # fmt: skip
        if lv.status == "feasible":
            return f"feasible: largest row violation {_num(lv.violation_max)}, its limit {violation} (tol {self.tol:g})"
        if lv.status == "not settled":
            return (f"not settled: largest row shift {_num(lv.shift_max)}, its limit {shift}; largest row violation "
                    f"{_num(lv.violation_max)}, its limit {violation}: neither clearly above nor below tol "
                    f"{self.tol:g} yet")  # fmt: skip
        if self.outer_iteration == 0:
            return "unknown (no multiplier update yet)"
        if all(b.rows == 0 for b in lv.blocks):
            return "unknown (no rows at the last update)"
        return "unknown (its figures are not finite)"


def _limit(value: float, error: float) -> str:
    """A fitted limit with its uncertainty, or "no estimate yet" where there is none: too few updates for the status
    rule's fit, or a level whose shift a staged method has not frozen yet (the open level, and those below it)."""
    return (
        "no estimate yet" if not (math.isfinite(value) and math.isfinite(error)) else f"{_num(value)} ± {_num(error)}"
    )


def _num(x: float) -> str:
    return f"{x:.3g}" if 1e-3 <= abs(x) < 1e4 else "0" if x == 0 else f"{x:.2e}"


def assemble(
    levels: Sequence[Sequence[BlockReport]],
    decisions: Sequence[tuple[str, Any, Any]],
    tol: float,
    outer_iteration: int,
    source: str,
    method: str = "HierarchicalALM",
    info: MethodInfo | None = None,
) -> Report:
    """A :class:`Report` from the blocks' reports per level and each level's decision.

    Args:
        levels: Per level, highest priority first, its blocks' reports.
        decisions: Per level, its status, limit shift and limit violation (:func:`lexalm.status.decide`).
        tol: The status rule's tolerance.
        outer_iteration, source, method, info: As in :class:`Report`.
    """
    out = [
        LevelReport(k, blocks[0].priority, tuple(blocks), status, shift.value, shift.error, viol.value, viol.error)
        for k, (blocks, (status, shift, viol)) in enumerate(zip(levels, decisions))
    ]
    return Report(outer_iteration, tuple(out), tol, source, method, info)


def build(
    levels: Sequence[Sequence[str]],
    priorities: Mapping[str, int],
    penalties: Mapping[str, float],
    figures: Mapping[str, RowStats],
    multiplier_norm: Callable[[str], float],
    decisions: Sequence[tuple[str, Any, Any]],
    tol: float,
    outer_iteration: int,
    source: str,
    method: str = "HierarchicalALM",
    info: MethodInfo | None = None,
) -> Report:
    """A :class:`Report` from every block's figures (a block without: NaN) and each level's decision.

    Args:
        levels: Per level, highest priority first, its block names.
        priorities, penalties: Per block, its priority and the penalty in force.
        figures: Per block, its :class:`RowStats`.
        multiplier_norm: A block's :math:`\\lVert\\lambda\\rVert_2`.
        decisions, tol, outer_iteration, source, method, info: As in :func:`assemble`.
    """
    blocks = [
        [BlockReport.from_stats(n, priorities[n], k, penalties[n], figures.get(n), multiplier_norm(n)) for n in names]
        for k, names in enumerate(levels)
    ]
    return assemble(blocks, decisions, tol, outer_iteration, source, method, info)
