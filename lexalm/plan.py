"""Plans: everything one change of an ALM's state writes, checked and computed before any of it is written.

An outer update, a load, the first :meth:`~lexalm.HierarchicalALM.lagrangian`'s settling of the
weights, the initial multipliers and a move to another device are each planned first, by the
pure functions here (:func:`start`, :func:`settle`, :func:`update`, :func:`load`) from a
:class:`Now` (the ALM as it stands, read-only): every check runs and every value is computed,
the method's own writes included, into a frozen :class:`Plan`. Then
:meth:`HierarchicalALM._apply <lexalm.HierarchicalALM._apply>`, the only code that writes an
ALM's state, writes it in one order. An error while planning leaves the ALM as it was;
applying raises only where the ALM changed since the plan was made (its ``version``, or a
table's shape set since by a :meth:`~lexalm.HierarchicalALM.lagrangian`).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import torch
from torch import Tensor
from torch.optim import Optimizer

from . import functional as F
from ._checks import caller_level
from .checkpoint import Loading, Writer, check_optimizer_groups, load_outer, read, read_method
from .chunks import ChunkResult, Chunks, Note, figures
from .distributed import Sync
from .method import Method, View
from .multipliers import Checked
from .problem import Settled
from .residuals import Residual, Rows
from .schedules import Schedule, ScheduleWarning
from .state import OuterState
from .tables import Tables, Write
from .weights import level_rates, table_rows

__all__ = ["KEEP", "Now", "Plan", "evaluate", "load", "settle", "start", "update"]

KEEP: Any = type("Keep", (), {"__repr__": lambda self: "KEEP"})()
"""A plan's ``method`` when it leaves the method's state as it is (``None`` is a state)."""


@dataclass(frozen=True)
class Plan:
    """What one change writes, in the order :meth:`HierarchicalALM._apply <lexalm.HierarchicalALM._apply>` writes it.

    Attributes:
        version: The ALM's version the plan was checked against (an update or a load advances it).
        shapes: Residual shapes the tables must still have (a chunked update's; empty: none).
        optimizer: A base-optimizer state dict to load (a load's), first.
        device: Where to move the tables and penalties (``to``).
        settled: The weights to settle on, if they are not settled yet.
        writes: The tables' writes, in order (the update's multipliers, then the method's).
        outer: The new outer state (``None``: unchanged); an update, a load and a move give one.
        method: The method's new state (:data:`KEEP`: unchanged).
        penalties: The penalties in force from now on (``None``: unchanged).
        inner: Whether a new inner loop begins (an update or a load): the steps' gradient is forgotten.
        scale_checked: Whether the residuals' scale has been checked against the default tolerance (the first
            ``lagrangian``'s, :func:`scale`): it is not checked again.
        notes: The warnings to give once it is written.
    """

    version: int
    shapes: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    optimizer: Mapping[str, Any] | None = None
    device: torch.device | None = None
    settled: Settled | None = None
    writes: tuple[Write, ...] = ()
    outer: OuterState | None = None
    method: Any = KEEP
    penalties: Mapping[str, float] | None = None
    inner: bool = False
    notes: tuple[Note, ...] = ()
    scale_checked: bool = False


@dataclass(frozen=True)
class Now:
    """An ALM as it stands, for planning (read-only).

    Attributes:
        view: What its method reads (:class:`~lexalm.method.View`).
        tables: Its tables (to check against and preview; never written here).
        method: Its method, and ``state`` the method's state.
        version: Its version (an update or a load advances it).
        gradient: The squared gradient norm at the last step since the last update (a method that observes steps).
        sync: Its process group's collectives, if any.
        optimizer: The base optimizer.
        name: The ALM's class name (state dicts record it).
    """

    view: View
    tables: Tables
    method: Method[Any]
    state: Any
    version: int
    gradient: Tensor | None
    sync: Sync | None
    optimizer: Optimizer
    name: str
    checks_scale: bool = False  # the tolerance is the default and the residuals' scale is not checked yet
    probe: Any = None  # what the method's probe measured since the last update

    def in_force(
        self, state: Any, i: int, settled: Settled | None, outer: OuterState | None = None
    ) -> dict[str, float]:
        """The method's penalties at outer iteration ``i`` with ``state`` (``settled``'s schedules where it settles
        now; the method sees ``outer``, the outer state at ``i``, where it is not the view's)."""
        view = self.view if outer is None else replace(self.view, outer=outer)
        view = view if settled is None else replace(view, settled=settled)
        return self.method.in_force(view, state, self.view.problem.penalties_at(i, view.schedules()))

    def parse(self, residuals: Mapping[str, Residual], require_all: bool = True) -> dict[str, Rows]:
        """Residuals parsed into rows against the tables' shapes (the structural checks of :mod:`lexalm.residuals`)."""
        return self.view.problem.parse(residuals, self.tables.shapes(), self.view.device, require_all)

    def diverged(self) -> str:
        """What a non-finite residual at an update says besides: where the run is, and the likely cause."""
        return (f"at the update after outer iteration i={self.view.outer.iteration}: an inner loop that diverged "
                f"gives non-finite residuals; {too_long(self.view, self.optimizer)}")  # fmt: skip

    def writer(self) -> Writer:
        """Who writes this ALM's state dicts (its class, its method's name, its base optimizer's class, its
        tolerance)."""
        return Writer(self.name, self.method.name, type(self.optimizer).__name__, self.view.feasibility_tol)

    def records(self, i: int, schedules: Mapping[str, Schedule]) -> dict[str, dict[str, Any]]:
        """What a checkpoint at outer iteration ``i`` says of each block (its penalty by ``schedules``)."""
        problem = self.view.problem
        return problem.records(problem.penalties_at(i, schedules), self.tables.shapes())


def too_long(view: View, optimizer: Optimizer) -> str:
    """The likely cause of an unstable inner loop, in words: the base optimizer's step against the penalties in force
    (an update's non-finite residuals, :mod:`lexalm.watch`'s warning)."""
    penalties = ", ".join(f"{n!r} {v:.3g}" for n, v in view.penalties.values.items())
    given = [g.get("lr") for g in optimizer.param_groups]
    scalar = [r for r in given if isinstance(r, (int, float)) or (isinstance(r, Tensor) and r.numel() == 1)]
    rates = sorted({float(r) for r in scalar})  # (a tensor lr too, as torch.optim allows)
    lr = f" (the base optimizer's lr={', '.join(f'{r:g}' for r in rates)})" if rates else ""
    return (f"a step{lr} too long for the penalties {penalties} in force (a fixed step must stay below 2 / the "
            "curvature they give); try a smaller learning rate")  # fmt: skip


def start(now: Now, multipliers: Mapping[str, Tensor]) -> Plan:
    """A new ALM's: the weights if every shape is declared, the initial multipliers, the penalties at 0."""
    settled = now.view.problem.settle(now.tables.shapes())
    writes = now.tables.initial(multipliers)
    return Plan(now.version, settled=settled, writes=writes, penalties=now.in_force(now.state, 0, settled))


def settle(now: Now, parsed: Mapping[str, Rows]) -> Plan:
    """A first :meth:`~lexalm.HierarchicalALM.lagrangian`'s: the tables' shapes, the weights and the penalties they
    imply."""
    shapes = {n: parsed[n].shape if n in parsed else s for n, s in now.tables.shapes().items()}
    settled = now.view.problem.settle(shapes)
    warn(settled)  # before any write (the tables' shapes too): an error changes nothing
    writes = tuple(Write.allocate("multipliers", n, rows.shape) for n, rows in parsed.items())
    penalties = now.in_force(now.state, now.view.outer.iteration, settled) if settled else None
    return Plan(now.version, settled=settled, writes=writes, penalties=penalties)


def evaluate(now: Now, name: str, rows: Rows) -> ChunkResult:
    """The method's evaluation of a chunk for an outer update: new multipliers that overflow are an error."""
    result = now.method.evaluate(now.view, now.state, name, rows)
    if not F.all_finite(result.multipliers):
        raise ValueError(
            f"block {name!r}: the multiplier update at outer iteration i={now.view.outer.iteration} overflows "
            f"{now.view.problem.blocks[name].dtype} (penalty {now.view.penalties.values[name]:g}, largest residual "
            f"{float(rows.values.abs().max()):g}); nothing was written"
        )
    return result


def update(now: Now, chunks: Chunks) -> Plan:
    """Every check of an outer update, and what it writes: the multipliers, the outer state, the method's state and
    writes, the penalties of the next inner loop.

    Under ``torch.distributed`` (see :mod:`lexalm.distributed`) the ranks first check that they give the same
    blocks, dense residuals are averaged, and indexed rows reach every rank; every check comes before any write.
    """
    view, method, tables = now.view, now.method, now.tables
    problem = view.problem
    missing = [n for n in problem.blocks if n not in chunks.names()]
    if missing:
        raise KeyError(f"missing block(s) {missing}: never given in this outer update; nothing was written")
    tables.check_shapes(chunks.shapes)
    shapes = {n: s or chunks.shapes.get(n) for n, s in tables.shapes().items()}
    settled = problem.settle(shapes) if view.settled is None else None
    if now.sync is None:
        results = {n: list(c) for n, c in chunks.results.items()}
        stats, shared = figures(results), {}
    else:  # every rank's rows (dense residuals averaged)
        step = partial(method.evaluate, view, now.state)
        results, stats, shared = now.sync.outer_update(chunks, step, tables.current)
    rows = {n: table_rows(b, chunks.shapes[n]) for n, b in problem.blocks.items()}
    rates = level_rates(problem.levels, problem.blocks, view.penalties.values, rows)
    outer = view.outer.advanced(stats, problem.levels, rates, view.feasibility_tol)
    writes = _multiplier_writes(results, chunks.shapes, shared)
    probe = method.conclude(view, now.state, now.probe, now.sync)
    after = replace(view, tables=tables.preview(writes), outer=outer, settled=view.settled or settled, probe=probe)
    advance = method.advance(after, now.state, results, now.gradient)
    penalties = now.in_force(advance.state, outer.iteration, settled, outer)
    warn(settled)  # before the writes: an error changes nothing
    return Plan(now.version, shapes=dict(chunks.shapes), settled=settled, writes=(*writes, *advance.writes),
                outer=outer, method=advance.state, penalties=penalties, inner=True, notes=advance.notes)  # fmt: skip


def load(now: Now, state_dict: Mapping[str, Any]) -> Plan:
    """Every check of a state dict, and what loading it writes (the load's pre-hooks have run)."""
    view, tables = now.view, now.tables
    problem = view.problem
    given = state_dict.get("multipliers") if isinstance(state_dict, Mapping) else None
    shapes = {  # where this ALM has not seen a residual yet, the shapes the state dict holds
        n: s or (tuple(given[n].shape) if isinstance(given, Mapping) and isinstance(given.get(n), Tensor) else None)
        for n, s in tables.shapes().items()
    }
    settled = problem.settle(shapes) if view.settled is None else None
    schedules = settled.schedules if settled is not None else view.schedules()
    i, state = read(state_dict, now.writer(), partial(now.records, schedules=schedules))
    checked = tables.check("multipliers", state["multipliers"], check_sign=True)
    writes = [Write.load("multipliers", n, c) for n, c in checked.items()]
    outer = load_outer(state, i, problem.blocks, len(problem.levels), tables.shapes(), view.device)
    method_state, more = _checked_method(now, state, outer, settled, checked)
    penalties = now.in_force(method_state, i, settled, outer)
    check_optimizer_groups(now.optimizer, state["optimizer"])  # what torch's load would refuse, before it
    warn(settled)  # before the writes: an error changes nothing
    return Plan(now.version, optimizer=state["optimizer"], settled=settled, writes=(*writes, *more), outer=outer,
                method=method_state, penalties=penalties, inner=True)  # fmt: skip


def _checked_method(
    now: Now, state: Mapping[str, Any], outer: OuterState, settled: Settled | None, checked: Mapping[str, Checked]
) -> tuple[Any, list[Write]]:
    """The method's state and its tables' loads from a state dict, checked (:func:`lexalm.checkpoint.read_method`,
    against the loaded outer state and the checked multipliers' shapes)."""
    view = replace(now.view, outer=outer, settled=now.view.settled or settled)
    context = Loading.of(view, now.method, {n: c.shape for n, c in checked.items()})
    return read_method(state, context, type(now.state), now.tables, now.name)


def _multiplier_writes(
    results: Mapping[str, list[ChunkResult]], shapes: Mapping[str, tuple[int, ...]], shared: Mapping[str, Tensor]
) -> list[Write]:
    """An update's writes of the multipliers: each block's table allocated, then its chunks' rows (under a process
    group, an indexed block's whole table with every rank's rows)."""
    writes = []
    for name, chunks in results.items():
        writes.append(Write.allocate("multipliers", name, shapes[name]))
        if name in shared:
            writes.append(Write.rows("multipliers", name, None, shared[name]))
        else:
            writes += [Write.rows("multipliers", name, c.index, c.multipliers) for c in chunks]
    return writes


SMALL, LARGE = 10.0, 1e6
"""The residuals' scale against the default tolerance that :func:`scale_notes` warns of: every block's largest
residual within ``SMALL`` times it, or a block's above ``LARGE`` times it."""


def scale(now: Now, parsed: Mapping[str, Rows]) -> Plan:
    """The first :meth:`~lexalm.HierarchicalALM.lagrangian`'s check of the residuals' scale against the default
    tolerance, at the iterate the run starts from (after an inner loop a satisfied equality is as small as the
    tolerance, whatever its units): the flag that it was checked, and its warning (:func:`scale_notes`). One host
    sync, once."""
    given = {n: r.values.detach().abs().amax() for n, r in parsed.items() if r.values.numel()}
    tops = dict(zip(given, torch.stack(list(given.values())).double().tolist())) if given else {}
    return Plan(now.version, notes=scale_notes(tops, now.view.feasibility_tol), scale_checked=True)


def scale_notes(largest: Mapping[str, float], tol: float) -> tuple[Note, ...]:
    """The warning of residuals that make the default tolerance meaningless (``largest``: each block's largest
    absolute residual at the start): every block's within ``SMALL * tol`` (but not all 0: the tolerance is as large
    as the problem, and a level violated by several times its residuals reads feasible), or a block's above
    ``LARGE * tol`` (a tolerance a millionth of the residuals, which no noisy inner loop meets)."""
    if not largest:
        return ()
    huge = sorted(n for n, v in largest.items() if v > LARGE * tol)
    top = max(largest.values())
    if huge:
        what = f"block(s) {huge} have residuals up to {max(largest[n] for n in huge):.3g}, over {LARGE:g} times"
    elif 0 < top <= SMALL * tol:
        what = f"every block's residuals are at most {top:.3g}, within {SMALL:g} times"
    else:
        return ()
    return ((f"{what} the default feasibility_tol={tol:g} at the start: the tolerance is in the residuals' units "
             "(the status rule's; under the default method its penalties are scaled by it too); give "
             "HierarchicalALM(..., feasibility_tol=...) in your residuals' units, e.g. 1e-3 of their typical size",
             UserWarning),)  # fmt: skip


def warn(settled: Settled | None) -> None:
    """Warn of a settling's inversions, at the user's line."""
    for msg in settled.inverted if settled else ():
        warnings.warn(msg, ScheduleWarning, stacklevel=caller_level())
