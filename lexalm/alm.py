r"""HierarchicalALM: the thin stateful shell that runs a method around the user's optimizer.

The user's inner loop minimizes :meth:`HierarchicalALM.lagrangian` with the base
optimizer (:meth:`~HierarchicalALM.step`); after it,
:meth:`~HierarchicalALM.update_multipliers` takes the residuals at the iterate. What the
Lagrangian holds and how the multipliers move is the method's (:mod:`lexalm.method`;
by default :class:`~lexalm.methods.shift.ShiftAware`; the paper's Algorithm 1 is
:class:`~lexalm.methods.ialm.IALM`): the shell parses and
checks, plans and applies. Every change of state is checked into a
:class:`~lexalm.plan.Plan` first, and :meth:`Shell._apply <lexalm.shell.Shell._apply>` (:mod:`lexalm.shell`) is
the one code that writes: the tables (:mod:`lexalm.tables`), the outer state, the method's state and the
penalties in force. This module holds the verbs.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import checkpoint
from . import plan as plans
from ._checks import flag, positive_finite
from .block import ConstraintBlock
from .method import Method
from .methods.shift import ShiftAware
from .problem import Problem
from .report import Report, build
from .residuals import Residual, Rows, check_values
from .schedules import ScheduleWarning, check_hierarchy
from .shell import Shell
from .update import OuterUpdate, PreparedLoad, warn

__all__ = ["HierarchicalALM"]


class HierarchicalALM(Shell):
    r"""The hierarchical inexact augmented Lagrangian method around any torch optimizer (its state and one writer:
    :class:`~lexalm.shell.Shell`).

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
            iterates). Give it in your residuals' units: the default (``None``: 1e-3) suits residuals of order 1,
            and the first :meth:`lagrangian` (not compiled) warns where every block's residuals at the start are
            within 10 times it, or a block's above 1e6 times it.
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
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.002), [  # SGD is stable while lr * 2 * 30 < 2:
        ...     ConstraintBlock("sum", cones.Zero(), shape=(1,), reduction="sum")])  # the default top penalty 30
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
        feasibility_tol: float | None = None,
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
        tol = 1e-3 if feasibility_tol is None else positive_finite(feasibility_tol, "feasibility_tol")
        self.check_values = flag(check_values, "check_values")
        if device is None:
            device = next((p.device for g in optimizer.param_groups for p in g["params"]), torch.device("cpu"))
        super().__init__(optimizer, problem, method, torch.device(device), tol, process_group, feasibility_tol is None)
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
            "default method's units, in which its penalties, evidence and statuses are kept; build a new "
            f"HierarchicalALM with feasibility_tol={value!r} and start its run afresh (a state dict records the "
            "tolerance and loads only into an ALM of the same)"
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

    def __repr__(self) -> str:
        """The blocks with the penalties in force (a method's own, or the schedules' at this outer iteration) and the
        method."""
        given = self._penalties.values
        blocks = ", ".join(f"{n}(level={self._problem.level_of[n]}, {b.cone!r}, penalty="
                           f"{format(given[n], 'g') if n in given else 'not set until the shapes are known'})"
                           for n, b in self._problem.blocks.items())  # fmt: skip
        name, i, method = type(self).__name__, self.outer_iteration, self._method
        return f"{name}(outer_iteration={i}, method={method!r}, blocks=[{blocks}], optimizer={self.optimizer!r})"

    # ------------------------------------------------------------------ the loop's verbs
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
        self._before_terms(parsed)
        view, method, state, problem = self._view(), self._method, self._state, self._problem
        total, used = method.objective_term(view, state, objective.reshape(())), {}
        for name, rows in parsed.items():
            if self._sync is not None and rows.index is None:  # a dense residual: the same on every rank
                rows = rows.with_values(self._sync.mean(rows.values))
            used[name] = rows
            total = total + problem.scaled(name, rows, method.term(view, state, name, rows), self._settled.reference)
        self._probed(view, used)
        self._watched(total)
        return total

    def _before_terms(self, parsed: Mapping[str, Rows]) -> None:
        """What a :meth:`lagrangian` does before its terms: the values checked if asked, the weights settled the first
        time every shape is known, and once, eagerly, the residuals' scale checked against the default tolerance."""
        if self.check_values:
            for name, rows in parsed.items():
                check_values(self._problem.blocks[name], rows)
        if self._settled is None:
            self._apply(plans.settle(self._now(), parsed))
        if not torch.compiler.is_compiling() and self._checks_scale:
            warn(self._apply(plans.scale(self._now(), parsed)))

    def update_multipliers(self, residuals: Mapping[str, Residual]) -> None:
        """Algorithm 1's multiplier update for every block, then ``i += 1``.

        ``residuals`` are evaluated at the current iterate; rows not given keep
        their multipliers. Every block must be given. Everything is validated
        (values too) before anything is written: an error leaves the tables and
        the counter unchanged. For data in chunks use :meth:`outer_update`.
        """
        with self.outer_update() as update:
            update._add(residuals, copy=False)  # committed on return: the caller's indices cannot change meanwhile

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
