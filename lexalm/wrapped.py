"""WrappedOptimizer: a torch optimizer that delegates to the one it wraps (as schedule-free's wrappers do).

The wrapper registers no parameters of its own: ``param_groups``, ``state`` and
``defaults`` are the base optimizer's, so learning-rate schedulers, ``GradScaler``
and closures (LBFGS) see the base's groups. It keeps torch.optim's own bookkeeping:
its instance hooks (step, ``state_dict`` and ``load_state_dict`` pre and post hooks),
run by the subclass's verbs as a torch optimizer runs them, and pickling (a copy
starts without hooks, as a torch optimizer's does).

The global step hooks (``torch.optim.optimizer.register_optimizer_step_pre_hook`` and
``_post_hook``) run once per step, as for the bare optimizer: the base optimizer's own
step runs them. torch.optim would also run them around the wrapper's ``step`` (it wraps
every optimizer class's ``step`` with both kinds of hook), so that a global weight EMA
or step counter saw two steps for one; the wrapper runs its instance hooks itself instead.
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import torch
from torch.optim import Optimizer

__all__ = ["HOOKS", "WrappedOptimizer"]

HOOKS = (
    "_optimizer_step_pre_hooks",
    "_optimizer_step_post_hooks",
    "_optimizer_state_dict_pre_hooks",
    "_optimizer_state_dict_post_hooks",
    "_optimizer_load_state_dict_pre_hooks",
    "_optimizer_load_state_dict_post_hooks",
)
"""The instance hook tables of a torch optimizer (what a copy or a pickle does not keep)."""


class WrappedOptimizer(Optimizer):
    """A :class:`torch.optim.Optimizer` around ``optimizer``: every verb of torch's is the base's.

    Args:
        optimizer: The base optimizer, already built on the model's parameters.
    """

    def __init__(self, optimizer: Optimizer) -> None:  # (Optimizer.__init__ would register the parameters again)
        self.optimizer = optimizer
        for hooks in HOOKS:
            setattr(self, hooks, OrderedDict())
        self._patch_step_function()

    @property
    def param_groups(self) -> list[dict[str, Any]]:  # type: ignore[override]
        return self.optimizer.param_groups

    @property
    def state(self) -> Any:  # type: ignore[override]
        return self.optimizer.state

    @property
    def defaults(self) -> dict[str, Any]:  # type: ignore[override]
        return self.optimizer.defaults

    def _patch_step_function(self) -> None:
        """Not torch.optim's wrapping of ``step`` in the global and instance hooks (:meth:`step` runs the instance
        ones; the base optimizer's step, the global ones)."""
        self._zero_grad_profile_name = f"Optimizer.zero_grad#{type(self).__name__}.zero_grad"

    def step(self, closure: Callable[[], Any] | None = None) -> Any:  # type: ignore[override]
        """One step of the base optimizer (``closure`` as for LBFGS), between this optimizer's step pre and post hooks
        (:meth:`~torch.optim.Optimizer.register_step_pre_hook`), which get ``(self, args, kwargs)`` as torch.optim
        gives them."""
        args, kwargs = ((self,) if closure is None else (self, closure)), {}
        with torch.autograd.profiler.record_function(f"Optimizer.step#{type(self).__name__}.step"):
            for pre_hook in self._optimizer_step_pre_hooks.values():
                result = pre_hook(self, args, kwargs)
                if result is not None:
                    if not (isinstance(result, tuple) and len(result) == 2):
                        raise RuntimeError(f"a step pre-hook must return None or (args, kwargs), got {result!r}")
                    args, kwargs = result
            out = self._step(*args[1:], **kwargs)
            for post_hook in self._optimizer_step_post_hooks.values():
                post_hook(self, args, kwargs)
        return out

    def _step(self, closure: Callable[[], Any] | None = None) -> Any:
        """The step itself, between the hooks: the base optimizer's."""
        return self.optimizer.step() if closure is None else self.optimizer.step(closure)

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.optimizer.zero_grad(set_to_none=set_to_none)

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        self.optimizer.add_param_group(param_group)

    def __getstate__(self) -> dict[str, Any]:
        """Everything but the hooks and what others patch onto this instance over the class's methods (an LR
        scheduler's step wrapper holds a reference to this object, not to a copy)."""
        cls = type(self)
        return {k: v for k, v in self.__dict__.items() if k not in HOOKS and not hasattr(cls, k)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        for hooks in HOOKS:
            setattr(self, hooks, OrderedDict())
        self._patch_step_function()

    def __copy__(self) -> WrappedOptimizer:
        """A shallow copy shares the base optimizer (its parameters and their state), as ``copy.copy`` of a torch
        optimizer shares its parameter groups; the wrapper's own state is copied, so the two never disagree about
        it."""
        state = self.__getstate__()
        own = copy.deepcopy({k: v for k, v in state.items() if k != "optimizer"})
        other = type(self).__new__(type(self))
        other.__setstate__({**own, "optimizer": self.optimizer})
        return other
