r"""Keeping the multipliers identical on every rank under ``torch.distributed`` (DDP, ``torchrun``).

:class:`~lexalm.HierarchicalALM` asks this module; the math never knows about
processes. What is synchronized, and when:

- **In** :meth:`~lexalm.HierarchicalALM.lagrangian` (every step): a dense block's
  residual is averaged over the ranks with a differentiable all-reduce, so every rank
  evaluates the same term and DDP's gradient average gives exactly the gradient of the
  1-process Lagrangian over the union of the data. Indexed blocks use the local rows
  only: every reduction makes a block's term an unbiased estimate of the full term
  from the rows given (:mod:`lexalm.weights`), so with equal per-rank batches DDP's
  average of the per-rank terms' gradients is the gradient over the union.
- **At an outer update** (once per outer iteration): first the ranks compare what they
  give (block names, shapes, dense or indexed): a mismatch raises the same
  :class:`ValueError` on every rank instead of hanging. Dense residuals are averaged
  (right for a residual of the parameters, identical everywhere, and for per-rank
  means over equal shards; with unequal shards pass each rank's mean scaled by
  ``world * n_rank / n_total``). Indexed rows are updated by the rank that gives them,
  and the new values reach every rank through one all-reduce of the table's changes
  (plus one of a row count, which finds a row given by two ranks: an error on every
  rank, nothing written). The report's figures are reduced too, so ``report()`` is the
  same everywhere.

Every rank must call ``lagrangian`` and the outer update the same number of times.
Give the process group a ``timeout`` (``init_process_group(..., timeout=...)``): a rank
that raises before a collective leaves the others waiting until then.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
import torch.distributed as dist
from torch import Tensor

from .chunks import ChunkResult, Chunks, figures
from .report import NORMS, RowStats
from .residuals import Rows

__all__ = ["Sync", "resolve", "sync_for"]


class Sync:
    """The collectives lexalm needs, over one process group.

    Args:
        group: A process group (``None``: the default group).
    """

    def __init__(self, group: dist.ProcessGroup | None = None) -> None:
        self.group = group
        self.world = dist.get_world_size(group)
        self.rank = dist.get_rank(group)

    def mean(self, t: Tensor) -> Tensor:
        """The average over ranks, differentiable (its backward all-reduces the gradient)."""
        return _AllReduceSum.apply(t, self.group) / self.world

    def mean_(self, t: Tensor) -> Tensor:
        """The average over ranks, in place, not differentiable."""
        dist.all_reduce(t, op=dist.ReduceOp.SUM, group=self.group)
        return t.div_(self.world)

    def gather(self, t: Tensor) -> Tensor:
        """Every rank's ``t`` (the same shape on every rank), stacked in rank order; not differentiable."""
        out = [torch.empty_like(t) for _ in range(self.world)]
        dist.all_gather(out, t.contiguous(), group=self.group)
        return torch.stack(out)

    def check_same(self, signature: list) -> None:
        """Raise the same ValueError on every rank unless every rank gives the same ``signature``."""
        everyone: list = [None] * self.world
        dist.all_gather_object(everyone, signature, group=self.group)
        for rank, other in enumerate(everyone):
            if other != everyone[0]:
                first = next((a, b) for a, b in zip([*everyone[0], None], [*other, None]) if a != b)
                raise ValueError(
                    f"ranks disagree on an outer update: rank 0 gives {first[0]}, rank {rank} gives {first[1]} "
                    "(every rank must give the same blocks with the same shapes)"
                )

    def outer_update(
        self,
        chunks: Chunks,
        evaluate: Callable[[str, Rows], ChunkResult],
        current: Callable[[str, tuple[int, ...]], Tensor],
    ) -> tuple[dict[str, list[ChunkResult]], dict[str, RowStats], dict[str, Tensor]]:
        """An outer update's chunks made every rank's: the ranks checked to give the same blocks, dense residuals
        averaged and evaluated (``evaluate``), indexed blocks' new tables (from ``current(name, shape)``, the
        multipliers as they stand) with every rank's rows, and the figures reduced.

        Returns:
            Each block's chunk results, its figures, and the new tables of indexed blocks.
        """
        self.check_same(sorted((n, chunks.shapes[n], n in chunks.pending) for n in chunks.names()))
        results = {n: list(c) for n, c in chunks.results.items()}
        for name, rows in chunks.pending.items():
            results.setdefault(name, []).append(evaluate(name, rows.with_values(self.mean_(rows.values))))
        stats, shared = figures(results), {}
        for name, chunk in list(results.items()):
            if name not in chunks.pending:  # a dense block's are the same on every rank already
                pairs = [(c.index, c.multipliers) for c in chunk]
                shared[name] = self.share_rows(current(name, chunks.shapes[name]), pairs, name)  # type: ignore
                stats[name] = self.reduce_stats(stats[name])
                if any(c.estimate is not None or c.gap is not None for c in chunk):
                    results[name] = [self.share_chunks(chunk, shared[name])]
        return results, stats, shared

    def share_chunks(self, chunks: list[ChunkResult], table: Tensor) -> ChunkResult:
        """An indexed block's chunks of every rank as one (a method's estimates and gaps with every rank's rows, as
        the multipliers are): the union of their rows, their new multipliers from ``table``. Two all-reduces each of
        the estimates and the gaps; the rows are distinct over the ranks (:meth:`share_rows` checked)."""
        rows = table.shape[0]
        count = torch.zeros(rows, dtype=torch.int32, device=table.device)
        for c in chunks:
            count.index_fill_(0, c.index, 1)  # type: ignore[arg-type]
        dist.all_reduce(count, op=dist.ReduceOp.SUM, group=self.group)
        union = (count > 0).nonzero()[:, 0]

        def pooled(part: str) -> Tensor | None:
            given = [(c.index, getattr(c, part)) for c in chunks if getattr(c, part) is not None]
            if not given:
                return None
            out = torch.zeros((rows, *given[0][1].shape[1:]), dtype=given[0][1].dtype, device=table.device)
            for index, values in given:
                out.index_copy_(0, index, values)
            dist.all_reduce(out, op=dist.ReduceOp.SUM, group=self.group)
            return out.index_select(0, union)

        return ChunkResult(union, table.index_select(0, union), chunks[0].stats, pooled("estimate"), pooled("gap"))

    def share_rows(self, values: Tensor, chunks: list[tuple[Tensor, Tensor]], name: str) -> Tensor:
        """The table after every rank writes its ``(index, new)`` rows: one all-reduce of the changes.

        Raises ValueError (on every rank, before anything changes) if two ranks give the same row.
        """
        delta = torch.zeros_like(values)
        count = torch.zeros(values.shape[0], dtype=torch.int32, device=values.device)
        for index, new in chunks:
            delta.index_copy_(0, index, new - values.index_select(0, index))
            count.index_fill_(0, index, 1)
        dist.all_reduce(count, op=dist.ReduceOp.SUM, group=self.group)
        twice = (count > 1).nonzero()
        if twice.numel():
            raise ValueError(f"block {name!r}: row {int(twice[0, 0])} was given by more than one rank")
        dist.all_reduce(delta, op=dist.ReduceOp.SUM, group=self.group)
        return values + delta

    def reduce_stats(self, stats: RowStats) -> RowStats:
        """The figures of every rank's rows together: maxima take the max, 2-norms combine (scaled by their max
        over the ranks, so that they cannot overflow), row counts add. Two all-reduces."""
        v = stats.values
        top = v.clone()
        dist.all_reduce(top, op=dist.ReduceOp.MAX, group=self.group)
        scale = torch.where(top > 0, top, torch.ones_like(top))[NORMS]
        sums = torch.cat(
            [(v[NORMS] / scale).square(), torch.tensor([float(stats.rows)], dtype=v.dtype, device=v.device)]
        )
        dist.all_reduce(sums, op=dist.ReduceOp.SUM, group=self.group)
        norms = scale * sums[:2].sqrt()
        return RowStats(torch.stack([norms[0], top[1], norms[1], top[3]]), round(float(sums[2])))


class _AllReduceSum(torch.autograd.Function):
    """``y = sum over ranks of x``; the gradient of every rank's ``x`` is the sum over ranks of ``dy``."""

    @staticmethod
    def forward(ctx, x: Tensor, group: dist.ProcessGroup | None) -> Tensor:  # type: ignore[override]
        ctx.group = group
        y = x.detach().clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM, group=group)
        return y

    @staticmethod
    def backward(ctx, dy: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        dx = dy.clone()
        dist.all_reduce(dx, op=dist.ReduceOp.SUM, group=ctx.group)
        return dx, None


def sync_for(process_group: object) -> Sync | None:
    """The :class:`Sync` of a ``process_group`` argument, or ``None`` for none.

    ``"auto"``: the default group if one is initialized with more than one rank; ``None``: no sync; or a group.
    """
    if process_group is None:
        return None
    if isinstance(process_group, str):
        if process_group != "auto":
            raise ValueError(f"process_group must be 'auto', None or a ProcessGroup, got {process_group!r}")
        if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
            return None
        return Sync(None)
    return Sync(process_group)  # type: ignore[arg-type]


def resolve(process_group: object) -> Sync | None:
    """Deprecated name of :func:`sync_for`."""
    warnings.warn("lexalm.distributed.resolve is now sync_for", DeprecationWarning, stacklevel=2)
    return sync_for(process_group)
