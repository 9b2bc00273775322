r"""HierarchicalALM: the stateful shell that wraps the user's optimizer.

Algorithm 1 of the paper, for any number of priority levels: the user's inner
loop minimizes :meth:`HierarchicalALM.lagrangian` with the base optimizer
(:meth:`~HierarchicalALM.step`), then :meth:`~HierarchicalALM.update_multipliers`
applies, block by block,

.. math:: \lambda^{i+1} = -\gamma_i\,\bigl(z - P_{\mathcal K}(z)\bigr), \qquad z = C(u^{i+1}) - \lambda^i/\gamma_i,

and advances the outer counter ``i``. All the math is in :mod:`lexalm.functional`.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import functional as F
from .block import ConstraintBlock
from .cones import Cone
from .distributed import resolve
from .multipliers import MultiplierTable, Residual, Rows
from .report import BlockReport, LevelReport, Report, merge_stats, row_stats
from .schedules import Schedule, check_hierarchy, default_schedules, evaluate

__all__ = ["HierarchicalALM", "OuterUpdate", "ScheduleWarning"]

FORMAT_VERSION = 1


class ScheduleWarning(UserWarning):
    r"""The penalty schedules contradict the conditions of the theory.

    Raised as a warning (once per construction) by :class:`HierarchicalALM` when
    :func:`lexalm.schedules.check_hierarchy` finds that :math:`\sum_i\gamma_i` looks
    bounded on a block or that a ratio between successive levels is not falling.

    Example:
        >>> import warnings, torch
        >>> from lexalm import ConstraintBlock, HierarchicalALM, ScheduleWarning, cones
        >>> x = torch.zeros(1, requires_grad=True)
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     _ = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ...         ConstraintBlock("a", cones.Zero(), priority=0, penalty=15.0),
        ...         ConstraintBlock("b", cones.Zero(), priority=1, penalty=15.0)])
        >>> [w.category is ScheduleWarning for w in caught]
        [True]"""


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
            :mod:`lexalm.report`).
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
        if not (feasibility_tol > 0):
            raise ValueError(f"feasibility_tol must be positive, got {feasibility_tol!r}")

        self._sync = resolve(process_group)
        self.optimizer = optimizer
        self.feasibility_tol = float(feasibility_tol)
        self.check_values = bool(check_values)
        self._blocks: dict[str, ConstraintBlock] = {b.name: b for b in blocks}
        priorities = sorted({b.priority for b in blocks})
        self._level: dict[str, int] = {b.name: priorities.index(b.priority) for b in blocks}
        defaults = default_schedules(len(priorities))
        self._schedule: dict[str, Schedule] = {
            b.name: b.penalty if b.penalty is not None else defaults[self._level[b.name]] for b in blocks
        }
        if device is None:
            device = next((p.device for g in optimizer.param_groups for p in g["params"]), torch.device("cpu"))
        self._device = torch.device(device)
        self._tables = {b.name: MultiplierTable(b, self._device) for b in blocks}
        self._i = 0
        gammas = self._penalties_at(0)
        self._gamma_value = gammas
        self._gamma = {n: torch.tensor(g, dtype=self._blocks[n].dtype, device=self._device) for n, g in gammas.items()}
        self._last: dict[str, tuple[Tensor, int]] = {}
        if multipliers:
            self._set_initial(multipliers)

        # torch.optim.Optimizer bookkeeping, without re-registering the base's parameters:
        # param_groups, state and defaults are the base optimizer's (properties below).
        for hooks in (
            "_optimizer_step_pre_hooks",
            "_optimizer_step_post_hooks",
            "_optimizer_state_dict_pre_hooks",
            "_optimizer_state_dict_post_hooks",
            "_optimizer_load_state_dict_pre_hooks",
            "_optimizer_load_state_dict_post_hooks",
        ):
            setattr(self, hooks, OrderedDict())
        self._patch_step_function()

        if check_schedules:
            levels = [[(n, self._schedule[n]) for n in names if self._level[n] == p] for p in range(len(priorities))]
            for msg in check_hierarchy(levels):
                warnings.warn(msg, ScheduleWarning, stacklevel=2)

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

    def __repr__(self) -> str:
        blocks = ", ".join(
            f"{n}(level={self._level[n]}, {self._blocks[n].cone!r}, penalty={self._schedule[n]!r})"
            for n in self._blocks
        )
        return f"{type(self).__name__}(outer_iteration={self._i}, blocks=[{blocks}], optimizer={self.optimizer!r})"

    # ------------------------------------------------------------------ accessors
    @property
    def outer_iteration(self) -> int:
        """The outer counter ``i``: how many multiplier updates were committed."""
        return self._i

    @property
    def blocks(self) -> tuple[ConstraintBlock, ...]:
        return tuple(self._blocks.values())

    @property
    def levels(self) -> list[list[str]]:
        """Block names per level, highest priority first."""
        n = max(self._level.values()) + 1
        return [[b for b, p in self._level.items() if p == k] for k in range(n)]

    def level_of(self, name: str) -> int:
        return self._level[self._known(name)]

    def penalty(self, name: str) -> float:
        r"""The penalty :math:`\gamma_i` of a block at the current outer iteration."""
        return self._gamma_value[self._known(name)]

    def multipliers(self, name: str) -> Tensor:
        """A copy of a block's multipliers, in the block's shape (paper's sign: ``λ ∈ -K°``)."""
        return self._tables[self._known(name)].external().clone()

    def to(self, device: torch.device | str) -> HierarchicalALM:
        """Move the multiplier tables (not the parameters) to ``device``; returns ``self``."""
        device = torch.device(device)
        for t in self._tables.values():
            t.device = device
            if t.values is not None:
                t.values = t.values.to(device)
        self._gamma = {n: g.to(device) for n, g in self._gamma.items()}
        self._last = {n: (s.to(device), r) for n, (s, r) in self._last.items()}
        self._device = device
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
        parsed = self._parse(residuals)
        if self.check_values:
            for name, rows in parsed.items():
                self._tables[name].check_values(rows)
        total = self._objective_term(objective)
        for name, rows in parsed.items():
            self._tables[name].allocate(rows.shape)
            if self._sync is not None and rows.index is None:  # a dense residual: the same on every rank
                rows = Rows(self._sync.mean(rows.c), None, rows.shape)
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
        return OuterUpdate(self)

    def report(self, residuals: Mapping[str, Residual] | None = None) -> Report:
        """Diagnostics per block and level; changes nothing.

        Args:
            residuals: ``None`` for the state at the last multiplier update; or
                residuals of every block (held-out data, say), evaluated with the
                current multipliers and penalties.
        """
        if residuals is None:
            stats = self._last
            source = "last update"
        else:
            stats = {}
            for name, rows in self._parse(residuals).items():
                self._tables[name].check_values(rows)
                stats[name] = (self._evaluate(name, rows)[1], rows.c.shape[0])
            source = "residuals"
        levels = []
        for k, names in enumerate(self.levels):
            reports = []
            for n in names:
                table = self._tables[n]
                lam_norm = 0.0 if table.values is None else float(table.values.norm())
                s, r = stats.get(n, (None, 0))
                v = [float("nan")] * 4 if s is None else s.tolist()
                reports.append(
                    BlockReport(
                        name=n,
                        priority=self._blocks[n].priority,
                        level=k,
                        penalty=self._gamma_value[n],
                        rows=r,
                        violation_norm=v[0] ** 0.5,
                        violation_max=v[1],
                        shift_norm=v[2] ** 0.5,
                        shift_max=v[3],
                        multiplier_norm=lam_norm,
                    )
                )
            if any(n not in stats for n in names):
                status = "unknown"
            else:
                status = "infeasible" if max(b.shift_max for b in reports) > self.feasibility_tol else "feasible"
            levels.append(LevelReport(k, self._blocks[names[0]].priority, tuple(reports), status))
        return Report(self._i, tuple(levels), self.feasibility_tol, source)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:  # type: ignore[override]
        """The base optimizer's state, multipliers, outer counter, last report's figures and a format version.

        Loadable with ``torch.load(..., weights_only=True)``.
        """
        return {
            "format_version": FORMAT_VERSION,
            "outer_iteration": self._i,
            "optimizer": self.optimizer.state_dict(),
            "blocks": {
                n: {"shape": None if t.shape is None else list(t.shape), "priority": self._blocks[n].priority}
                for n, t in self._tables.items()
            },
            "multipliers": {n: None if t.values is None else t.external().clone() for n, t in self._tables.items()},
            "last_update": {n: [s.clone(), r] for n, (s, r) in self._last.items()},
        }

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:  # type: ignore[override]
        """Restore a :meth:`state_dict`; checks version, names and shapes first, so an error changes nothing."""
        if not isinstance(state_dict, Mapping) or "format_version" not in state_dict:
            raise ValueError("not a HierarchicalALM state dict (no 'format_version')")
        version = state_dict["format_version"]
        if version != FORMAT_VERSION:
            raise ValueError(f"state dict format version {version!r}; this lexalm reads version {FORMAT_VERSION}")
        missing = {"outer_iteration", "optimizer", "multipliers", "last_update"} - set(state_dict)
        if missing:
            raise ValueError(f"state dict lacks {sorted(missing)}")
        saved = dict(state_dict["multipliers"])
        if set(saved) != set(self._blocks):
            raise ValueError(f"state dict has blocks {sorted(saved)}, this HierarchicalALM has {sorted(self._blocks)}")
        i = state_dict["outer_iteration"]
        if isinstance(i, bool) or not isinstance(i, int) or i < 0:
            raise ValueError(f"state dict outer_iteration must be a non-negative int, got {i!r}")
        new_values: dict[str, tuple[tuple[int, ...], Tensor] | None] = {}
        for n, lam in saved.items():
            table = self._tables[n]
            if lam is None:
                if table.shape is not None and self._blocks[n].shape is None:
                    raise ValueError(f"block {n!r}: the state dict has no multipliers but this table has shape")
                new_values[n] = None
                continue
            if not isinstance(lam, Tensor):
                raise ValueError(f"block {n!r}: saved multipliers are not a tensor")
            want = table.shape if table.shape is not None else tuple(lam.shape)
            if tuple(lam.shape) != want:
                raise ValueError(f"block {n!r}: saved multipliers have shape {tuple(lam.shape)}, the block has {want}")
            if not bool(torch.isfinite(lam).all()):
                raise ValueError(f"block {n!r}: saved multipliers contain NaN or Inf")
            values = lam.to(device=self._device, dtype=self._blocks[n].dtype).reshape(table.internal_shape(want))
            new_values[n] = (want, values.clone())
        last = {}
        for n, (s, r) in dict(state_dict["last_update"]).items():
            if n not in self._blocks or not isinstance(s, Tensor) or s.shape != (4,):
                raise ValueError(f"state dict 'last_update' entry {n!r} is malformed")
            last[n] = (s.to(device=self._device, dtype=self._blocks[n].dtype), int(r))
        gammas = self._penalties_at(i)
        self.optimizer.load_state_dict(state_dict["optimizer"])  # validates before it writes
        for n, new in new_values.items():
            table = self._tables[n]
            if new is None:
                table.shape, table.values = self._blocks[n].shape, None
                if table.shape is not None:
                    table.allocate(table.shape)
            else:
                table.shape, table.values = new
        self._i = i
        self._set_penalties(gammas)
        self._last = last

    # ------------------------------------------------------------------ internals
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
        return {n: self._tables[n].parse(residuals[n]) for n in self._blocks if n in residuals}

    # Hooks of the algorithm, overridden by variants (:class:`lexalm.staged.StagedALM`).
    def _objective_term(self, objective: Tensor) -> Tensor:
        return objective

    def _term(self, name: str, rows: Rows) -> Tensor:
        """A block's contribution to :meth:`lagrangian`."""
        block = self._blocks[name]
        lam = self._tables[name].gather(rows)
        return F.penalty_term(rows.c, lam, self._gamma[name], block.cone, block.reduction)

    def _evaluate(self, name: str, rows: Rows) -> tuple[Tensor, Tensor, Any]:
        """New multipliers of ``rows``, their :func:`~lexalm.report.row_stats`, and anything else a variant stages."""
        block, gamma = self._blocks[name], self._gamma[name]
        lam = self._tables[name].gather(rows)
        with torch.no_grad():
            c = rows.c.detach()
            new = F.multiplier_update(c, lam, gamma, block.cone)
            stats = row_stats(block.cone.displacement(c), F.shift_estimate(c, lam, gamma, block.cone))
        return new, stats, None

    def _on_commit(self, extras: dict[str, list[tuple[Tensor | None, Any]]]) -> None:
        """Called once an outer update's multipliers are written, before ``i`` advances."""

    def _penalties_at(self, i: int) -> dict[str, float]:
        return {n: evaluate(s, i, n) for n, s in self._schedule.items()}

    def _set_penalties(self, gammas: dict[str, float]) -> None:
        self._gamma_value = gammas
        for n, g in gammas.items():
            self._gamma[n].fill_(g)

    def _set_initial(self, multipliers: Mapping[str, Tensor]) -> None:
        for n, lam in multipliers.items():
            table = self._tables[self._known(n)]
            if table.shape is None:
                raise ValueError(f"block {n!r}: initial multipliers need a declared shape=")
            if not isinstance(lam, Tensor) or tuple(lam.shape) != table.shape:
                raise ValueError(f"block {n!r}: initial multipliers must be a tensor of shape {table.shape}")
            lam = lam.to(device=self._device, dtype=self._blocks[n].dtype)
            if not bool(torch.isfinite(lam).all()):
                raise ValueError(f"block {n!r}: initial multipliers contain NaN or Inf")
            cone = self._blocks[n].cone
            if isinstance(cone, Cone) and not torch.allclose(cone.project_polar(-lam), -lam, atol=1e-12, rtol=1e-6):
                raise ValueError(f"block {n!r}: initial multipliers must lie in -K° (the paper's sign) for {cone!r}")
        for n, lam in multipliers.items():
            table = self._tables[n]
            table.values = (
                lam.to(device=self._device, dtype=self._blocks[n].dtype)
                .reshape(
                    table.internal_shape(table.shape)  # type: ignore[arg-type]
                )
                .clone()
            )


@dataclass
class _Chunk:
    """One staged chunk of a block: its new multipliers and figures, or (a dense residual under a process group)
    its rows, evaluated at commit once averaged over the ranks."""

    index: Tensor | None
    new: Tensor | None = None
    stats: Tensor | None = None
    extra: Any = None
    count: int = 0
    pending: Rows | None = None


class OuterUpdate:
    """A staged outer update, committed as one outer iteration (see :meth:`HierarchicalALM.outer_update`).

    Example:
        >>> import torch
        >>> from lexalm import ConstraintBlock, HierarchicalALM, cones
        >>> x = torch.zeros(1, requires_grad=True)
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ...     ConstraintBlock("r", cones.Nonpositive(), shape=(4,), penalty=1.0, reduction="sum")])
        >>> with alm.outer_update() as update:
        ...     update.add({"r": (torch.tensor([1.0, 2.0]), torch.tensor([0, 1]))})
        ...     update.add({"r": (torch.tensor([3.0, -1.0]), torch.tensor([2, 3]))})
        >>> alm.outer_iteration, alm.multipliers("r").tolist()
        (1, [-1.0, -2.0, -3.0, -0.0])
    """

    def __init__(self, alm: HierarchicalALM) -> None:
        self._alm = alm
        self._open = True
        self._staged: dict[str, list[_Chunk]] = {}
        self._seen: dict[str, Tensor] = {}
        self._shapes: dict[str, tuple[int, ...]] = {}

    def add(self, residuals: Mapping[str, Residual]) -> None:
        """Validate and stage one chunk: residuals of some blocks, some rows each."""
        if not self._open:
            raise RuntimeError("this outer update is closed; start another with alm.outer_update()")
        alm = self._alm
        parsed = alm._parse(residuals, require_all=False)
        masks: dict[str, Tensor] = {}
        for name, rows in parsed.items():
            table = alm._tables[name]
            if name in self._shapes and rows.shape != self._shapes[name]:
                earlier = self._shapes[name]
                raise ValueError(f"block {name!r}: shape {rows.shape} differs from an earlier chunk's {earlier}")
            table.check_values(rows)
            if name in self._staged:  # a later chunk of this block: its rows must be new
                mask = self._seen.get(name)
                if mask is None:  # built on the second chunk only: one chunk costs no O(rows) mask
                    n = table.internal_shape(rows.shape)[0]
                    mask = torch.zeros(n, dtype=torch.bool, device=rows.c.device)
                    for earlier in self._staged[name]:
                        mask[slice(None) if earlier.index is None else earlier.index] = True
                hit = mask if rows.index is None else mask[rows.index]
                if bool(hit.any()):
                    first = int(hit.nonzero()[0, 0]) if rows.index is None else int(rows.index[hit][0])
                    raise ValueError(f"block {name!r}: row {first} was already given in this outer update")
                masks[name] = mask
        for name, rows in parsed.items():  # all checked: evaluate and stage
            if alm._sync is not None and rows.index is None:  # averaged over the ranks first, at commit
                chunk = _Chunk(None, pending=Rows(rows.c.detach().clone(), None, rows.shape))
            else:
                chunk = _Chunk(rows.index, *alm._evaluate(name, rows), count=rows.c.shape[0])
            self._staged.setdefault(name, []).append(chunk)
            self._shapes[name] = rows.shape
            if name in masks:
                masks[name][slice(None) if rows.index is None else rows.index] = True
                self._seen[name] = masks[name]

    def commit(self) -> None:
        """Write every staged row, advance the counter, compute the next penalties.

        Under ``torch.distributed`` (see :mod:`lexalm.distributed`) the ranks first check that they give the same
        blocks, dense residuals are averaged, and indexed rows reach every rank; every check comes before any write.
        """
        if not self._open:
            raise RuntimeError("this outer update is closed")
        self._open = False
        alm, sync = self._alm, self._alm._sync
        missing = [n for n in alm._blocks if n not in self._staged]
        if missing:
            raise KeyError(f"missing block(s) {missing}: never given in this outer update; nothing was written")
        gammas = alm._penalties_at(alm._i + 1)
        if sync is not None:
            sync.check_same(sorted((n, self._shapes[n], chunks[0].index is None) for n, chunks in self._staged.items()))
            for name, chunks in self._staged.items():
                for chunk in chunks:
                    if chunk.pending is not None:
                        rows = Rows(sync.mean_(chunk.pending.c), None, chunk.pending.shape)
                        chunk.new, chunk.stats, chunk.extra = alm._evaluate(name, rows)
                        chunk.count = rows.c.shape[0]
        tables: dict[str, Tensor] = {}
        stats: dict[str, tuple[Tensor, int]] = {}
        for name, chunks in self._staged.items():
            table = alm._tables[name]
            table.allocate(self._shapes[name])
            assert table.values is not None
            figures = chunks[0].stats
            for chunk in chunks[1:]:
                figures = merge_stats(figures, chunk.stats)
            stats[name] = (figures, sum(chunk.count for chunk in chunks))
            values, written = table.values, [(c.index, c.new) for c in chunks if c.index is not None]
            if chunks[0].index is None:
                values = chunks[0].new
            elif sync is not None:
                values = sync.rows(values, written, name)  # a new table: written below, once all is checked
                stats[name] = sync.stats(*stats[name])  # dense blocks' figures are the same on every rank already
            else:  # nothing can fail from here on without a process group: write in place
                for index, new in written:
                    values.index_copy_(0, index, new)
            tables[name] = values
        for name, values in tables.items():  # everything checked: write
            alm._tables[name].values = values
        alm._on_commit({n: [(c.index, c.extra) for c in chunks] for n, chunks in self._staged.items()})
        alm._i += 1
        alm._set_penalties(gammas)
        alm._last = stats

    def __enter__(self) -> OuterUpdate:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.commit()
        self._open = False
