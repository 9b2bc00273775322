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
  per block; or as a list of :math:`G` residuals (anything an ALM takes: a problem's
  ``(values, index)`` pair of rows by index too) where the problems' shapes differ.
- **Independence.** The problems share no parameters, so the sum of their Lagrangians
  has, for problem :math:`g`'s parameters, exactly problem :math:`g`'s gradient: one
  ``backward`` of :meth:`Batch.lagrangian` and one :meth:`Batch.step` do what :math:`G`
  separate loops would (bit for bit where the batched residuals are, see the tests), and
  each problem's stage, frozen shifts, penalties and status evolve on its own evidence.

The batch is a thin delegating object, not an optimizer: every verb calls the same verb of
each problem's ALM, and ``batch[g]`` is problem :math:`g`'s ALM (an LR scheduler goes on
each problem's ALM). An outer update checks every problem's residuals before it writes any
(:meth:`Batch.update_multipliers`), and a load every problem's state dict. Its cost is
:math:`G` Python-level calls per verb, so it suits tens to hundreds of problems, not
millions (for those, one ALM over all rows is the tool, with one status per level).

A batched residual's row :math:`g` is problem :math:`g`'s even where its ALM does not use
it (a :class:`~lexalm.StagedALM` before that level's stage): a NaN there reaches problem
:math:`g`'s gradient through the batched expression (0 · NaN), as it would not in a
separate run; it reaches no other problem. Which parameters a problem owns is checked when
the batch is made, not after (a parameter group added later to one problem's optimizer is
the user's to keep apart).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, get_args, overload

from torch import Tensor

from ._checks import caller_level
from .alm import HierarchicalALM
from .chunks import Note
from .report import Report
from .status import Status
from .update import OuterUpdate, PreparedLoad, PreparedUpdate

__all__ = ["Batch", "BatchReport", "BatchUpdate"]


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

    def problems(self, level: int, status: Status) -> list[int]:
        """The problems whose ``level`` reads ``status`` (``"infeasible"``, ``"not settled"``, ...).

        Raises:
            ValueError: a status that is none of :data:`lexalm.status.Status`, or a level the problems do not have.
        """
        if status not in get_args(Status):
            raise ValueError(f"status must be one of {get_args(Status)}, got {status!r}")
        if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level < self._levels:
            raise ValueError(f"level must be an int in [0, {self._levels}), got {level!r}")
        return [g for g, s in enumerate(self.statuses) if s[level] == status]

    @property
    def _levels(self) -> int:
        return len(self.reports[0].levels) if self.reports else 0

    def __str__(self) -> str:
        head = ["problem", *(f"level {k}" for k in range(self._levels)), "largest shift per level"]
        rows = [
            [str(g), *(lv.status for lv in r.levels), ", ".join(f"{lv.shift_max:.3g}" for lv in r.levels)]
            for g, r in enumerate(self.reports)
        ]
        widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
        line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()  # noqa: E731
        method = _one_name(r.method for r in self.reports)
        i = sorted({r.outer_iteration for r in self.reports})
        title = f"Batch of {len(self.reports)} {method} problems at outer iteration {', '.join(map(str, i))}"
        return "\n".join([title, line(head), line(["-" * w for w in widths]), *map(line, rows)])


class Batch:
    r"""Independent problems trained in one loop, each by its own ALM (see the module text).

    Args:
        alms: One :class:`~lexalm.HierarchicalALM` or :class:`~lexalm.StagedALM` per problem, each over its own
            base optimizer and parameters, all with the same block names and levels.

    Raises:
        ValueError: no ALM, the same ALM, base optimizer or parameter in two problems, or problems whose levels
            hold other block names (cones, shapes and penalties may differ between problems).
        TypeError: something that is not an ALM.

    Example:
        Three problems :math:`\min (x-t_g)^2` s.t. :math:`x \le 1`, whose targets :math:`t = (0, 2, 3)` make the
        constraint active on the last two only:

        >>> import torch
        >>> from lexalm import IALM, Batch, ConstraintBlock, HierarchicalALM, cones
        >>> xs = [torch.zeros(1, requires_grad=True) for _ in range(3)]
        >>> batch = Batch([HierarchicalALM(torch.optim.SGD([x], lr=0.05), [
        ...     ConstraintBlock("cap", cones.Nonpositive(), shape=(1,), penalty=10.0)], method=IALM()) for x in xs])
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
        first = [sorted(level) for level in alms[0].levels]
        for g, alm in enumerate(alms[1:], 1):
            if [sorted(level) for level in alm.levels] != first:
                raise ValueError(f"problem {g} has levels {alm.levels}, problem 0 has {alms[0].levels}: the problems "
                                 "of a Batch have blocks of the same names at the same levels")  # fmt: skip
        self._alms = alms
        self._names = {n for level in first for n in level}

    # ------------------------------------------------------------------ the problems
    def __len__(self) -> int:
        return len(self._alms)

    @overload
    def __getitem__(self, g: int) -> HierarchicalALM: ...
    @overload
    def __getitem__(self, g: slice) -> Batch: ...
    def __getitem__(self, g: int | slice) -> HierarchicalALM | Batch:
        """Problem ``g``'s ALM; a slice is the Batch of those problems (the same ALMs, not copies)."""
        return Batch(self._alms[g]) if isinstance(g, slice) else self._alms[g]

    def __iter__(self) -> Iterator[HierarchicalALM]:
        return iter(self._alms)

    def __repr__(self) -> str:
        return f"Batch({len(self)} × {_one_name(type(a).__name__ for a in self._alms)}, levels={self._alms[0].levels})"

    # ------------------------------------------------------------------ the loop's verbs
    def lagrangian(self, objectives: Tensor | Sequence[Tensor], residuals: Mapping[str, Any]) -> Tensor:
        r"""The sum of the problems' augmented Lagrangians: :math:`\sum_g L_g`.

        Args:
            objectives: Each problem's loss: a tensor of :math:`G` entries, or a sequence of :math:`G` scalars.
            residuals: Every block's residual for the whole batch: a tensor whose leading dim is :math:`G` (row
                :math:`g` is problem :math:`g`'s full residual; a tensor is always read so), or a list of :math:`G`
                residuals, one per problem (a problem's ``(values, index)`` pair, or a tensor of its own shape).

        Raises:
            ValueError: a count or leading dim that is not :math:`G`, naming the block; anything an ALM's
                :meth:`~lexalm.HierarchicalALM.lagrangian` refuses, naming the problem.
            KeyError: a block name that is unknown, or missing.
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
        returned, one per problem. An error names the problem."""
        if closure is None:
            for g, alm in enumerate(self._alms):
                _named(g, alm.step)
            return None
        return [_named(g, partial(alm.step, partial(closure, g))) for g, alm in enumerate(self._alms)]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for alm in self._alms:
            alm.zero_grad(set_to_none=set_to_none)

    def update_multipliers(self, residuals: Mapping[str, Any]) -> None:
        """Every problem's multiplier update (``residuals`` split as in :meth:`lagrangian`), as one step: a
        :meth:`outer_update` of one chunk."""
        with self.outer_update() as update:
            update.add(residuals)

    def outer_update(self) -> BatchUpdate:
        """A chunked outer update of every problem: ``with batch.outer_update() as u: u.add({...}); ...``.

        A chunk (residuals split as in :meth:`lagrangian`; some blocks only, as for
        :meth:`HierarchicalALM.outer_update <lexalm.HierarchicalALM.outer_update>`) is checked for every problem as
        it is added; on leaving the ``with`` block, every problem's update is checked (values, shapes, penalties, a
        :class:`~lexalm.ScheduleWarning` made an error too) before any is written. An error names the problem and
        leaves every problem as it was (a chunk that one problem refuses after others staged it closes the update:
        start another). Warnings come once every problem is written, each once, naming the problems that give it
        ("... (problems 0-2 of the batch)"); a :class:`~lexalm.ScheduleWarning` comes with the checks.
        """
        return BatchUpdate([alm.outer_update() for alm in self._alms], self._names)

    def report(self, residuals: Mapping[str, Any] | None = None) -> BatchReport:
        """Each problem's :meth:`~lexalm.HierarchicalALM.report` (``residuals`` split as in :meth:`lagrangian`)."""
        parts = self._split(residuals) if residuals is not None else [None] * len(self)
        return BatchReport(tuple(_named(g, partial(a.report, parts[g])) for g, a in enumerate(self._alms)))

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """``{"problems": [each ALM's state_dict()]}``."""
        return {"problems": [alm.state_dict() for alm in self._alms]}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restore every problem's state in two phases: each problem's load pre-hooks and checks first
        (:meth:`~lexalm.HierarchicalALM.prepare_load`), then every problem's writes and post-hooks (its ``apply()``).
        A state dict of another batch size, or one that a pre-hook or a problem's checks
        refuse (the error names the problem), leaves every problem as it was."""
        saved = state_dict.get("problems") if isinstance(state_dict, Mapping) else None
        if not isinstance(saved, Sequence) or isinstance(saved, (str, bytes)):
            what = "a mapping without 'problems'" if isinstance(state_dict, Mapping) else type(state_dict).__name__
            raise ValueError(f"not a Batch state dict ({{'problems': [one per problem]}}): got {what}")
        if len(saved) != len(self):
            raise ValueError(f"the state dict is of a Batch of {len(saved)} problems; this one has {len(self)}")
        pairs = enumerate(zip(self._alms, saved, strict=True))
        _apply_all([_named(g, partial(alm.prepare_load, state)) for g, (alm, state) in pairs])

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
        """Problem ``g``'s residuals of every block (:func:`_per_problem`)."""
        return _per_problem(residuals, len(self), self._names)


class BatchUpdate:
    """A chunked outer update of every problem of a :class:`Batch` (see :meth:`Batch.outer_update`).

    Two phases at :meth:`commit`: every problem's :meth:`OuterUpdate.prepare <lexalm.OuterUpdate.prepare>` (every
    check, nothing written), then every problem's :meth:`PreparedUpdate.apply <lexalm.update.PreparedUpdate.apply>`.

    Args:
        updates: Each problem's outer update, in the batch's order.
        names: The problems' block names.
    """

    def __init__(self, updates: Sequence[OuterUpdate], names: set[str]) -> None:
        self._updates, self._names = list(updates), names
        self._given: set[str] = set()
        self._open = True
        self._broken = False  # a chunk was staged for some problems only: the update can never commit

    def add(self, residuals: Mapping[str, Any]) -> None:
        """Check and stage one chunk for every problem. A chunk refused before any problem staged it (its routing,
        or problem 0's checks) changes nothing, as for one ALM; one refused by a later problem closes the update
        (the problems before it staged the chunk), and leaving the ``with`` block then raises: nothing is written."""
        if not self._open:
            raise RuntimeError("this batch outer update is closed; start another with batch.outer_update()")
        parts = _per_problem(residuals, len(self._updates), self._names, every=False)
        for g, (update, part) in enumerate(zip(self._updates, parts, strict=True)):
            try:
                _named(g, partial(update.add, part))
            except BaseException:
                if g > 0:
                    self._open, self._broken = False, True
                raise
        self._given |= set(residuals)

    def commit(self) -> None:
        """Check every problem's update, then write them all (see :meth:`Batch.outer_update`)."""
        if not self._open:
            raise RuntimeError("this batch outer update is closed")
        self._open = False
        missing = sorted(self._names - self._given)
        if missing:
            raise KeyError(f"the batch's outer update: block(s) {missing} never given; nothing was written")
        _apply_all([_named(g, update.prepare) for g, update in enumerate(self._updates)])

    def __enter__(self) -> BatchUpdate:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None and self._open:
            self.commit()
        self._open = False
        if exc_type is None and self._broken:
            raise RuntimeError("this batch outer update was closed by a chunk that a problem refused after others had "
                               "staged it; nothing was written: start another")  # fmt: skip


def _apply_all(prepared: Sequence[PreparedUpdate | PreparedLoad]) -> None:
    """Phase two of a batch's update or load: apply every problem's prepared change (an error names the problem),
    then give each distinct warning once, naming the problems that give it."""
    said: dict[Note, list[int]] = {}
    for g, change in enumerate(prepared):
        for note in _named(g, change.apply):
            said.setdefault(note, []).append(g)
    for (message, category), problems in said.items():
        which = f"problem {problems[0]}" if len(problems) == 1 else f"problems {_ranges(problems)}"
        warnings.warn(f"{message} ({which} of the batch)", category, stacklevel=caller_level())


def _one_name(names: Iterable[str]) -> str:
    """The problems' class name if they share one, else ``"ALM"``."""
    distinct = set(names)
    return distinct.pop() if len(distinct) == 1 else "ALM"


def _ranges(problems: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` as ``"0-2, 5"``."""
    runs: list[list[int]] = []
    for g in problems:
        if runs and g == runs[-1][-1] + 1:
            runs[-1].append(g)
        else:
            runs.append([g])
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 2 else ", ".join(map(str, r)) for r in runs)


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


def _per_problem(residuals: Mapping[str, Any], n: int, names: set[str], every: bool = True) -> list[dict[str, Any]]:
    """Each of ``n`` problems' residuals: row ``g`` of each batched tensor, entry ``g`` of each list (of every block
    of ``names``, or with ``every=False`` of some)."""
    if not isinstance(residuals, Mapping):
        raise TypeError(f"residuals must be a mapping of block name to residual, got {type(residuals).__name__}")
    unknown = sorted(set(residuals) - names)
    missing = sorted(names - set(residuals)) if every else []
    if unknown or missing:
        raise KeyError(f"the batch's residuals: unknown block(s) {unknown}, missing block(s) {missing}; the "
                       f"blocks are {sorted(names)}")  # fmt: skip
    parts: list[dict[str, Any]] = [{} for _ in range(n)]
    for name, r in residuals.items():
        if isinstance(r, Tensor):
            if r.ndim == 0 or r.shape[0] != n:
                raise ValueError(f"block {name!r}: a batched residual's leading dim is the problem (want {n}), "
                                 f"got shape {tuple(r.shape)}")  # fmt: skip
            rows: Sequence[Any] = r.unbind(0)
        elif isinstance(r, list) and len(r) == n:
            rows = r
        else:
            got = f"a list of {len(r)}" if isinstance(r, list) else f"a {type(r).__name__}"
            hint = " (one problem's (values, index) pair goes in a list of one per problem)" * isinstance(r, tuple)
            raise ValueError(f"block {name!r}: give a tensor of leading dim {n} or a list of {n} residuals, "
                             f"got {got}{hint}")  # fmt: skip
        for part, row in zip(parts, rows, strict=True):
            part[name] = row
    return parts
