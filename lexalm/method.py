r"""The seam for methods: what an ALM's algorithm is, apart from the shell that runs it.

A :class:`Method` is a strategy object (Cooper's strategies, optax's pure transforms):
it reads, through a read-only :class:`View`, the problem, the tables, the penalties in
force and the outer state, and returns what it wants written; it never writes. Its own
state (``S``, a frozen record, ``None`` for a method without one) is replaced whole by
the ALM when a plan is applied (:mod:`lexalm.plan`). The verbs, in the order of events:

- :meth:`~Method.term` and :meth:`~Method.objective_term`: its parts of the Lagrangian;
- :meth:`~Method.probe` (a method with ``probes``): what it measures of the Lagrangian's rows while they have their
  graph, kept by the ALM for the next update, and :meth:`~Method.conclude` what it concludes there;
- :meth:`~Method.evaluate`: a chunk's new multipliers and report figures, pure;
- :meth:`~Method.advance`: once an update's chunks are all in, its new state and the table
  writes it wants beyond the multipliers' (read from a preview of the tables as the update
  leaves them), and the warnings to give once it is written;
- :meth:`~Method.in_force`: the penalties the Lagrangian and the next update use, from the
  schedules' (which checkpoints record);
- :meth:`~Method.decisions` and :meth:`~Method.info`: each level's status and limits, and where the method
  stands, for the report.

A method has no checkpoint code: its state is a record that :mod:`lexalm.records` writes and reads back (its
types checked, its ``validate`` run), its :meth:`~Method.settings` are compared on a load, and its tables are the
store's (:mod:`lexalm.checkpoint`). Five members are required (``name``, :meth:`~Method.initial`,
:meth:`~Method.term`, :meth:`~Method.evaluate`, :meth:`~Method.advance`); the rest have their defaults in
:class:`Method` (the paper's: the schedules' penalties, the objective as it is, the status rule of the levels'
histories, no tables, no settings).

The methods themselves live in :mod:`lexalm.methods`; :class:`~lexalm.methods.ialm.IALM` is the paper's method
(Algorithm 1, no state of its own).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import torch
from torch import Tensor

from .chunks import ChunkResult, Note
from .problem import Problem, Settled
from .residuals import Rows
from .schedules import Schedule
from .state import OuterState, Penalties
from .status import Decision, history_decisions
from .tables import TablesView, Write

if TYPE_CHECKING:
    from .distributed import Sync
    from .report import MethodInfo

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
        probe: At an update's :meth:`Method.advance`: what the method's :meth:`Method.probe` measured in the
            Lagrangian since the last update, as :meth:`Method.conclude` left it (``None``: nothing); elsewhere
            ``None``.
    """

    problem: Problem
    tables: TablesView
    penalties: Penalties
    outer: OuterState
    settled: Settled | None
    feasibility_tol: float
    device: torch.device
    parameters: Callable[[], list[Tensor]]
    probe: Any = None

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


class Method(ABC, Generic[S]):
    """An ALM's algorithm (see the module text): subclass it, give ``name`` and the four abstract verbs; the other
    members default to the paper's method's.

    Attributes:
        name: What state dicts record of it (a state dict of another method is refused).
        tables: The kinds of per-row table it owns (the store allocates, dumps, checks and moves them); default none.
        observes_steps: Whether the ALM keeps the squared gradient norm of each step for :meth:`advance`; default no.
        schedules: Whether its penalties follow the blocks' schedules (then ``check_schedules`` checks them);
            default yes.
        probes: Whether the ALM calls :meth:`probe` in the Lagrangian; default no.
    """

    name: str
    tables: tuple[str, ...] = ()
    observes_steps: bool = False
    schedules: bool = True
    probes: bool = False

    @abstractmethod
    def initial(self, problem: Problem) -> S:
        """The state of a new run: a frozen record (:mod:`lexalm.records`), or ``None`` (raises ``ValueError`` on
        settings that do not fit the problem)."""

    @abstractmethod
    def term(self, view: View, state: S, name: str, rows: Rows) -> Tensor:
        """A block's part of the Lagrangian over ``rows``, as the functional core reduces it (the ALM scales it)."""

    @abstractmethod
    def evaluate(self, view: View, state: S, name: str, rows: Rows) -> ChunkResult:
        """The new multipliers of ``rows`` and their figures; pure (the report calls it too)."""

    @abstractmethod
    def advance(
        self, view: View, state: S, results: Mapping[str, list[ChunkResult]], gradient: Tensor | None
    ) -> Advance[S]:
        """After an update's chunks (``gradient``: the squared gradient norm at the last :meth:`step` since the last
        update, if ``observes_steps`` and a step ran)."""

    def objective_term(self, view: View, state: S, objective: Tensor) -> Tensor:
        """The objective's part of the Lagrangian (default: the objective)."""
        return objective

    def in_force(self, view: View, state: S, penalties: Mapping[str, float]) -> dict[str, float]:
        """The penalties in use, from the schedules' ``penalties`` (``view.settled``: the weights they come with;
        default: the schedules')."""
        return dict(penalties)

    def decisions(self, view: View, state: S) -> list[Decision]:
        """Each level's status and limits (default: the status rule of the levels' histories,
        :func:`lexalm.status.history_decisions`)."""
        return history_decisions(view.outer, view.problem.levels, view.feasibility_tol)

    def info(self, view: View, state: S) -> MethodInfo | None:
        """Where the method stands, for the report (default: nothing beyond the statuses)."""
        return None

    def probe(self, view: View, state: S, rows: Mapping[str, Rows], before: Any, sync: Sync | None = None) -> Any:
        """What to measure in the Lagrangian, where the residuals have their graph (a method with ``probes``): called
        at every eager :meth:`~lexalm.HierarchicalALM.lagrangian` with gradients on (not under ``torch.compile`` or a
        ``torch.func`` transform) with the rows its terms got (dense ones averaged over the ranks) and what it
        returned since the last update (``None`` at first; return it unchanged once done); its last result is given
        to the next :meth:`advance` as ``view.probe``, not checkpointed (a resumed run measures again). Under
        ``torch.distributed`` every rank calls it alike, and ``sync`` has the collectives: what it returns must be the
        same on every rank. Default: nothing."""
        return before

    def conclude(self, view: View, state: S, probe: Any, sync: Sync | None = None) -> Any:
        """What a probe concludes at an update, before :meth:`advance` reads it as ``view.probe`` (one still
        measuring when the inner loop ended completed with what it has; under ``torch.distributed`` every rank calls
        it alike). Default: the probe as it is."""
        return probe

    def settings(self) -> Mapping[str, Any] | None:
        """What a state dict records of its settings, compared on a load (its state is only meaningful under them;
        default: none)."""
        return None


from .methods.ialm import IALM  # noqa: E402  (its old import path; the seam's types above come first)
