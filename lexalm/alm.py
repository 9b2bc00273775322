r"""HierarchicalALM: the thin stateful shell that runs a method around the user's optimizer.

The user's inner loop minimizes :meth:`HierarchicalALM.lagrangian` with the base
optimizer (:meth:`~HierarchicalALM.step`); after it,
:meth:`~HierarchicalALM.update_multipliers` takes the residuals at the iterate. What the
Lagrangian holds and how the multipliers move is the method's (:mod:`lexalm.method`;
by default :class:`~lexalm.methods.shift.ShiftAware`; the paper's Algorithm 1 is
:class:`~lexalm.methods.ialm.IALM`): the shell parses and
checks, plans and applies. Every change of state is checked into a
:class:`~lexalm.plan.Plan` first, and :meth:`HierarchicalALM._apply` is the one code that
writes: the tables (:mod:`lexalm.tables`), the outer state, the method's state and the
penalties in force.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import checkpoint, records
from . import plan as plans
from ._checks import flag, positive_finite
from .block import ConstraintBlock
from .distributed import sync_for
from .method import Method, View
from .methods.shift import ShiftAware
from .problem import Problem
from .report import Report, build
from .residuals import Residual, Rows, check_values
from .schedules import ScheduleWarning, check_hierarchy
from .state import OuterState, Penalties
from .stopping import grad_sq_norm
from .tables import Tables
from .update import ChunkResult, Chunks, Note, OuterUpdate, PreparedLoad, warn
from .wrapped import WrappedOptimizer

__all__ = ["HierarchicalALM"]


class HierarchicalALM(WrappedOptimizer):
    r"""The hierarchical inexact augmented Lagrangian method around any torch optimizer.

    Blocks of equal ``priority`` form a level; level 0 (the smallest priority)
    is the most important. The iterates tend to the lexicographic
    closest-feasible problem: the top level satisfied (or its violation
    minimized, if it is infeasible itself), then the next level's violation
    minimized, and so on, then the objective. How is the ``method``'s: by
    default :class:`~lexalm.ShiftAware` finds each level's least violation top
    down and then solves the shifted, feasible problem with bounded penalties;
    ``method=lexalm.IALM()`` is the paper's Algorithm 1, which converges there
    when the penalty ratio between each level and the one above tends to 0 and
    every level has :math:`\sum_i\gamma_i=\infty` (the blocks' schedules).
    With all blocks at one level the paper's method is exactly the flat inexact ALM.

    It is a :class:`torch.optim.Optimizer`: ``step``, ``zero_grad``,
    ``param_groups``, ``state`` and ``add_param_group`` are the base optimizer's,
    so learning-rate schedulers and closures (LBFGS) work unchanged.

    Args:
        optimizer: The base optimizer, already built on the model's parameters.
        blocks: The constraint blocks (unique names).
        method: The algorithm (:mod:`lexalm.methods`). Default: :class:`~lexalm.methods.shift.ShiftAware`, which finds
            each level's least violation and solves the shifted, feasible problem with bounded penalties;
            ``method=lexalm.IALM()`` is the paper's Algorithm 1 with the blocks' penalty schedules.
        device: Where the multiplier tables live (default: the device of the
            optimizer's first parameter).
        multipliers: Optional initial multipliers per block name, in the
            paper's sign (:math:`\lambda\in-\mathcal K^\circ`); default 0.
        feasibility_tol: The tolerance, fixed for the run: the status rule's (a level whose least violation is
            within it reads feasible; :mod:`lexalm.status`) and the default method's units (its penalties scale
            with :math:`(10^{-3}/\text{tol})^2`, so residuals and ``feasibility_tol`` scaled together give the same
            iterates). Give it in your residuals' units: the default 1e-3 suits residuals of order 1.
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
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.002), [  # SGD is stable while lr * 2 * 150 < 2:
        ...     ConstraintBlock("sum", cones.Zero(), shape=(1,), reduction="sum")])  # the default top penalty 150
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
        method: Method[Any] | None = None,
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
        method = ShiftAware() if method is None else method
        problem = Problem(blocks, check_weights=flag(check_schedules, "check_schedules") and method.schedules)
        self._tol = positive_finite(feasibility_tol, "feasibility_tol")
        self.check_values = flag(check_values, "check_values")
        super().__init__(optimizer)
        self._problem, self._method = problem, method
        self._process_group, self._sync = process_group, sync_for(process_group)
        if device is None:
            device = next((p.device for g in optimizer.param_groups for p in g["params"]), torch.device("cpu"))
        self._device = torch.device(device)
        self._tables = Tables(problem.blocks, self._device, ("multipliers", *self._method.tables))
        self._penalties = Penalties(problem.blocks, self._device)
        self._version, self._settled, self._outer = 0, None, OuterState()
        self._state = self._method.initial(problem)
        self._gradient: Tensor | None = None  # the squared gradient norm at the last step, if the method observes it
        start = plans.start(self._now(), multipliers or {})
        self._apply(start)
        if self._method.schedules:  # (a method of its own penalties has no schedule to check)
            levels = [[(n, problem.given[n]) for n in level] for level in problem.levels]
            for msg in [*(check_hierarchy(levels) if check_schedules else ()), *problem.overflows(not check_schedules)]:
                warnings.warn(msg, ScheduleWarning, stacklevel=2)
        plans.warn(start.settled)

    # ------------------------------------------------------------------ accessors
    @property
    def method(self) -> Method[Any]:
        """The algorithm (:mod:`lexalm.methods`)."""
        return self._method

    @property
    def method_state(self) -> Any:
        """The method's state: a frozen record (``None`` for the paper's method), replaced whole at every update and
        load; read it, e.g. ``alm.method_state.freezes`` under the default :class:`~lexalm.ShiftAware`."""
        return self._state

    @property
    def feasibility_tol(self) -> float:
        """The tolerance given at construction (the status rule's, and the default method's units); read-only."""
        return self._tol

    @feasibility_tol.setter
    def feasibility_tol(self, value: object) -> None:
        raise AttributeError(
            f"feasibility_tol is fixed at construction ({self._tol:g}): it is the status rule's tolerance and the "
            "default method's units, in which its penalties and evidence are kept; build a new HierarchicalALM "
            f"with feasibility_tol={value!r} (and load_state_dict from this one, if the problem is the same)"
        )

    @property
    def outer_iteration(self) -> int:
        """The outer counter ``i``: how many multiplier updates were committed."""
        return self._outer.iteration

    @property
    def blocks(self) -> tuple[ConstraintBlock, ...]:
        return tuple(self._problem.blocks.values())

    @property
    def levels(self) -> list[list[str]]:
        """Block names per level, highest priority first."""
        return [list(level) for level in self._problem.levels]

    def level_of(self, name: str) -> int:
        return self._problem.level_of[self._problem.known(name)]

    def penalty(self, name: str) -> float:
        r"""The penalty :math:`\gamma_i` of a block at the current outer iteration."""
        return self._penalties.values[self._problem.known(name)]

    def multipliers(self, name: str) -> Tensor:
        """A copy of a block's multipliers, in the block's shape (paper's sign: ``λ ∈ -K°``)."""
        return self._tables.table("multipliers", self._problem.known(name)).external().clone()

    def to(self, device: torch.device | str) -> HierarchicalALM:
        """Move the multiplier tables (not the parameters) to ``device``; returns ``self``."""
        torch.empty(0, device=device)  # an unavailable device fails here, before anything moved
        device = torch.device(device)
        self._apply(plans.Plan(self._version, device=device, outer=self._outer.to(device),
                              method=records.to(self._state, device)))  # fmt: skip
        return self

    def __repr__(self) -> str:
        """The blocks with the penalties in force (a method's own, or the schedules' at this outer iteration) and the
        method."""
        given = self._penalties.values
        blocks = ", ".join(f"{n}(level={self._problem.level_of[n]}, {b.cone!r}, penalty="
                           f"{format(given[n], 'g') if n in given else 'not set until the shapes are known'})"
                           for n, b in self._problem.blocks.items())  # fmt: skip
        name, i, method = type(self).__name__, self.outer_iteration, self._method
        return f"{name}(outer_iteration={i}, method={method!r}, blocks=[{blocks}], optimizer={self.optimizer!r})"

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the hooks (as for a torch optimizer: a copy starts without them) and the process group."""
        if self._process_group is not None and not isinstance(self._process_group, str):
            raise TypeError(
                f"a {type(self).__name__} with an explicit process_group cannot be pickled or copied (a process "
                "group does not pickle); save state_dict() instead, or build it with process_group='auto'"
            )
        return {k: v for k, v in super().__getstate__().items() if k != "_sync"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        if "feasibility_tol" in state:  # pickled by a lexalm whose tolerance was a plain attribute
            state = {**state, "_tol": state.pop("feasibility_tol")}
        super().__setstate__(state)
        self._sync = sync_for(self._process_group)

    # ------------------------------------------------------------------ the loop's verbs
    def _step(self, closure: Any = None) -> Any:
        """The base optimizer's step; a method that observes steps gets the parameters' gradient norm then (kept as
        a tensor: read at the outer update, no host synchronization here)."""
        loss = super()._step(closure)
        if self._method.observes_steps:
            params = [p for p in self._parameters() if p.grad is not None]
            self._gradient = grad_sq_norm(params) if params else None
        return loss

    def lagrangian(self, objective: Tensor, residuals: Mapping[str, Residual]) -> Tensor:
        r"""The augmented Lagrangian, differentiable in the residuals (the paper's method's, below; another
        :mod:`method <lexalm.method>` has its own terms).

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
        index dtype and length, device), unless ``check_values=True``. Rows given by
        index make a block's term an unbiased estimate of its full term; a dense
        residual estimated on the minibatch (a group's mean) does not: its squared
        penalty is biased by the estimate's variance (:mod:`lexalm.weights`).
        """
        if not isinstance(objective, Tensor) or objective.numel() != 1:
            got = f"shape {tuple(objective.shape)}" if isinstance(objective, Tensor) else type(objective).__name__
            raise ValueError(f"the objective must be a scalar tensor (reduce the loss first, e.g. .mean()), got {got}")
        parsed = self._parse(residuals)
        if self.check_values:
            for name, rows in parsed.items():
                check_values(self._problem.blocks[name], rows)
        if self._settled is None:  # the weights settle the first time every shape is known
            self._apply(plans.settle(self._now(), parsed))
        view, method, state, problem = self._view(), self._method, self._state, self._problem
        total = method.objective_term(view, state, objective.reshape(()))
        for name, rows in parsed.items():
            if self._sync is not None and rows.index is None:  # a dense residual: the same on every rank
                rows = rows.with_values(self._sync.mean(rows.values))
            total = total + problem.scaled(name, rows, method.term(view, state, name, rows), self._settled.reference)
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
            residuals: ``None`` for the figures of the last multiplier update; or
                residuals of every block (held-out data, say), whose figures are
                evaluated with the current multipliers and penalties. The levels'
                statuses and limits are the run's either way: they come from the
                history of the updates (:mod:`lexalm.status`), not from one set of
                figures.
        """
        view, problem = self._view(), self._problem
        figures, source = self._outer.figures, "last update"
        if residuals is not None:
            figures, source = {}, "residuals"
            for name, rows in self._parse(residuals).items():
                check_values(problem.blocks[name], rows)
                figures[name] = self._method.evaluate(view, self._state, name, rows).stats
        priorities = {n: b.priority for n, b in problem.blocks.items()}
        decisions, info = self._method.decisions(view, self._state), self._method.info(view, self._state)
        return build(problem.levels, priorities, self._penalties.values, figures, self._tables.norm, decisions,
                     self._tol, self.outer_iteration, source, type(self).__name__, info)  # fmt: skip

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:  # type: ignore[override]
        """The base optimizer's state, the multipliers, the outer counter and the last update's figures (and the
        method's state), with a record of the problem (:mod:`lexalm.checkpoint`) and a format version.

        Loadable with ``torch.load(..., weights_only=True)``. State-dict pre and post hooks
        (:meth:`~torch.optim.Optimizer.register_state_dict_pre_hook`) run as on a torch optimizer.
        """
        for pre_hook in self._optimizer_state_dict_pre_hooks.values():
            pre_hook(self)
        now, outer = self._now(), self._outer
        blocks = now.records(outer.iteration, now.view.schedules())
        state_dict = checkpoint.write(now.writer(), outer, self.optimizer.state_dict(), blocks, self._tables,
                                      self._method, self._state)  # fmt: skip
        for post_hook in self._optimizer_state_dict_post_hooks.values():
            state_dict = post_hook(self, state_dict) or state_dict
        return state_dict

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:  # type: ignore[override]
        r"""Restore a :meth:`state_dict` of the same problem; everything is checked first, so an error changes nothing.

        Refused, with a message naming the difference: another class (a StagedALM's state into a HierarchicalALM),
        other block names, levels (swapped or merged), cones or sets, reductions, shapes or penalty at the saved
        outer iteration; multipliers that are not finite or not in :math:`-\mathcal K^\circ`. Format 1 still
        loads. Load pre and post hooks run as on a torch optimizer. The two phases: :meth:`prepare_load`, then its
        ``apply()``.
        """
        warn(self.prepare_load(state_dict).apply())

    def prepare_load(self, state_dict: Mapping[str, Any]) -> PreparedLoad:
        """Phase one of :meth:`load_state_dict`: the load pre-hooks, then every check of the state dict
        (:func:`lexalm.plan.load`); nothing written. Phase two is the result's
        :meth:`~lexalm.update.PreparedLoad.apply`: the writes, then the post-hooks (:class:`lexalm.Batch` prepares
        every problem's load before it applies any).
        """
        for pre_hook in self._optimizer_load_state_dict_pre_hooks.values():
            state_dict = pre_hook(self, state_dict) or state_dict
        return PreparedLoad(self, plans.load(self._now(), state_dict))

    # ------------------------------------------------------------------ the host side (lexalm.update.Host)
    # What an OuterUpdate, a PreparedUpdate and a PreparedLoad call, not a training loop: they read and plan,
    # host_write alone writes (through _apply).
    @property
    def host_version(self) -> int:
        """What identifies the state: it changes with every committed update and every load."""
        return self._version

    @property
    def host_defers_dense(self) -> bool:
        """Whether a dense residual at an update waits for its average over the process group's ranks."""
        return self._sync is not None

    def host_parse(self, residuals: Mapping[str, Residual]) -> dict[str, Rows]:
        """An update's chunk parsed into rows (some blocks may be missing); the values are not checked."""
        return self._parse(residuals, require_all=False)

    def host_evaluate(self, name: str, rows: Rows) -> ChunkResult:
        """The method's evaluation of a chunk's rows of ``name`` (:func:`lexalm.plan.evaluate`); nothing written."""
        return plans.evaluate(self._now(), name, rows)

    def host_plan(self, chunks: Chunks) -> plans.Plan:
        """Every check of an update's staged chunks, into its plan (:func:`lexalm.plan.update`); nothing written."""
        return plans.update(self._now(), chunks)

    def host_write(self, plan: plans.Plan) -> list[Note]:
        """Write a checked plan (:meth:`_apply`); returns the warnings to give."""
        return self._apply(plan)

    def host_loaded(self) -> None:
        """The load post-hooks, once a load is written."""
        for post_hook in self._optimizer_load_state_dict_post_hooks.values():
            post_hook(self)

    # ------------------------------------------------------------------ the one writer
    def _apply(self, plan: plans.Plan) -> list[Note]:
        """Write a checked plan (:mod:`lexalm.plan`), in this order: the base optimizer's state, the device, the
        weights, the tables, the outer state, the method's state, the penalties in force. Returns the warnings to
        give after the writes.

        Raises:
            RuntimeError, ValueError: before any write, where the ALM changed since the plan was made (another
                update or a load, or a residual of another shape given to :meth:`lagrangian` since).
        """
        if plan.version != self._version:
            raise RuntimeError("the ALM changed since this plan was made (another update was committed, or a state "
                               "dict loaded); nothing was written")  # fmt: skip
        self._tables.check_shapes(plan.shapes)
        with torch.inference_mode(False):  # planned under inference mode, the state stays trainable (Tables.apply)
            if plan.optimizer is not None:
                self.optimizer.load_state_dict(plan.optimizer)
            if plan.device is not None:
                self._device = plan.device
                self._tables.to(plan.device)
                self._penalties.to(plan.device)
            if plan.settled is not None and self._settled is None:
                self._settled = plan.settled
            self._tables.apply(plan.writes)
            if plan.outer is not None:
                self._outer, self._version = plan.outer, self._version + 1
            if plan.method is not plans.KEEP:
                self._state = plan.method
            if plan.penalties is not None:
                self._penalties.set(plan.penalties)
            if plan.inner:
                self._gradient = None
        return list(plan.notes)

    # ------------------------------------------------------------------ reading
    def _view(self) -> View:
        """What the method reads (the training step reads only this: a compiled step guards on nothing else)."""
        return View(self._problem, self._tables.preview(), self._penalties, self._outer, self._settled,
                    self._tol, self._device, self._parameters)  # fmt: skip

    def _now(self) -> plans.Now:
        """The ALM as it stands, read-only: what plans are made from."""
        return plans.Now(self._view(), self._tables, self._method, self._state, self._version, self._gradient,
                         self._sync, self.optimizer, type(self).__name__)  # fmt: skip

    def _parameters(self) -> list[Tensor]:
        return [p for g in self.optimizer.param_groups for p in g["params"]]

    def _parse(self, residuals: Mapping[str, Residual], require_all: bool = True) -> dict[str, Rows]:
        return self._problem.parse(residuals, self._tables.shapes(), self._device, require_all)

    def host_diverged(self) -> str:
        """What a non-finite residual at an update says besides: where the run is, and the likely cause (host side)."""
        penalties = ", ".join(f"{n!r} {v:.3g}" for n, v in self._penalties.values.items())
        return (f"at the update after outer iteration i={self.outer_iteration}, with the penalties {penalties} in "
                "force: an inner loop that diverged (a step too long for the penalties) gives non-finite residuals; "
                "try a smaller learning rate")  # fmt: skip
