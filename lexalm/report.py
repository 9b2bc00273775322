r"""Diagnostics: per block and per level, which levels are infeasible and by how much.

The *status rule*: a level is **infeasible** when, at the last multiplier
update, the largest per-row closest-feasible shift estimate of its blocks,
:math:`\max_r \lVert c_r - P_{\mathcal K}(c_r - \lambda_r/\gamma)\rVert
= \max_r \lVert\lambda_r - \lambda^{+}_r\rVert/\gamma`, exceeds the tolerance
``tol``; otherwise it is **feasible**. Multiplier growth alone is not used:
a feasible level above an infeasible one also has growing multipliers (it
pushes back), but its shift estimate tends to 0, since its multiplier
increments scale with the lower level's penalty, not its own. Early in a run,
a feasible level whose residual has not yet fallen below ``tol`` reads
infeasible: the status is a statement about the current iterate.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from .functional import row_norms

__all__ = ["BlockReport", "LevelReport", "Report", "merge_stats", "row_stats"]

Status = Literal["feasible", "infeasible", "unknown"]


def row_stats(violation_vec: Tensor, shift_vec: Tensor) -> Tensor:
    """``[sum violation², max violation, sum shift², max shift]`` over rows (0 for no rows), one tensor.

    Example:
        >>> import torch
        >>> from lexalm.report import row_stats
        >>> row_stats(torch.tensor([[3.0, 4.0]]), torch.tensor([[0.0, 1.0]])).tolist()
        [25.0, 5.0, 1.0, 1.0]"""
    v, s = row_norms(violation_vec), row_norms(shift_vec)
    if v.numel() == 0:
        return torch.zeros(4, dtype=v.dtype, device=v.device)
    return torch.stack([v.square().sum(), v.max(), s.square().sum(), s.max()])


def merge_stats(a: Tensor, b: Tensor) -> Tensor:
    """Combine two :func:`row_stats` of disjoint row sets.

    Example:
        >>> import torch
        >>> from lexalm.report import merge_stats
        >>> merge_stats(torch.tensor([1.0, 1.0, 0.0, 0.0]), torch.tensor([4.0, 2.0, 1.0, 1.0])).tolist()
        [5.0, 2.0, 1.0, 1.0]"""
    return torch.stack([a[0] + b[0], torch.maximum(a[1], b[1]), a[2] + b[2], torch.maximum(a[3], b[3])])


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


@dataclass(frozen=True)
class Report:
    """The diagnostics of a :class:`~lexalm.HierarchicalALM`; ``print`` it for a table.

    Attributes:
        outer_iteration: The outer counter ``i`` when the report was made.
        levels: Highest priority first.
        tol: The status rule's tolerance on the shift estimate.
        source: ``"last update"`` or ``"residuals"`` (figures from residuals passed to ``report``).

    Example:
        >>> import torch
        >>> from lexalm import ConstraintBlock, HierarchicalALM, cones
        >>> x = torch.zeros(1, requires_grad=True)
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ...     ConstraintBlock("a", cones.Nonpositive(), shape=(2,), reduction="sum")])
        >>> alm.update_multipliers({"a": torch.tensor([1.0, -1.0])})
        >>> rep = alm.report()
        >>> rep.levels[0].status, rep.block("a").violation_max
        ('infeasible', 1.0)
        >>> rep.to_dict()["level0/a/violation_norm"]
        1.0
    """

    outer_iteration: int
    levels: tuple[LevelReport, ...]
    tol: float
    source: str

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
            out[f"level{lv.level}/infeasible"] = float(lv.status == "infeasible")
        return out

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
        lines = [f"HierarchicalALM report at outer iteration {self.outer_iteration} ({self.source})"]
        lines += [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
        lines += [fmt.format(*r) for r in rows]
        lines.append("")
        for lv in self.levels:
            if lv.status == "infeasible":
                text = f"infeasible: violation {lv.violation_norm:.4g} being minimized (shift ≈ {lv.shift_norm:.4g})"
            elif lv.status == "feasible":
                text = f"feasible (max shift {lv.shift_max:.2e} <= tol {self.tol:g})"
            else:
                text = "unknown (no multiplier update yet)"
            lines.append(f"level {lv.level} (priority {lv.priority}): {text}")
        return "\n".join(lines)
