r"""The seam for methods: what an ALM's algorithm is, apart from the shell that runs it.

A :class:`Method` is a strategy object (Cooper's strategies, optax's pure transforms):
it reads, through a read-only :class:`View`, the problem, the tables, the penalties in
force and the outer state, and returns what it wants written; it never writes. Its own
state (``S``, a frozen record, ``None`` for a method without one) is replaced whole by
the ALM when a plan is applied (:mod:`lexalm.plan`). The verbs, in the order of events:

- :meth:`~Method.term` and :meth:`~Method.objective_term`: its parts of the Lagrangian;
- :meth:`~Method.evaluate`: a chunk's new multipliers and report figures, pure;
- :meth:`~Method.advance`: once an update's chunks are all in, its new state and the table
  writes it wants beyond the multipliers' (read from a preview of the tables as the update
  leaves them), and the warnings to give once it is written;
- :meth:`~Method.in_force`: the penalties the Lagrangian and the next update use, from the
  schedules' (which checkpoints record);
- :meth:`~Method.decisions`: each level's status and limits for the report;
- :meth:`~Method.dump` / :meth:`~Method.check_saved`: its part of a state dict (its tables are the
  store's to dump and check), checked on load before anything is written.

The methods themselves live in :mod:`lexalm.methods`; :class:`~lexalm.methods.ialm.IALM` is the paper's method
(Algorithm 1, no state of its own).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import torch
from torch import Tensor

from .problem import Problem, Settled
from .residuals import Rows
from .schedules import Schedule
from .state import Decision, OuterState, Penalties
from .tables import TablesView, Write
from .update import ChunkResult, Note

__all__ = ["IALM", "Advance", "Method", "View"]  # IALM: its old path (lexalm.methods.ialm)

S = TypeVar("S")


@dataclass(frozen=True)
class View:
    """What a method reads of an ALM (never writes).

    Attributes:
        problem: The blocks, levels and schedules.
        tables: The tables (at an update's :meth:`Method.advance`: as the update leaves them).
        penalties: The penalties in force (the update's own at :meth:`Method.advance`).
        outer: The outer state (at :meth:`Method.advance`: the update's new one, ``i`` advanced).
        settled: The weights once every shape is known.
        feasibility_tol: The report's tolerance.
        device: Where the tables live.
        parameters: The base optimizer's parameters, in order (read them, never write them).
    """

    problem: Problem
    tables: TablesView
    penalties: Penalties
    outer: OuterState
    settled: Settled | None
    feasibility_tol: float
    device: torch.device
    parameters: Callable[[], list[Tensor]]

    def schedules(self) -> Mapping[str, Schedule]:
        """The schedules in use: the settled ones, or as given before every shape is known."""
        return self.settled.schedules if self.settled is not None else self.problem.given


@dataclass(frozen=True)
class Advance(Generic[S]):
    """What :meth:`Method.advance` returns: its new state, the writes it wants after the update's own, in order,
    and the warnings (message, category) to give once the update is written."""

    state: S
    writes: tuple[Write, ...] = ()
    notes: tuple[Note, ...] = ()


class Method(Protocol[S]):
    """An ALM's algorithm (see the module text). ``name``: what state dicts record of it (a state dict of another
    method is refused); ``key``: the state-dict entry its state goes in (``None``: it has none); ``tables``: the
    kinds of per-row table it owns (the store dumps, checks and moves them); ``observes_steps``: the ALM keeps the
    squared gradient norm of each step for :meth:`advance`; ``schedules``: whether its penalties follow the blocks'
    schedules (then ``check_schedules`` checks them)."""

    name: str
    schedules: bool
    key: str | None
    tables: tuple[str, ...]
    observes_steps: bool

    def initial(self, problem: Problem) -> S:
        """The state of a new run (raises ``ValueError`` on settings that do not fit the problem)."""
        ...

    def in_force(self, view: View, state: S, penalties: Mapping[str, float]) -> dict[str, float]:
        """The penalties in use, from the schedules' ``penalties`` (``view.settled``: the weights they come with)."""
        ...

    def objective_term(self, view: View, state: S, objective: Tensor) -> Tensor: ...

    def term(self, view: View, state: S, name: str, rows: Rows) -> Tensor:
        """A block's part of the Lagrangian over ``rows``, as the functional core reduces it (the ALM scales it)."""
        ...

    def evaluate(self, view: View, state: S, name: str, rows: Rows) -> ChunkResult:
        """The new multipliers of ``rows`` and their figures; pure (the report calls it too)."""
        ...

    def advance(
        self, view: View, state: S, results: Mapping[str, list[ChunkResult]], gradient: Tensor | None
    ) -> Advance[S]:
        """After an update's chunks (``gradient``: the squared gradient norm at the last :meth:`step` since the last
        update, if ``observes_steps`` and a step ran)."""
        ...

    def decisions(self, view: View, state: S) -> list[Decision]: ...

    def dump(self, state: S) -> dict[str, Any]:
        """Its part of a state dict (beside its tables, which the ALM adds under the same key)."""
        ...

    def check_saved(self, view: View, saved: Mapping[str, Any], state_dict: Mapping[str, Any]) -> S:
        """The state a state dict's entry holds, checked (``state_dict``: the whole, checked as far as the ALM's
        part goes); raises ``ValueError`` naming what is wrong, writes nothing."""
        ...

    def to(self, state: S, device: torch.device) -> S: ...


from .methods.ialm import IALM  # noqa: E402  (its old import path; the seam's types above come first)
