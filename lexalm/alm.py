r"""HierarchicalALM: the stateful shell that wraps the user's optimizer.

Algorithm 1 of the paper, for any number of priority levels: the user's inner
loop minimizes :meth:`HierarchicalALM.lagrangian` with the base optimizer
(:meth:`~HierarchicalALM.step`), then :meth:`~HierarchicalALM.update_multipliers`
applies, block by block,

.. math:: \lambda^{i+1} = -\gamma_i\,\bigl(z - P_{\mathcal K}(z)\bigr), \qquad z = C(u^{i+1}) - \lambda^i/\gamma_i,

and advances the outer counter ``i``. All the math is in :mod:`lexalm.functional`.

Who writes what: the multiplier tables (:class:`~lexalm.multipliers.MultiplierTable`)
are written only by the writes :meth:`HierarchicalALM._prepare` returns (an outer update) and
:meth:`~HierarchicalALM.load_state_dict`; the outer state
(:class:`~lexalm.state.OuterState`) is replaced whole by the same two.
:class:`~lexalm.update.OuterUpdate` only stages chunks.

A variant (:class:`~lexalm.StagedALM`) changes the algorithm through four hooks,
in this order of events: :meth:`~HierarchicalALM._term` (a block's part of the
Lagrangian), :meth:`~HierarchicalALM._evaluate` (a chunk's new multipliers and
figures, as a :class:`~lexalm.update.ChunkResult`; pure), and
:meth:`~HierarchicalALM._advance` (called once an outer update is committed and
``i`` has advanced, with what was committed; it writes the variant's own state);
:meth:`~HierarchicalALM._in_force` gives the penalties in use from the schedules'.
"""

from __future__ import annotations

import copy
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping
from functools import partial, reduce
from typing import Any, NamedTuple

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import functional as F
from ._checks import caller_level, flag, nonnegative_int, positive_finite
from .block import ConstraintBlock
from .checkpoint import FORMAT_VERSION, block_record, dump_history, load_history, mismatches, upgrade
from .distributed import sync_for
from .multipliers import MultiplierTable
from .report import BlockReport, Report, RowStats, assemble
from .residuals import Residual, Rows, check_values, parse, table_shape
from .schedules import Scaled, Schedule, ScheduleWarning, check_hierarchy, default_schedules, penalty_at
from .state import OuterState, Penalties
from .status import VERDICTS, Limit, Point, Status, decide, keep, stands
from .update import ChunkResult, Note, OuterUpdate, Staged
from .weights import inversions, level_factors, level_rates, reference_rows, table_rows, term_scale

__all__ = ["HierarchicalALM"]

_HOOKS = (
    "_optimizer_step_pre_hooks",
    "_optimizer_step_post_hooks",
    "_optimizer_state_dict_pre_hooks",
    "_optimizer_state_dict_post_hooks",
    "_optimizer_load_state_dict_pre_hooks",
    "_optimizer_load_state_dict_post_hooks",
)


class HierarchicalALM(Optimizer):
    r"""The hierarchical inexact augmented Lagrangian method around any torch optimizer.

    Blocks of equal ``priority`` form a level; level 0 (the smallest priority)
    is the most important. When the penalty ratio between each level and the
    one above tends to 0 and every level has :math:`\sum_i\gamma_i=\infty`,
    the iterates of a convex problem converge to the lexicographic
    closest-feasible problem: the top level satisfied (or its violation
    minimized, if it is infeasible itself), then the next level's violation
    minimized, and so on, then the objective. With all blocks at one level this
    is exactly the flat inexact ALM.

    It is a :class:`torch.optim.Optimizer`: ``step``, ``zero_grad``,
    ``param_groups``, ``state`` and ``add_param_group`` are the base optimizer's,
    so learning-rate schedulers and closures (LBFGS) work unchanged.

    Args:
        optimizer: The base optimizer, already built on the model's parameters.
        blocks: The constraint blocks (unique names).
        device: Where the multiplier tables live (default: the device of the
            optimizer's first parameter).
        multipliers: Optional initial multipliers per block name, in the
            paper's sign (:math:`\lambda\in-\mathcal K^\circ`); default 0.
        feasibility_tol: Tolerance of the report's status rule (see
            :mod:`lexalm.status`).
        check_values: Also check values (NaN/Inf, index range, duplicates) in
            :meth:`lagrangian`. Off by default: the checks synchronize with the
            device at every step. :meth:`update_multipliers` always checks.
        check_schedules: Warn (:class:`ScheduleWarning`) when the schedules
            contradict the theory over a long horizon.
        process_group: ``"auto"`` (default): synchronize over the default
            ``torch.distributed`` group when one is initialized with more than
            one rank; ``None``: never; or a ``ProcessGroup``. See
            :mod:`lexalm.distributed` for what is synchronized when.

    Example:
        >>> import torch
        >>> from lexalm import HierarchicalALM, ConstraintBlock, cones
        >>> x = torch.zeros(2, requires_grad=True)
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.02), [
        ...     ConstraintBlock("sum", cones.Zero(), shape=(1,), reduction="sum")])
        >>> for _ in range(3):
        ...     for _ in range(100):
        ...         alm.zero_grad()
        ...         alm.lagrangian((x - 1).square().sum(), {"sum": x.sum().reshape(1)}).backward()
        ...         alm.step()
        ...     alm.update_multipliers({"sum": x.detach().sum().reshape(1)})
        >>> print([round(v, 2) for v in x.tolist()])
        [0.0, 0.0]
    """

    def __init__(
        self,
        optimizer: Optimizer,
        blocks: Iterable[ConstraintBlock],
        *,
        device: torch.device | str | None = None,
        multipliers: Mapping[str, Tensor] | None = None,
        feasibility_tol: float = 1e-3,
        check_values: bool = False,
        check_schedules: bool = True,
        process_group: Any = "auto",
    ) -> None:
        if not isinstance(optimizer, Optimizer):
            raise TypeError(f"optimizer must be a torch.optim.Optimizer, got {type(optimizer).__name__}")
        if isinstance(optimizer, HierarchicalALM):
            raise TypeError("optimizer is already a HierarchicalALM; wrap the base optimizer once")
        blocks = tuple(blocks)
        if not blocks:
            raise ValueError("give at least one ConstraintBlock")
        for b in blocks:
            if not isinstance(b, ConstraintBlock):
                raise TypeError(f"blocks must be ConstraintBlock, got {type(b).__name__}")
        names = [b.name for b in blocks]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"block names must be unique; repeated: {sorted(dup)}")

        self.optimizer = optimizer
        self.feasibility_tol = positive_finite(feasibility_tol, "feasibility_tol")
        self.check_values = flag(check_values, "check_values")
        check_schedules = flag(check_schedules, "check_schedules")
        self._process_group = process_group
        self._sync = sync_for(process_group)
        self._blocks: dict[str, ConstraintBlock] = {b.name: b for b in blocks}
        priorities = sorted({b.priority for b in blocks})
        self._levels: list[list[str]] = [[b.name for b in blocks if b.priority == p] for p in priorities]
        self._level_of: dict[str, int] = {n: k for k, level in enumerate(self._levels) for n in level}
        defaults = default_schedules(len(priorities))
        # the schedules as given; blocks without a penalty take their level's default, scaled down by the levels'
        # row counts once every shape is known (_settle): then no row outweighs a row of the level above
        self._given: dict[str, Schedule] = {
            b.name: b.penalty if b.penalty is not None else defaults[self._level_of[b.name]] for b in blocks
        }
        self._schedules: dict[str, Schedule] = dict(self._given)
        self._check_weights = check_schedules
        if device is None:
            device = next((p.device for g in optimizer.param_groups for p in g["params"]), torch.device("cpu"))
        self._device = torch.device(device)
        self._tables = {b.name: MultiplierTable(b, self._device) for b in blocks}
        self._reference: int | None = None  # N, the most rows of any block, once every shape is known
        settled = self._settled({n: t.shape for n, t in self._tables.items()})
        self._settle(settled)
        self._penalties = Penalties(self._blocks, self._device)
        self._penalties.set(self._in_force(self._penalties_at(0)))
        self._state = OuterState()
        if multipliers:
            self._set_initial(multipliers)

        # torch.optim.Optimizer's bookkeeping, without registering the base's parameters a second time:
        # param_groups, state and defaults are the base optimizer's (properties below).
        for hooks in _HOOKS:
            setattr(self, hooks, OrderedDict())
        self._patch_step_function()

        if check_schedules:
            levels = [[(n, self._schedules[n]) for n in level] for level in self._levels]
            for msg in check_hierarchy(levels):
                warnings.warn(msg, ScheduleWarning, stacklevel=2)
        _warn(settled)

    # ------------------------------------------------------------------ delegation
    @property
    def param_groups(self) -> list[dict[str, Any]]:  # type: ignore[override]
        return self.optimizer.param_groups

    @property
    def state(self) -> Any:  # type: ignore[override]
        return self.optimizer.state

    @property
    def defaults(self) -> dict[str, Any]:  # type: ignore[override]
        return self.optimizer.defaults

    def step(self, closure: Callable[[], Any] | None = None) -> Any:  # type: ignore[override]
        """One step of the base optimizer (``closure`` as for LBFGS)."""
        return self.optimizer.step() if closure is None else self.optimizer.step(closure)

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.optimizer.zero_grad(set_to_none=set_to_none)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        self.optimizer.add_param_group(param_group)

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the hooks (as for a torch optimizer: a copy starts without them) and the process group."""
        if self._process_group is not None and not isinstance(self._process_group, str):
            raise TypeError(
                f"a {type(self).__name__} with an explicit process_group cannot be pickled or copied (a process "
                "group does not pickle); save state_dict() instead, or build it with process_group='auto'"
            )
        # not kept: hooks, the process group, and what others patch onto this instance over the class's methods
        # (an LR scheduler's step wrapper holds a reference to this object, not to the copy)
        cls = type(self)
        return {k: v for k, v in self.__dict__.items() if k not in _HOOKS and k != "_sync" and not hasattr(cls, k)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._sync = sync_for(self._process_group)
        for hooks in _HOOKS:
            setattr(self, hooks, OrderedDict())
        self._patch_step_function()

    def __copy__(self) -> HierarchicalALM:
        """A shallow copy shares the base optimizer (its parameters and their state), as ``copy.copy`` of a torch
        optimizer shares its parameter groups; lexalm's own state (tables, counter, penalties) is copied, so the
        two never disagree about it."""
        state = self.__getstate__()
        own = copy.deepcopy({k: v for k, v in state.items() if k != "optimizer"})
        other = type(self).__new__(type(self))
        other.__setstate__({**own, "optimizer": self.optimizer})
        return other

    def __repr__(self) -> str:
        blocks = ", ".join(
            f"{n}(level={self._level_of[n]}, {b.cone!r}, penalty={self._schedules[n]!r})"
            for n, b in self._blocks.items()
        )
        name, i = type(self).__name__, self.outer_iteration
        return f"{name}(outer_iteration={i}, blocks=[{blocks}], optimizer={self.optimizer!r})"

    # ------------------------------------------------------------------ accessors
    @property
    def outer_iteration(self) -> int:
        """The outer counter ``i``: how many multiplier updates were committed."""
        return self._state.iteration

    @property
    def blocks(self) -> tuple[ConstraintBlock, ...]:
        return tuple(self._blocks.values())

    @property
    def levels(self) -> list[list[str]]:
        """Block names per level, highest priority first."""
        return [list(level) for level in self._levels]

    def level_of(self, name: str) -> int:
        return self._level_of[self._known(name)]

    def penalty(self, name: str) -> float:
        r"""The penalty :math:`\gamma_i` of a block at the current outer iteration."""
        return self._penalties.values[self._known(name)]

    def multipliers(self, name: str) -> Tensor:
        """A copy of a block's multipliers, in the block's shape (paper's sign: ``λ ∈ -K°``)."""
        return self._tables[self._known(name)].external().clone()

    def to(self, device: torch.device | str) -> HierarchicalALM:
        """Move the multiplier tables (not the parameters) to ``device``; returns ``self``."""
        torch.empty(0, device=device)  # an unavailable device fails here, before anything moved
        self._device = torch.device(device)
        for table in self._tables.values():
            table.to(self._device)
        self._penalties.to(self._device)
        self._state = self._state.to(self._device)
        return self

    # ------------------------------------------------------------------ the algorithm
    def lagrangian(self, objective: Tensor, residuals: Mapping[str, Residual]) -> Tensor:
        r"""The augmented Lagrangian, differentiable in the residuals.

        .. math::
            f + \sum_b \Bigl(\tfrac{\gamma_b}{2}\lVert d_b\rVert^2 - \tfrac{1}{2\gamma_b}\lVert\lambda_b\rVert^2\Bigr),
            \qquad d_b = z_b - P_{\mathcal K_b}(z_b),\; z_b = C_b - \lambda_b/\gamma_b,

        each block's term averaged over its rows under ``"mean"`` (see
        :func:`lexalm.functional.penalty_term`).

        Args:
            objective: The loss :math:`f(u)`, a scalar tensor.
            residuals: Every block's residual: the full tensor, or ``(rows, index)``
                with ``index`` the rows' numbers (distinct, int64). Zero rows are
                allowed and contribute nothing.

        Only what needs no host synchronization is checked here (names, shapes,
        index dtype and length, device), unless ``check_values=True``.
        """
        if not isinstance(objective, Tensor) or objective.numel() != 1:
            got = f"shape {tuple(objective.shape)}" if isinstance(objective, Tensor) else type(objective).__name__
            raise ValueError(f"the objective must be a scalar tensor (reduce the loss first, e.g. .mean()), got {got}")
        parsed = self._parse(residuals)
        if self.check_values:
            for name, rows in parsed.items():
                check_values(self._blocks[name], rows)
        total = self._objective_term(objective.reshape(()))
        first = self._reference is None  # the weights settle the first time every shape is known
        settled = self._settled(self._shapes_with(parsed)) if first else None  # (not in the steps that follow)
        _warn(settled)  # before any write (the tables' shapes too): an error changes nothing
        for name, rows in parsed.items():
            self._tables[name].allocate(rows.shape)
        if first:
            self._settle(settled)
            self._penalties.set(self._in_force(self._penalties_at(self.outer_iteration)))
        for name, rows in parsed.items():
            if self._sync is not None and rows.index is None:  # a dense residual: the same on every rank
                rows = rows.with_values(self._sync.mean(rows.values))
            total = total + self._term(name, rows)
        return total

    def update_multipliers(self, residuals: Mapping[str, Residual]) -> None:
        """Algorithm 1's multiplier update for every block, then ``i += 1``.

        ``residuals`` are evaluated at the current iterate; rows not given keep
        their multipliers. Every block must be given. Everything is validated
        (values too) before anything is written: an error leaves the tables and
        the counter unchanged. For data in chunks use :meth:`outer_update`.
        """
        with self.outer_update() as update:
            update.add(residuals)

    def outer_update(self) -> OuterUpdate:
        """A chunked outer update: ``with alm.outer_update() as u: u.add({...}); u.add({...})``.

        Each chunk is validated and staged; on leaving the ``with`` block
        without an exception, all chunks are committed as one outer iteration.
        Nothing is written if a chunk fails, a block was never given, or a row
        is given twice.
        """
        parse_some = partial(self._parse, require_all=False)
        return OuterUpdate(self._blocks, parse_some, self._evaluate_update, self._prepare, self._sync is not None,
                           version=lambda: self._state)  # fmt: skip

    def report(self, residuals: Mapping[str, Residual] | None = None) -> Report:
        """Diagnostics per block and level; changes nothing.

        Args:
            residuals: ``None`` for the figures of the last multiplier update; or
                residuals of every block (held-out data, say), whose figures are
                evaluated with the current multipliers and penalties. The levels'
                statuses and limits are the run's either way: they come from the
                history of the updates (:mod:`lexalm.status`), not from one set of
                figures.
        """
        if residuals is None:
            figures, source = self._state.figures, "last update"
        else:
            figures = {}
            for name, rows in self._parse(residuals).items():
                check_values(self._blocks[name], rows)
                figures[name] = self._evaluate(name, rows).stats
            source = "residuals"
        penalty, norm = self._penalties.values, self._multiplier_norm
        levels = [
            [BlockReport.from_stats(n, self._blocks[n].priority, k, penalty[n], figures.get(n), norm(n)) for n in names]
            for k, names in enumerate(self._levels)
        ]
        return assemble(levels, self._decisions(), self.feasibility_tol, self.outer_iteration, source,
                        type(self).__name__)  # fmt: skip

    def _decisions(self) -> list[tuple[Status, Limit, Limit]]:
        """Each level's status and limits by :func:`lexalm.status.decide` (unknown: no rows at the last update); where
        the rule reads "not settled", the level's verdict, if it still stood at the last update
        (:func:`lexalm.status.stands`, applied in :meth:`_next_state`)."""
        out = []
        last = self._state.figures
        for k, level in enumerate(self._levels):
            history = self._state.history[k] if k < len(self._state.history) else ()
            if not all(n in last for n in level) or all(last[n].rows == 0 for n in level):
                history = ()
            elif not history:  # figures without a history (a format-1 checkpoint): the rule starts over from them
                figures = [last[n].floats() for n in level if last[n].rows > 0]
                history = (Point(self.outer_iteration, (), max(f[3] for f in figures), max(f[1] for f in figures)),)
            status, shift, violation = decide(history, self.feasibility_tol)
            verdict = self._state.verdicts[k] if k < len(self._state.verdicts) else ""  # standing, as of the update
            out.append((verdict if status == "not settled" and verdict else status, shift, violation))  # type: ignore[arg-type]
        return out

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:  # type: ignore[override]
        """The base optimizer's state, the multipliers, the outer counter and the last update's figures, with a
        record of the problem (:mod:`lexalm.checkpoint`) and a format version.

        Loadable with ``torch.load(..., weights_only=True)``. State-dict pre and post hooks
        (:meth:`~torch.optim.Optimizer.register_state_dict_pre_hook`) run as on a torch optimizer.
        """
        for pre_hook in self._optimizer_state_dict_pre_hooks.values():
            pre_hook(self)
        state_dict = self._dump()
        for post_hook in self._optimizer_state_dict_post_hooks.values():
            state_dict = post_hook(self, state_dict) or state_dict
        return state_dict

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:  # type: ignore[override]
        r"""Restore a :meth:`state_dict` of the same problem; everything is checked first, so an error changes nothing.

        Refused, with a message naming the difference: another class (a StagedALM's state into a HierarchicalALM),
        other block names, levels (swapped or merged), cones or sets, reductions, shapes or penalty at the saved
        outer iteration; multipliers that are not finite or not in :math:`-\mathcal K^\circ`. Format 1 still
        loads. Load pre and post hooks run as on a torch optimizer.
        """
        self._prepare_load(state_dict)()

    def _prepare_load(self, state_dict: Mapping[str, Any]) -> Callable[[], None]:
        """The load's pre-hooks and every check, nothing written; returns the writes, then the post-hooks."""
        for pre_hook in self._optimizer_load_state_dict_pre_hooks.values():
            state_dict = pre_hook(self, state_dict) or state_dict
        write = self._loader(state_dict)

        def load() -> None:
            write()
            for post_hook in self._optimizer_load_state_dict_post_hooks.values():
                post_hook(self)

        return load

    def _records(self, i: int, schedules: Mapping[str, Schedule] | None = None) -> dict[str, dict[str, Any]]:
        """What a checkpoint at outer iteration ``i`` says of each block (:func:`lexalm.checkpoint.block_record`)."""
        penalties = self._penalties_at(i, schedules)
        return {
            n: block_record(b, self._level_of[n], self._tables[n].shape, penalties[n]) for n, b in self._blocks.items()
        }

    def _dump(self) -> dict[str, Any]:
        i = self.outer_iteration
        return {
            "format_version": FORMAT_VERSION,
            "method": type(self).__name__,
            "outer_iteration": i,
            "optimizer": self.optimizer.state_dict(),
            "blocks": self._records(i),
            "multipliers": {n: t.dump() for n, t in self._tables.items()},
            "last_update": {n: {"figures": s.values.clone(), "rows": s.rows} for n, s in self._state.figures.items()},
            "history": [dump_history(h) for h in self._state.history],
            "verdicts": list(self._state.verdicts),
        }

    def _loader(self, state_dict: Mapping[str, Any]) -> Callable[[], None]:
        """Every check of a state dict (nothing written if one fails); returns the writes."""
        cls = type(self).__name__
        if not isinstance(state_dict, Mapping) or "format_version" not in state_dict:
            raise ValueError(f"not a {cls} state dict (no 'format_version')")
        version = state_dict["format_version"]
        if version not in (1, FORMAT_VERSION):
            raise ValueError(
                f"state dict format version {version!r}; this lexalm reads versions 1 and {FORMAT_VERSION}"
            )
        try:
            i = nonnegative_int(state_dict.get("outer_iteration"), "state dict outer_iteration")
        except TypeError as err:
            raise ValueError(str(err)) from None
        given = state_dict.get("multipliers")
        shapes = {  # where this ALM has not seen a residual yet, the shapes the state dict holds
            n: t.shape or (tuple(given[n].shape) if isinstance(given, Mapping) and isinstance(given.get(n), Tensor)
                           else None)
            for n, t in self._tables.items()
        }  # fmt: skip
        settled = self._settled(shapes) if self._reference is None else None  # (applied with the writes below)
        ours = self._records(i, settled.schedules if settled else None)
        state = upgrade(state_dict, ours) if version == 1 else state_dict
        missing = {"method", "optimizer", "blocks", "multipliers", "last_update"} - set(state)
        if missing:
            raise ValueError(f"state dict lacks {sorted(missing)}")
        if state["method"] != cls:
            raise ValueError(f"the state dict was written by a {state['method']}; this is a {cls}")
        problems = mismatches(state["blocks"], ours)
        if problems:
            raise ValueError(f"the state dict is of another problem than this {cls}'s: " + "; ".join(problems))
        if not isinstance(state["multipliers"], Mapping) or not isinstance(state["optimizer"], Mapping):
            raise ValueError("state dict 'multipliers' and 'optimizer' must be mappings")
        saved = dict(state["multipliers"])
        if set(saved) != set(self._blocks):
            raise ValueError(
                f"state dict has multipliers of blocks {sorted(saved)}, this {cls} has {sorted(self._blocks)}"
            )
        tables = {n: self._tables[n].check(lam, check_sign=True) for n, lam in saved.items()}
        figures = {}
        last = state["last_update"]
        for n, entry in last.items() if isinstance(last, Mapping) else [("?", None)]:
            s, r = (entry.get("figures"), entry.get("rows")) if isinstance(entry, Mapping) else (None, None)
            rows = self._tables[n].shape if n in self._tables else None
            if (
                n not in self._blocks
                or not isinstance(s, Tensor)
                or s.shape != (4,)
                or not s.is_floating_point()
                or s.device.type == "meta"
                or not bool(torch.isfinite(s).all())
                or isinstance(r, bool)
                or not isinstance(r, int)
                or r < 0
                or (rows is not None and r > table_rows(self._blocks[n], rows))
            ):
                raise ValueError(f"state dict 'last_update' entry {n!r} is malformed: {entry!r:.120}")  # fmt: skip
            figures[n] = RowStats(s.to(device=self._device), r)
        history = load_history(state.get("history"), len(self._levels), i)
        verdicts = state.get("verdicts", [])  # absent before lexalm 0.3: the rule starts without verdicts
        if (not isinstance(verdicts, (list, tuple)) or len(verdicts) not in (0, len(self._levels))
                or any(v not in ("", *VERDICTS) for v in verdicts)):  # fmt: skip
            raise ValueError(f"state dict 'verdicts' must give one of '', {VERDICTS} per level, got {verdicts!r:.120}")
        penalties = self._penalties_at(i, settled.schedules if settled else None)
        _check_optimizer_groups(self.optimizer, state["optimizer"])  # what torch's load would refuse, before it
        _warn(settled)  # before the writes: an error changes nothing

        def write() -> None:
            self.optimizer.load_state_dict(state["optimizer"])
            self._settle(settled)
            for n, checked in tables.items():
                self._tables[n].load(checked)
            self._state = OuterState(i, figures, history, tuple(verdicts))
            self._penalties.set(self._in_force(penalties))

        return write

    # ------------------------------------------------------------------ the variant's hooks
    def _objective_term(self, objective: Tensor) -> Tensor:
        """The objective's part of :meth:`lagrangian`."""
        return objective

    def _term(self, name: str, rows: Rows) -> Tensor:
        """A block's part of :meth:`lagrangian`."""
        block = self._blocks[name]
        lam = self._tables[name].gather(rows)
        value = F.penalty_term(rows.values, lam, self._penalties.tensors[name], block.cone, _own(block))
        return self._scaled(name, rows, value)

    def _evaluate(self, name: str, rows: Rows) -> ChunkResult:
        """The new multipliers of ``rows`` and their report figures; pure (writes nothing)."""
        block, gamma = self._blocks[name], self._penalties.tensors[name]
        lam = self._tables[name].gather(rows)
        with torch.no_grad():
            c = rows.values.detach()
            new = F.multiplier_update(c, lam, gamma, block.cone).to(block.dtype)
            stats = RowStats.of(block.cone.displacement(c), F.shift_estimate(c, lam, gamma, block.cone))
        return ChunkResult(rows.index, new, stats)

    def _advance(self, results: Mapping[str, list[ChunkResult]]) -> list[Note]:
        """Called once an outer update is written (``i`` already advanced), with its chunks: a variant's state.
        Returns the warnings to give once the update is written (so that a warning made an error interrupts no
        write)."""
        return []

    # ------------------------------------------------------------------ internals
    def _prepare(self, staged: Staged) -> Callable[[], list[Note]]:
        """Every check of an outer update (nothing is written if one fails); returns the writes: tables, state,
        penalties, then the variant's :meth:`_advance`; they return the warnings to give after them.

        Under ``torch.distributed`` (see :mod:`lexalm.distributed`) the ranks first check that they give the same
        blocks, dense residuals are averaged, and indexed rows reach every rank; every check comes before any write.
        """
        missing = [n for n in self._blocks if n not in staged.names()]
        if missing:
            raise KeyError(f"missing block(s) {missing}: never given in this outer update; nothing was written")
        self._check_shapes(staged)
        shapes = {n: t.shape or staged.shapes.get(n) for n, t in self._tables.items()}
        settled = self._settled(shapes) if self._reference is None else None  # (applied with the writes below)
        penalties = self._penalties_at(self.outer_iteration + 1, settled.schedules if settled else None)
        results = {n: list(chunks) for n, chunks in staged.results.items()}
        shared: dict[str, Tensor] = {}  # under a process group: indexed blocks' new tables, all ranks' rows in them
        sync = self._sync
        if sync is not None:
            sync.check_same(sorted((n, staged.shapes[n], n in staged.pending) for n in staged.names()))
            for name, rows in staged.pending.items():
                results.setdefault(name, []).append(self._evaluate(name, rows.with_values(sync.mean_(rows.values))))
        figures = {n: reduce(RowStats.merge, (c.stats for c in chunks)) for n, chunks in results.items()}
        if sync is not None:
            for name, chunks in results.items():
                if name in staged.pending:
                    continue  # a dense block's figures and multipliers are the same on every rank already
                table = self._tables[name]
                current = table.values
                if current is None:
                    current = torch.zeros(table_shape(self._blocks[name], staged.shapes[name]),
                                          dtype=self._blocks[name].dtype, device=self._device)  # fmt: skip
                shared[name] = sync.share_rows(current, [(c.index, c.multipliers) for c in chunks], name)
                figures[name] = sync.reduce_stats(figures[name])
        state = self._next_state(figures, staged.shapes)
        _warn(settled)  # before the writes: an error changes nothing

        def write() -> list[Note]:  # everything is checked (the shapes again: a lagrangian may have set one since)
            self._check_shapes(staged)
            self._settle(settled)
            for name, chunks in results.items():
                table = self._tables[name]
                table.allocate(staged.shapes[name])
                if name in shared:
                    table.write(None, shared[name])
                else:
                    for chunk in chunks:
                        table.write(chunk.index, chunk.multipliers)
            self._state = state
            self._penalties.set(self._in_force(penalties))
            return self._advance(results)

        return write

    def _shapes_with(self, parsed: Mapping[str, Rows]) -> dict[str, tuple[int, ...] | None]:
        """The blocks' residual shapes once ``parsed`` is given (those not given: as known so far)."""
        return {n: parsed[n].shape if n in parsed else t.shape for n, t in self._tables.items()}

    def _check_shapes(self, staged: Staged) -> None:
        """The update's residuals have the shapes the tables have (a first :meth:`lagrangian` may have set one since
        the update began)."""
        for name, shape in staged.shapes.items():
            known = self._tables[name].shape
            if known is not None and tuple(shape) != known:
                raise ValueError(
                    f"block {name!r}: this outer update's residual has shape {tuple(shape)}, the block's is {known} "
                    "(set by a residual given since the update began); nothing was written"
                )

    def _next_state(self, figures: Mapping[str, RowStats], shapes: Mapping[str, tuple[int, ...]]) -> OuterState:
        """The state after an update with ``figures``: the counter advanced, each level's history extended."""
        rows = {n: table_rows(b, shapes[n]) for n, b in self._blocks.items()}
        rates = level_rates(self._levels, self._blocks, self._penalties.values, rows)
        names = list(figures)
        values = torch.stack([figures[n].values.double() for n in names]).tolist()  # one host sync
        floats = dict(zip(names, values))
        history, verdicts = [], []
        for k, level in enumerate(self._levels):
            old = self._state.history[k] if k < len(self._state.history) else ()
            verdict = self._state.verdicts[k] if k < len(self._state.verdicts) else ""
            given = [floats[n] for n in level if figures[n].rows > 0]
            if given:  # a level given no rows adds nothing to its history
                point = Point(self.outer_iteration + 1, rates[k], max(f[3] for f in given), max(f[1] for f in given))
                old = keep((*old, point))
                status = decide(old, self.feasibility_tol)[0]
                if status in VERDICTS:
                    verdict = status
                elif not stands(verdict, old, self.feasibility_tol):
                    verdict = ""  # a verdict that lapsed does not come back
            history.append(old)
            verdicts.append(verdict)
        return OuterState(self.outer_iteration + 1, figures, tuple(history), tuple(verdicts))

    def _scaled(self, name: str, rows: Rows, term: Tensor) -> Tensor:
        """A block's term over ``rows`` (reduced by :func:`_own`) times its :func:`lexalm.weights.term_scale`."""
        block = self._blocks[name]
        assert self._reference is not None  # lagrangian settles every shape first
        scale = term_scale(block, rows.count, table_rows(block, rows.shape), self._reference, rows.index is not None)
        return term if scale == 1.0 else term * scale

    def _settled(self, shapes: Mapping[str, tuple[int, ...] | None]) -> _Settled | None:
        """For these shapes: the most rows of any block, the schedules with the defaults' row factors, and the
        inversions of the levels' weights (None while a shape is unknown); writes nothing."""
        reference = reference_rows(self._blocks, shapes)
        if reference is None:
            return None
        rows = {n: table_rows(b, shapes[n]) for n, b in self._blocks.items()}  # type: ignore[arg-type]
        factor = level_factors(self._levels, self._blocks, rows)
        schedules = {
            n: Scaled(s, m) if self._blocks[n].penalty is None and (m := factor[self._level_of[n]]) != 1.0 else s
            for n, s in self._given.items()
        }
        check = self._check_weights and len(self._levels) > 1
        return _Settled(reference, schedules, inversions(self._levels, self._blocks, schedules, rows) if check else [])

    def _settle(self, settled: _Settled | None) -> None:
        """Write a settling (N, the schedules) unless one is written already."""
        if settled is not None and self._reference is None:
            self._reference, self._schedules = settled.reference, settled.schedules

    def _known(self, name: str) -> str:
        if name not in self._blocks:
            raise KeyError(f"unknown block {name!r}; blocks are {list(self._blocks)}")
        return name

    def _parse(self, residuals: Mapping[str, Residual], require_all: bool = True) -> dict[str, Rows]:
        if not isinstance(residuals, Mapping):
            raise TypeError(f"residuals must be a mapping of block name to residual, got {type(residuals).__name__}")
        unknown = [n for n in residuals if n not in self._blocks]
        if unknown:
            raise KeyError(f"unknown block(s) {unknown}; blocks are {list(self._blocks)}")
        if require_all:
            missing = [n for n in self._blocks if n not in residuals]
            if missing:
                raise KeyError(
                    f"missing block(s) {missing}: give every block (an empty (rows, index) pair for none of its rows)"
                )
        return {
            n: parse(b, self._tables[n].shape, residuals[n], self._tables[n].device)
            for n, b in self._blocks.items()
            if n in residuals
        }

    def _evaluate_update(self, name: str, rows: Rows) -> ChunkResult:
        """:meth:`_evaluate` for an outer update: new multipliers that overflow the table are an error."""
        result = self._evaluate(name, rows)
        if not bool(torch.isfinite(result.multipliers).all()):
            dtype = self._blocks[name].dtype
            raise ValueError(
                f"block {name!r}: the multiplier update at outer iteration i={self.outer_iteration} overflows "
                f"{dtype} (penalty {self._penalties.values[name]:g}, largest residual "
                f"{float(rows.values.abs().max()):g}); nothing was written"
            )
        return result

    def _in_force(self, penalties: dict[str, float]) -> dict[str, float]:
        """The penalties the Lagrangian and the multiplier update use, from the schedules' (the checkpoint records
        those): the same here; a variant's hook (:class:`~lexalm.StagedALM` raises a slow stage's)."""
        return penalties

    def _penalties_at(self, i: int, schedules: Mapping[str, Schedule] | None = None) -> dict[str, float]:
        """Every block's penalty at outer iteration ``i``, checked (also against the table's dtype)."""
        out = {}
        for name, schedule in (schedules or self._schedules).items():
            value, dtype = penalty_at(schedule, i, name), self._blocks[name].dtype
            limits = torch.finfo(dtype)
            if not limits.tiny <= value <= limits.max:
                raise ValueError(
                    f"block {name!r}: penalty {value:g} at outer iteration i={i} is outside what the table's dtype "
                    f"{dtype} holds ([{limits.tiny:g}, {limits.max:g}]); nothing was written"
                )
            out[name] = value
        return out

    def _multiplier_norm(self, name: str) -> float:
        values = self._tables[name].values
        return 0.0 if values is None else float(values.norm())

    def _set_initial(self, multipliers: Mapping[str, Tensor]) -> None:
        checked = {}
        for n, lam in multipliers.items():
            table = self._tables[self._known(n)]
            if table.shape is None:
                raise ValueError(f"block {n!r}: initial multipliers need a declared shape=")
            if not isinstance(lam, Tensor) or tuple(lam.shape) != table.shape:
                raise ValueError(f"block {n!r}: initial multipliers must be a tensor of shape {table.shape}")
            checked[n] = table.check(lam, "initial multipliers", check_sign=True)
        for n, value in checked.items():
            self._tables[n].load(value)


def _check_optimizer_groups(optimizer: Optimizer, saved: Mapping[str, Any]) -> None:
    """The checks of :meth:`torch.optim.Optimizer.load_state_dict` on the parameter groups, made before any write."""
    groups = saved.get("param_groups")
    ours = [len(g["params"]) for g in optimizer.param_groups]
    theirs = [len(g.get("params", ())) for g in groups] if isinstance(groups, list) and all(
        isinstance(g, Mapping) for g in groups) else None  # fmt: skip
    if theirs != ours:
        raise ValueError(f"state dict 'optimizer' has parameter groups of {theirs} parameters, this optimizer's have "
                         f"{ours}")  # fmt: skip


def _own(block: ConstraintBlock) -> F.Reduction:
    """The reduction the functional core applies to a block's rows: ``"uniform"`` averages, then scales."""
    return "mean" if block.reduction == "uniform" else block.reduction


class _Settled(NamedTuple):
    """What the row counts fix once every shape is known (:meth:`HierarchicalALM._settled`)."""

    reference: int  # N, the most rows of any block
    schedules: dict[str, Schedule]  # the given ones, the defaults times their level's factor
    inverted: list[str]  # lexalm.weights.inversions' messages


def _warn(settled: _Settled | None) -> None:
    """Warn of a settling's inversions, at the user's line."""
    for msg in settled.inverted if settled else ():
        warnings.warn(msg, ScheduleWarning, stacklevel=caller_level())
