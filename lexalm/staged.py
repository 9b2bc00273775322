"""StagedALM: a :class:`~lexalm.HierarchicalALM` whose method is :class:`~lexalm.methods.stages.Stages`, by name.

Its stages, settings and checkpoints are the method's (:mod:`lexalm.methods.stages`); this class only builds the ALM
(one constant penalty for every block) and names what a user reads of the stages.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any

from torch import Tensor
from torch.optim import Optimizer

from .alm import HierarchicalALM
from .block import ConstraintBlock
from .methods.evidence import Calm, calm_window
from .methods.stage_state import Capped
from .methods.stages import STALL_WARNING, Stages
from .schedules import Constant

__all__ = ["STALL_WARNING", "Calm", "Capped", "StagedALM", "Stages", "calm_window"]


class StagedALM(HierarchicalALM):
    r"""Level-by-level shifts, then the shifted problem: the lexicographic answer in tens of outer iterations.

    A :class:`~lexalm.HierarchicalALM` whose method is :class:`~lexalm.methods.stages.Stages` (see
    :mod:`lexalm.methods.stages`).
    The user's loop is the same (minimize :meth:`lagrangian`, then :meth:`update_multipliers` or
    :meth:`outer_update`); what the Lagrangian contains changes with :attr:`stage`.

    Args:
        optimizer: The base optimizer.
        blocks: The constraint blocks; their ``penalty`` must be ``None`` (one
            constant ``penalty`` serves every shifted constraint).
        penalty, distance_weight, objective_weight, tol, grad_tol, window, rtol, max_stage_iterations, max_penalty:
            The settings of :class:`Stages`.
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

    def __init__(self, optimizer: Optimizer, blocks: Iterable[ConstraintBlock], *, penalty: float = 1e3,
                 distance_weight: float = 1.0, objective_weight: float = 0.0, tol: float = 1e-9,
                 grad_tol: float = 1e-6, window: int = 5, rtol: float = 1e-2,
                 max_stage_iterations: int | Sequence[int] | None = None, max_penalty: float | None = None,
                 **kwargs: Any) -> None:  # fmt: skip
        blocks = _checked(blocks, kwargs)
        stages = Stages(penalty=penalty, distance_weight=distance_weight, objective_weight=objective_weight, tol=tol,
                        grad_tol=grad_tol, window=window, rtol=rtol, max_stage_iterations=max_stage_iterations,
                        max_penalty=max_penalty)  # fmt: skip
        constant = Constant(stages.stage_penalty)
        blocks = tuple(replace(b, penalty=constant) if isinstance(b, ConstraintBlock) else b for b in blocks)
        super().__init__(optimizer, blocks, method=stages, check_schedules=False, **kwargs)
        if self._sync is not None:
            raise ValueError(
                "StagedALM does not synchronize its stages and shift tables across processes yet; "
                "use HierarchicalALM under torch.distributed, or process_group=None for independent runs"
            )

    @property
    def stage(self) -> int:
        """The level whose shift is being found (stage ``k``: level ``k`` open, the levels above held to their frozen
        shifts); ``len(levels)`` in the last stage, the shifted problem (every shift frozen, the objective on). The
        report says it in words (:attr:`lexalm.Report.info`)."""
        return self._state.stage

    @property
    def stage_ends(self) -> list[int]:
        """The outer iteration at which each finished stage ended."""
        return list(self._state.ends)

    @property
    def capped(self) -> dict[int, Capped]:
        """The levels whose stage ended on ``max_stage_iterations``, and how far from settled each was."""
        return dict(self._state.capped)

    @property
    def calm(self) -> dict[int, float]:
        """The levels whose stage ended on a calm window, and the uncertainty of the frozen shift (the window's
        spread plus any trend's remainder; max abs over the entries)."""
        return dict(self._state.calm)

    def shift(self, name: str) -> Tensor:
        """A block's frozen shift :math:`\\hat s` (zeros until its level's stage ends), in the block's shape."""
        return self._tables.table("shifts", self._problem.known(name)).external().clone()


for _setting in ("stage_penalty", "max_penalty", "distance_weight", "objective_weight", "tol", "grad_tol", "window",
                 "rtol"):  # fmt: skip
    setattr(StagedALM, _setting, property(lambda self, _s=_setting: getattr(self._method, _s),
                                          doc=f"The :class:`Stages` setting ``{_setting}``."))  # fmt: skip


def _checked(blocks: Iterable[ConstraintBlock], kwargs: Mapping[str, Any]) -> tuple[ConstraintBlock, ...]:
    """The blocks, each without a penalty of its own, and no ``method`` or ``check_schedules`` among the keywords
    (StagedALM sets both)."""
    for given in ("method", "check_schedules"):
        if given in kwargs:
            raise TypeError(
                f"StagedALM takes no {given}=: it is HierarchicalALM(method=lexalm.methods.stages.Stages(...)) with "
                f"its own schedules; for another method give {given}= to HierarchicalALM(optimizer, blocks, ...)"
            )
    blocks = tuple(blocks)
    for b in blocks:
        if isinstance(b, ConstraintBlock) and b.penalty is not None:
            raise ValueError(
                f"block {b.name!r}: StagedALM uses one constant penalty (penalty=) for every shifted constraint; "
                "leave the block's penalty unset"
            )
    return blocks
