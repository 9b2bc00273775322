r"""Batch: independent problems in one training loop, each with its own stages, shifts and statuses.

A batch of :math:`G` independent problems (20 arm configurations of a differential-IK
stack, one controller per scene) is not one problem with :math:`G` times the rows: a
:class:`~lexalm.StagedALM` ends a stage only when every row of the level has settled, so
one slow problem would hold every other back, and one status per level could not say
which problem is infeasible. A :class:`Batch` keeps one ALM per problem (each with its
own base optimizer over that problem's parameters) and routes the rows:

- **Grouping.** Row :math:`g` (the leading dim) of every block's residual, and entry
  :math:`g` of the objective, belong to problem :math:`g`. The residuals can be computed
  for the whole batch at once (stack the problems' parameters) and given as one tensor
  per block; or as a sequence of :math:`G` residuals (anything an ALM takes, rows by
  index too) where the problems' shapes differ.
- **Independence.** The problems share no parameters, so the sum of their Lagrangians
  has, for problem :math:`g`'s parameters, exactly problem :math:`g`'s gradient: one
  ``backward`` of :meth:`Batch.lagrangian` and one :meth:`Batch.step` do what :math:`G`
  separate loops would (bit for bit where the batched residuals are, see the tests), and
  each problem's stage, frozen shifts, penalties and status evolve on its own evidence.

The batch is a thin delegating object: every verb calls the same verb of each problem's
ALM; ``batch[g]`` is problem :math:`g`'s ALM. Its cost is :math:`G` Python-level calls per
verb, so it suits tens to hundreds of problems, not millions (for those, one ALM over all
rows is the tool, with one status per level).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

from torch import Tensor

from .alm import HierarchicalALM
from .report import Report

__all__ = ["Batch", "BatchReport"]


@dataclass(frozen=True)
class BatchReport:
    """The reports of a batch's problems, and which problem reads what on each level; ``print`` it for a table.

    Attributes:
        reports: One :class:`~lexalm.Report` per problem, in the batch's order.
    """

    reports: tuple[Report, ...]

    def __len__(self) -> int:
        return len(self.reports)

    def __getitem__(self, g: int) -> Report:
        return self.reports[g]

    @property
    def statuses(self) -> list[list[str]]:
        """Per problem, each level's status (highest priority first)."""
        return [[lv.status for lv in r.levels] for r in self.reports]

    def problems(self, level: int, status: str) -> list[int]:
        """The problems whose ``level`` reads ``status`` (``"infeasible"``, ``"not settled"``, ...)."""
        return [g for g, s in enumerate(self.statuses) if s[level] == status]

    def __str__(self) -> str:
        levels = len(self.reports[0].levels) if self.reports else 0
        head = ["problem", *(f"level {k}" for k in range(levels)), "largest shift per level"]
        rows = [
            [str(g), *(lv.status for lv in r.levels), ", ".join(f"{lv.shift_max:.3g}" for lv in r.levels)]
            for g, r in enumerate(self.reports)
        ]
        widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
        line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()  # noqa: E731
        method = self.reports[0].method if self.reports else "ALM"
        i = sorted({r.outer_iteration for r in self.reports})
        title = f"Batch of {len(self.reports)} {method} problems at outer iteration {', '.join(map(str, i))}"
        return "\n".join([title, line(head), line(["-" * w for w in widths]), *map(line, rows)])


class Batch:
    r"""Independent problems trained in one loop, each by its own ALM (see the module text).

    Args:
        alms: One :class:`~lexalm.HierarchicalALM` or :class:`~lexalm.StagedALM` per problem, each over its own
            base optimizer and parameters, all with the same block names and levels.

    Raises:
        ValueError: no ALM, the same ALM or base optimizer twice, or problems whose blocks or levels differ.
        TypeError: something that is not an ALM.

    Example:
        Three problems :math:`\min (x-t_g)^2` s.t. :math:`x \le 1`, whose targets :math:`t = (0, 2, 3)` make the
        constraint active on the last two only:

        >>> import torch
        >>> from lexalm import Batch, ConstraintBlock, HierarchicalALM, cones
        >>> xs = [torch.zeros(1, requires_grad=True) for _ in range(3)]
        >>> batch = Batch([HierarchicalALM(torch.optim.SGD([x], lr=0.05), [
        ...     ConstraintBlock("cap", cones.Nonpositive(), shape=(1,), penalty=10.0)]) for x in xs])
        >>> t = torch.tensor([[0.0], [2.0], [3.0]])
        >>> for _ in range(20):
        ...     for _ in range(100):
        ...         batch.zero_grad()
        ...         x = torch.stack(xs)  # (3, 1): the problems' parameters, stacked
        ...         batch.lagrangian((x - t).square().sum(1), {"cap": x - 1}).backward()
        ...         batch.step()
        ...     batch.update_multipliers({"cap": torch.stack(xs).detach() - 1})
        >>> [round(float(x.detach()), 3) for x in xs]
        [0.0, 1.0, 1.0]
        >>> [round(-float(a.multipliers("cap")), 2) for a in batch]  # each problem's own (the paper's sign: <= 0)
        [0.0, 2.0, 4.0]
    """

    def __init__(self, alms: Sequence[HierarchicalALM]) -> None:
        alms = tuple(alms)
        if not alms:
            raise ValueError("a Batch needs at least one ALM")
        for g, alm in enumerate(alms):
            if not isinstance(alm, HierarchicalALM):
                raise TypeError(f"problem {g}: expected a HierarchicalALM or StagedALM, got {type(alm).__name__}")
        for what, key in (("ALM", id), ("base optimizer", lambda a: id(a.optimizer))):
            keys = [key(a) for a in alms]
            twice = sorted({g for g, k in enumerate(keys) if keys.count(k) > 1})
            if twice:
                raise ValueError(f"problems {twice} share one {what}: each problem needs its own")
        owner: dict[int, int] = {}  # a parameter's problem
        for g, alm in enumerate(alms):
            for p in (p for grp in alm.optimizer.param_groups for p in grp["params"]):
                if (h := owner.setdefault(id(p), g)) != g:
                    raise ValueError(f"problems {h} and {g} share parameters: the problems of a Batch are independent")
        first = alms[0].levels
        for g, alm in enumerate(alms[1:], 1):
            if alm.levels != first:
                raise ValueError(f"problem {g} has levels {alm.levels}, problem 0 has {first}: the problems of a "
                                 "Batch have the same blocks at the same levels")  # fmt: skip
        self._alms = alms

    # ------------------------------------------------------------------ the problems
    def __len__(self) -> int:
        return len(self._alms)

    def __getitem__(self, g: int) -> HierarchicalALM:
        """Problem ``g``'s ALM."""
        return self._alms[g]

    def __iter__(self) -> Iterator[HierarchicalALM]:
        return iter(self._alms)

    def __repr__(self) -> str:
        return f"Batch({len(self)} × {type(self._alms[0]).__name__}, levels={self._alms[0].levels})"

    # ------------------------------------------------------------------ the loop's verbs
    def lagrangian(self, objectives: Tensor | Sequence[Tensor], residuals: Mapping[str, Any]) -> Tensor:
        r"""The sum of the problems' augmented Lagrangians: :math:`\sum_g L_g`.

        Args:
            objectives: Each problem's loss: a tensor of :math:`G` entries, or a sequence of :math:`G` scalars.
            residuals: Every block's residual for the whole batch: a tensor whose leading dim is :math:`G` (row
                :math:`g` is problem :math:`g`'s full residual), or a sequence of :math:`G` residuals.

        Raises:
            ValueError: a count or leading dim that is not :math:`G`, naming the block; anything an ALM's
                :meth:`~lexalm.HierarchicalALM.lagrangian` refuses, naming the problem.
        """
        objs = self._split_objectives(objectives)
        parts = self._split(residuals)
        total = None
        for g, alm in enumerate(self._alms):
            term = _named(g, partial(alm.lagrangian, objs[g], parts[g]))
            total = term if total is None else total + term
        return total  # type: ignore[return-value]

    def step(self, closure: Callable[[int], Any] | None = None) -> list[Any] | None:
        """A step of every problem's base optimizer. With ``closure`` (as for LBFGS), ``closure(g)`` re-evaluates
        problem ``g``'s Lagrangian (zero its gradients, compute, ``backward``, return it), and the steps' losses are
        returned, one per problem."""
        if closure is None:
            for alm in self._alms:
                alm.step()
            return None
        return [alm.step(lambda g=g: closure(g)) for g, alm in enumerate(self._alms)]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for alm in self._alms:
            alm.zero_grad(set_to_none=set_to_none)

    def update_multipliers(self, residuals: Mapping[str, Any]) -> None:
        """Every problem's multiplier update (``residuals`` split as in :meth:`lagrangian`), as one step.

        Every problem's residuals are validated before any is committed, and a commit that fails (a warning made
        an error, say) takes back the commits before it: an error leaves every problem as it was.
        """
        parts = self._split(residuals)
        updates = [alm.outer_update() for alm in self._alms]
        for g, (update, part) in enumerate(zip(updates, parts, strict=True)):
            _named(g, partial(update.add, part))
        _in_turn(self._alms, [u.commit for u in updates])

    def report(self, residuals: Mapping[str, Any] | None = None) -> BatchReport:
        """Each problem's :meth:`~lexalm.HierarchicalALM.report` (``residuals`` split as in :meth:`lagrangian`)."""
        parts = self._split(residuals) if residuals is not None else [None] * len(self)
        return BatchReport(tuple(_named(g, partial(a.report, parts[g])) for g, a in enumerate(self._alms)))

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """``{"problems": [each ALM's state_dict()]}``."""
        return {"problems": [alm.state_dict() for alm in self._alms]}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restore every problem's state; an error (a state dict of another batch size, or one a problem's ALM
        refuses, naming the problem) leaves every problem as it was."""
        saved = state_dict.get("problems") if isinstance(state_dict, Mapping) else None
        if not isinstance(saved, Sequence) or len(saved) != len(self):
            got = len(saved) if isinstance(saved, Sequence) else type(saved).__name__
            raise ValueError(f"not the state dict of a Batch of {len(self)} problems ({got!r} 'problems')")
        _in_turn(self._alms, [partial(a.load_state_dict, sd) for a, sd in zip(self._alms, saved, strict=True)])

    # ------------------------------------------------------------------ routing
    def _split_objectives(self, objectives: Tensor | Sequence[Tensor]) -> list[Tensor]:
        n = len(self)
        if isinstance(objectives, Tensor):
            if objectives.numel() != n:
                raise ValueError(f"objectives: need one loss per problem ({n}), got a tensor of shape "
                                 f"{tuple(objectives.shape)}")  # fmt: skip
            return list(objectives.reshape(n))
        objectives = list(objectives)
        if len(objectives) != n:
            raise ValueError(f"objectives: need one loss per problem ({n}), got {len(objectives)}")
        return objectives

    def _split(self, residuals: Mapping[str, Any]) -> list[dict[str, Any]]:
        """Problem ``g``'s residuals: row ``g`` of each batched tensor, entry ``g`` of each sequence."""
        if not isinstance(residuals, Mapping):
            raise TypeError(f"residuals must be a mapping of block name to residual, got {type(residuals).__name__}")
        n, parts = len(self), [{} for _ in self._alms]
        for name, r in residuals.items():
            if isinstance(r, Tensor):
                if r.ndim == 0 or r.shape[0] != n:
                    raise ValueError(f"block {name!r}: a batched residual's leading dim is the problem (want {n}), "
                                     f"got shape {tuple(r.shape)}")  # fmt: skip
                rows: Sequence[Any] = r.unbind(0)
            elif isinstance(r, Sequence) and not isinstance(r, (str, bytes)) and len(r) == n:
                rows = r
            else:
                got = f"{len(r)} entries" if isinstance(r, Sequence) else type(r).__name__
                raise ValueError(f"block {name!r}: give a tensor of leading dim {n} or {n} residuals, got {got}")
            for part, row in zip(parts, rows, strict=True):
                part[name] = row
        return parts


def _in_turn(alms: Sequence[HierarchicalALM], calls: Sequence[Callable[[], Any]]) -> None:
    """``calls[g]()`` for every problem in turn; where one raises, the problems before it get their state back."""
    before = [alm.state_dict() for alm in alms]
    for g, call in enumerate(calls):
        try:
            _named(g, call)
        except BaseException:
            for alm, state in zip(alms[:g], before, strict=False):
                alm.load_state_dict(state)
            raise


def _named(g: int, call: Callable[[], Any]) -> Any:
    """``call()``; an error it raises names problem ``g`` (same type, the original chained)."""
    try:
        return call()
    except (ValueError, TypeError, KeyError, RuntimeError) as err:
        if getattr(err, "_lexalm_problem", False):
            raise
        try:
            named = type(err)(f"problem {g}: {err.args[0] if err.args else err}", *err.args[1:])
        except Exception:  # an exception type that takes other arguments: raise it as it is
            raise err from None
        named._lexalm_problem = True  # type: ignore[attr-defined]
        raise named from err
