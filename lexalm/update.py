"""Two-phase changes of an ALM's state: a chunked outer update, and a load; each is prepared, then applied.

An outer update has three steps, each a visible object over its ALM's :class:`Host` side:

1. :class:`OuterUpdate` stages: it checks each chunk (values, rows given twice) and keeps what the
   ALM's method computes from it (a :class:`ChunkResult`); it writes no state of the ALM.
2. :meth:`OuterUpdate.prepare` checks the whole update (its :class:`~lexalm.chunks.Chunks`) into a
   :class:`~lexalm.plan.Plan` (:func:`lexalm.plan.update` on the host's :meth:`Host.host_now`), nothing
   written: a :class:`PreparedUpdate`.
3. :meth:`PreparedUpdate.apply` checks that the ALM has not changed since and writes the plan
   (:meth:`Host.host_write`, the ALM's one writer); the update's warnings (a :data:`Note` each) come
   after the writes. :meth:`OuterUpdate.commit` is the two phases at once.

A load is :meth:`HierarchicalALM.prepare_load <lexalm.HierarchicalALM.prepare_load>` (the pre-hooks and
every check: a :class:`PreparedLoad`, nothing written), then :meth:`PreparedLoad.apply` (the writes, then
the post-hooks). :class:`lexalm.Batch` prepares every problem's update or load before it applies any.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Protocol

import torch
from torch import Tensor

from . import plan as plans
from ._checks import caller_level
from .chunks import Chunks, Note
from .plan import Now, Plan
from .residuals import Residual, Rows, check_values, table_shape

__all__ = ["Host", "OuterUpdate", "PreparedLoad", "PreparedUpdate", "warn"]


def warn(notes: Iterable[Note]) -> None:
    """Give each of a written change's warnings, at the user's line."""
    for message, category in notes:
        warnings.warn(message, category, stacklevel=caller_level())


class Host(Protocol):
    """What an outer update and a load need of their ALM (:class:`~lexalm.HierarchicalALM` is one): a read-only
    snapshot to plan from, and its one writer. Not a training loop's verbs (``outer_update``, ``load_state_dict``,
    ``prepare_load``)."""

    def host_now(self) -> Now:
        """The ALM as it stands, read-only (:class:`~lexalm.plan.Now`): its blocks, version, method, tables."""
        ...

    def host_write(self, plan: Plan) -> list[Note]:
        """Write a checked plan (refused, before any write, where the ALM changed since); its warnings to give."""
        ...

    def host_loaded(self) -> None:
        """The load post-hooks, once a load is written."""
        ...


def _check_current(host: Host, began: int) -> None:
    """Refuse an update whose ALM changed since it began."""
    if host.host_now().version != began:
        raise RuntimeError(
            "the ALM changed since this outer update began (another update was committed, or a state dict "
            "loaded): its chunks were evaluated on the old multipliers; nothing was written, start a new one"
        )


@dataclass(frozen=True)
class PreparedUpdate:
    """An outer update checked into its plan, nothing written (phase one, :meth:`OuterUpdate.prepare`); phase two,
    :meth:`apply`, writes it.

    Attributes:
        host: The ALM it updates.
        plan: What it writes (:class:`~lexalm.plan.Plan`; ``plan.version``: the ALM's version it was checked at).
    """

    host: Host = field(repr=False)
    plan: Plan

    def apply(self) -> list[Note]:
        """Write the update, once.

        Returns:
            The warnings the update gives (the caller warns: :meth:`OuterUpdate.commit` each,
            :class:`lexalm.Batch` each distinct one once).

        Raises:
            RuntimeError: before any write, where the ALM changed since the update began (another update was
                committed, this one included, or a state dict loaded).
            ValueError: before any write, where a residual of another shape was given to the ALM's
                :meth:`~lexalm.HierarchicalALM.lagrangian` since.
        """
        _check_current(self.host, self.plan.version)
        return self.host.host_write(self.plan)


@dataclass(frozen=True)
class PreparedLoad:
    """A state dict checked into its plan, nothing written (phase one,
    :meth:`HierarchicalALM.prepare_load <lexalm.HierarchicalALM.prepare_load>`: the pre-hooks have run); phase two,
    :meth:`apply`, writes it and runs the post-hooks.

    Attributes:
        host: The ALM it loads into.
        plan: What it writes (:class:`~lexalm.plan.Plan`).
    """

    host: Host = field(repr=False)
    plan: Plan

    def apply(self) -> list[Note]:
        """Write the state dict, then run the load post-hooks.

        Returns:
            The warnings the load gives once written (a load plans none).

        Raises:
            RuntimeError: before any write, where the ALM changed since it was prepared (an update was committed, or
                a state dict loaded, this one included).
        """
        notes = self.host.host_write(self.plan)
        self.host.host_loaded()
        return notes


class OuterUpdate:
    """A staged outer update, committed as one outer iteration (see :meth:`HierarchicalALM.outer_update`).

    Two phases: :meth:`prepare` checks the staged chunks into a :class:`PreparedUpdate` (nothing written), whose
    :meth:`~PreparedUpdate.apply` writes; :meth:`commit` (or leaving the ``with`` block) does both and warns.

    Args:
        host: The ALM, whose :class:`Host` side parses, evaluates, plans and writes.

    Example:
        >>> import torch
        >>> from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones
        >>> x = torch.zeros(1, requires_grad=True)
        >>> alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ...     ConstraintBlock("r", cones.Nonpositive(), shape=(4,), penalty=1.0, reduction="sum")], method=IALM())
        >>> with alm.outer_update() as update:
        ...     update.add({"r": (torch.tensor([1.0, 2.0]), torch.tensor([0, 1]))})
        ...     update.add({"r": (torch.tensor([3.0, -1.0]), torch.tensor([2, 3]))})
        >>> alm.outer_iteration, alm.multipliers("r").tolist()
        (1, [-1.0, -2.0, -3.0, -0.0])
    """

    def __init__(self, host: Host) -> None:
        now = host.host_now()
        self._host, self._blocks, self._began = host, now.view.problem.blocks, now.version
        self._defer_dense = now.sync is not None  # dense residuals wait for their average over the ranks
        self._open = True
        self._staged = Chunks()
        self._seen: dict[str, Tensor] = {}  # rows given so far, built from a block's second chunk on

    def add(self, residuals: Mapping[str, Residual]) -> None:
        """Validate and stage one chunk: residuals of some blocks, some rows each."""
        self._add(residuals, copy=True)

    def _add(self, residuals: Mapping[str, Residual], copy: bool) -> None:
        """:meth:`add`; ``copy=False`` keeps the caller's index tensors, for a chunk committed before the caller
        gets control back (:meth:`HierarchicalALM.update_multipliers <lexalm.HierarchicalALM.update_multipliers>`)."""
        if not self._open:
            raise RuntimeError("this outer update is closed; start another with alm.outer_update()")
        self._check_current()
        staged, now = self._staged, self._host.host_now()
        # the indices copied: a buffer the caller refills for the next chunk must not move these rows
        parsed = {
            n: r if r.index is None or not copy else replace(r, index=r.index.clone())
            for n, r in now.parse(residuals, require_all=False).items()
        }
        masks: dict[str, Tensor] = {}
        for name, rows in parsed.items():
            if name in staged.shapes and rows.shape != staged.shapes[name]:
                earlier = staged.shapes[name]
                raise ValueError(f"block {name!r}: shape {rows.shape} differs from an earlier chunk's {earlier}")
            check_values(self._blocks[name], rows, now.diverged)
            if name in staged.names():  # a later chunk of this block: its rows must be new
                masks[name] = self._unseen(name, rows)
        results = {  # every block of the chunk evaluated (an overflow raises here) before any is staged
            n: plans.evaluate(now, n, rows)
            for n, rows in parsed.items()
            if not (self._defer_dense and rows.index is None)
        }
        for name, rows in parsed.items():
            if name in results:
                staged.results.setdefault(name, []).append(results[name])
            else:  # under a process group a dense residual waits for its average over the ranks
                staged.pending[name] = rows.with_values(rows.values.detach().clone())
            staged.shapes[name] = rows.shape
            if name in masks:
                masks[name][slice(None) if rows.index is None else rows.index] = True
                self._seen[name] = masks[name]

    def _unseen(self, name: str, rows: Rows) -> Tensor:
        """The mask of the rows given so far of ``name`` (not yet marked with ``rows``); a row of ``rows`` among
        them is an error."""
        mask = self._seen.get(name)
        if mask is None:  # built on the second chunk only: one chunk costs no O(rows) mask
            n = table_shape(self._blocks[name], rows.shape)[0]
            mask = torch.zeros(n, dtype=torch.bool, device=rows.values.device)
            for earlier in self._given(name):
                mask[slice(None) if earlier is None else earlier] = True
        hit = mask if rows.index is None else mask[rows.index]
        if bool(hit.any()):
            first = int(hit.nonzero()[0, 0]) if rows.index is None else int(rows.index[hit][0])
            raise ValueError(f"block {name!r}: row {first} was already given in this outer update")
        return mask

    def _given(self, name: str) -> list[Tensor | None]:
        """The indices of the chunks staged for ``name`` (``None`` for a dense one)."""
        given: list[Tensor | None] = [r.index for r in self._staged.results.get(name, [])]
        return given + ([None] if name in self._staged.pending else [])

    def commit(self) -> None:
        """Commit every staged chunk as one outer iteration (see :meth:`HierarchicalALM.outer_update`): the two phases,
        :meth:`prepare` then :meth:`PreparedUpdate.apply`; the warnings of the update come after its writes."""
        warn(self.prepare().apply())

    def prepare(self) -> PreparedUpdate:
        """Phase one of :meth:`commit`: every check, nothing written. Closes the update.

        Returns:
            The update checked into its plan; its :meth:`~PreparedUpdate.apply` (phase two) writes it, raising only
            where the ALM changed in between (:class:`lexalm.Batch` prepares all its problems' updates, then applies
            them all, then warns).

        Raises:
            RuntimeError: the update is closed, or the ALM changed since it began.
            KeyError, ValueError: what the plan refuses (a block never given, a shape, a penalty; see
                :func:`lexalm.plan.update`).
        """
        if not self._open:
            raise RuntimeError("this outer update is closed")
        self._open = False
        self._check_current()
        return PreparedUpdate(self._host, plans.update(self._host.host_now(), self._staged))

    def _check_current(self) -> None:
        """Refuse, and close, an update whose ALM changed since it began."""
        try:
            _check_current(self._host, self._began)
        except RuntimeError:
            self._open = False
            raise

    def __enter__(self) -> OuterUpdate:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None and self._open:  # (already committed if commit() was called inside the block)
            self.commit()
        self._open = False
