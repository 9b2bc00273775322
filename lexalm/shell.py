"""The shell's state and its one writer: what an ALM holds, how it is read and how it is written.

:class:`Shell` holds the problem, the method and its state, the tables (:mod:`lexalm.tables`), the
penalties in force, the outer state, the settled weights, the version and the device. It is read as a
:class:`~lexalm.method.View` (what a method reads) or a :class:`~lexalm.plan.Now` (what plans are made
from), and :meth:`Shell._apply` is the one code that writes it, from a checked
:class:`~lexalm.plan.Plan`. It is the :class:`~lexalm.update.Host` of the two-phase changes (an outer
update, a load). The verbs a training loop calls are :class:`~lexalm.HierarchicalALM`'s.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import plan as plans
from . import records
from ._checks import caller_level
from .chunks import Note
from .distributed import sync_for
from .method import Method, View
from .problem import Problem
from .residuals import Residual, Rows
from .state import OuterState, Penalties
from .stopping import grad_sq_norm
from .tables import Tables
from .watch import BLOCK, UnstableStepWarning, Watch
from .wrapped import WrappedOptimizer

__all__ = ["Shell"]


class Shell(WrappedOptimizer):
    """An ALM's state around a base optimizer, and its one writer (see the module text).

    Args:
        optimizer: The base optimizer.
        problem: The checked blocks and levels.
        method: The algorithm; its state starts at ``method.initial(problem)``.
        device: Where the tables live.
        tol: The tolerance (the status rule's and the default method's units).
        process_group: As :class:`~lexalm.HierarchicalALM`'s.
        checks_scale: Whether the first ``lagrangian`` warns where the residuals' scale makes ``tol`` meaningless
            (the tolerance is the default, not given; :func:`lexalm.plan.scale`).
    """

    def __init__(
        self, optimizer: Optimizer, problem: Problem, method: Method[Any], device: torch.device, tol: float,
        process_group: Any, checks_scale: bool = False,
    ) -> None:  # fmt: skip
        super().__init__(optimizer)
        self._problem, self._method, self._tol, self._device = problem, method, tol, device
        self._checks_scale = checks_scale
        self._process_group, self._sync = process_group, sync_for(process_group)
        self._tables = Tables(problem.blocks, device, ("multipliers", *method.tables))
        self._penalties = Penalties(problem.blocks, device)
        self._version, self._settled, self._outer = 0, None, OuterState()
        self._state = method.initial(problem)
        self._gradient: Tensor | None = None  # the squared gradient norm at the last step, if the method observes it
        self._probe: Any = None  # what the method's probe measured since the last update (Method.probe)
        self._watch = Watch()  # the inner loop's Lagrangians, for an unstable step (lexalm.watch)

    # ------------------------------------------------------------------ the host side (lexalm.update.Host)
    def host_now(self) -> plans.Now:
        """The ALM as it stands, read-only: what an outer update or a load plans from."""
        return self._now()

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
                update or a load, or a residual of another shape given to ``lagrangian`` since).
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
                self._gradient = self._probe = None
                self._watch.restart()
            if plan.scale_checked:
                self._checks_scale = False
        return list(plan.notes)

    def to(self, device: torch.device | str) -> Shell:
        """Move the multiplier tables (not the parameters) to ``device``; returns ``self``."""
        if isinstance(device, torch.dtype) or not isinstance(device, (torch.device, str, int)):
            raise TypeError(f"to() moves the tables to a device (a torch.device or a string such as 'cuda'), got "
                            f"{device!r}; the tables keep each block's dtype (ConstraintBlock(dtype=...))")  # fmt: skip
        torch.empty(0, device=device)  # an unavailable device fails here, before anything moved
        device = torch.device(device)
        self._apply(plans.Plan(self._version, device=device, outer=self._outer.to(device),
                              method=records.to(self._state, device)))  # fmt: skip
        return self

    def _step(self, closure: Any = None) -> Any:
        """The base optimizer's step; a method that observes steps gets the parameters' gradient norm then (kept as
        a tensor: read at the outer update, no host synchronization here)."""
        loss = super()._step(closure)
        if self._method.observes_steps:
            params = [p for p in self._parameters() if p.grad is not None]
            self._gradient = grad_sq_norm(params) if params else None
        unstable = self._watch.stepped()
        if unstable is not None:
            self._warn_unstable(*unstable)
        return loss

    def _warn_unstable(self, steps: int, low: float, scale: float) -> None:
        """The watch's warning (:mod:`lexalm.watch`): where, how far the Lagrangian rose, the likely cause."""
        seen = (f"stayed at {low:.3g} or more over the last {BLOCK} steps, {low / scale:.3g}x its largest of the "
                f"loop's first {BLOCK} ({scale:.3g})," if math.isfinite(low) else "is not finite")  # fmt: skip
        where = f"at step {steps} of the inner loop after outer iteration i={self._outer.iteration}"
        warnings.warn(f"{type(self).__name__}: the Lagrangian {seen} {where}: the inner loop is unstable (SGD's "
                      f"iterate diverges so; Adam's overshoots and may recover); "
                      f"{plans.too_long(self._view(), self.optimizer)}", UnstableStepWarning,
                      stacklevel=caller_level())  # fmt: skip

    # ------------------------------------------------------------------ reading
    def _probed(self, view: View, parsed: Mapping[str, Rows]) -> None:
        """The method's probe of a Lagrangian's rows (:meth:`~lexalm.method.Method.probe`): eager (not compiled, not
        inside a ``torch.func`` transform) and with gradients on, through the Lagrangian's own ``view``; kept, as the
        step's gradient is, for the next update."""
        if self._method.probes and _eager():
            self._probe = self._method.probe(view, self._state, parsed, self._probe, self._sync)

    def _watched(self, lagrangian: Tensor) -> None:
        """A Lagrangian for the watch (:mod:`lexalm.watch`), computed with gradients on, eagerly: the watch sees it
        when its backward runs (a hook), so that one computed for a log and never differentiated is not the step's."""
        if _eager() and lagrangian.requires_grad:
            value, watch = lagrangian.detach(), self._watch
            lagrangian.register_hook(lambda grad: watch.saw(value))

    def _view(self) -> View:
        """What the method reads (the training step reads only this: a compiled step guards on nothing else)."""
        return View(self._problem, self._tables.preview(), self._penalties, self._outer, self._settled,
                    self._tol, self._device, self._parameters)  # fmt: skip

    def _now(self) -> plans.Now:
        """The ALM as it stands, read-only: what plans are made from."""
        return plans.Now(self._view(), self._tables, self._method, self._state, self._version, self._gradient,
                         self._sync, self.optimizer, type(self).__name__, self._checks_scale, self._probe)  # fmt: skip

    def _parameters(self) -> list[Tensor]:
        return [p for g in self.optimizer.param_groups for p in g["params"]]

    def _parse(self, residuals: Mapping[str, Residual], require_all: bool = True) -> dict[str, Rows]:
        return self._problem.parse(residuals, self._tables.shapes(), self._device, require_all)

    # ------------------------------------------------------------------ pickling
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
        state = {"_checks_scale": False, "_probe": None, "_watch": Watch(), **state}  # (pickled before these)
        super().__setstate__(state)
        self._sync = sync_for(self._process_group)


def _eager() -> bool:
    """Whether a Lagrangian is computed with gradients on and eagerly: not compiled, not inside a ``torch.func``
    transform (the probe and the watch run only then)."""
    if not torch.is_grad_enabled() or torch.compiler.is_compiling():
        return False
    return not torch._C._are_functorch_transforms_active()
