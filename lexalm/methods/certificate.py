r"""The stationarity certificate of an infeasible level: is its violation stationary given the levels above?

A level :math:`k` is infeasible given the levels above when its least violation is positive; at the lexicographic
point its squared distance is then *stationary* under the constraints above (ALGENCAN's and IPOPT's restoration
test, not "the violation stopped falling"): with :math:`d_r = c_r - P_{\mathcal K}(c_r)` its rows' displacements and
:math:`J_r` their Jacobians,

.. math::
    J_k^\top d_k + \sum_{a<k} J_a^\top \nu_a = 0, \qquad \nu_a \text{ in the normal cones of the sets above.}

The ALM's terms of the levels above push each of their rows along :math:`J_r^\top y_r`, :math:`y_r` the row's force
(its penalized displacement, in the normal cone of its set; of either sign on an equality). So the ratio

.. math::
    \kappa_k = \min_{\alpha\ge 0}\Bigl\lVert J_k^\top d_k + \sum_{r\in A}\alpha_r J_r^\top \hat y_r\Bigr\rVert
    \Big/ \Bigl(\sum_r \lVert J_r^\top d_r\rVert^2\Bigr)^{1/2},

:math:`A` the rows of the levels above with a force (at most :data:`COLUMNS` of them, the strongest), is small on an
infeasible level (0 at the limit) and of order 1 on a feasible one that is merely pushed (its displacement is not
balanced by the levels above). The projection is onto the *cone* of the rows' pushes (nonnegative least squares),
not their span: a few hundred active rows can span every parameter, and the span's projection would make every level
look stationary. One column per level above (its whole term's gradient) is not enough either: a level's term also
resists the objective on rows that have nothing to do with the level below, and its sum then points elsewhere. Fewer
columns than the active rows make the test stricter, never looser. The columns are one batched backward pass; the
denominator is estimated without per-row gradients by Hutchinson's identity,
:math:`\mathbb E\lVert J^\top(\varepsilon\odot d)\rVert^2 = \sum_r\lVert J_r^\top d_r\rVert^2` for random signs
:math:`\varepsilon_r` (exact for one row).

These are pure functions of tensors; :class:`~lexalm.methods.ladder.Ladder` computes the vectors in the Lagrangian
(where the residuals have their graph) and keeps the ratios.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ..distributed import Sync

__all__ = ["BUDGET", "COLUMNS", "LARGE", "Probe", "Pushes", "flat_grad", "nnls_residual", "ratio", "row_columns"]

LARGE = 1e9  # the ratio of a level with no displacement at all (satisfied exactly: nothing to certify)
COLUMNS = 128  # the most rows above whose pushes a probe keeps (the strongest)
BUDGET = 2**24  # the most floats the kept pushes take (fewer columns for a model of many parameters)


class Pushes(NamedTuple):
    """Rows' pushes (:func:`row_columns`): the columns ``(parameters, m)``, and per column its level, whether its sign
    is free, its force's norm and which row it is."""

    columns: Tensor
    levels: Tensor
    free: Tensor
    strength: Tensor
    keys: Tensor

    @classmethod
    def cat(cls, parts: Sequence[Pushes], size: int) -> Pushes:
        """One set of pushes of ``parts`` (none: an empty set of ``size`` parameters)."""
        if not parts:
            e = torch.zeros(0)
            return cls(torch.zeros(size, 0, dtype=torch.float64), e.long(), e.bool(), e.double(), e.long())
        return cls(torch.cat([p.columns for p in parts], 1), *(torch.cat([p[i] for p in parts]) for i in range(1, 5)))


@dataclass(frozen=True)
class Probe:
    r"""What the probes of one inner loop gathered (not checkpointed: a resumed run probes again).

    Attributes:
        calls: How many Lagrangians were probed.
        pulls: Per level probed, the sums over the calls of :math:`J_k^\top d_k` and of the squared norm of
            Hutchinson's :math:`J_k^\top(\varepsilon\odot d_k)` (under ``torch.distributed``: of every rank's rows).
        columns: The kept pushes of rows above, ``(parameters, m)``; ``levels``, ``free``, ``strength`` and ``keys``
            per column: its level, whether its sign is free (an equality's row), its force's norm (the strongest are
            kept) and which row it is (a row seen again replaces its earlier push).
        kappas: Once complete, each level's ratio (NaN: not probed).
    """

    calls: int = 0
    pulls: dict[int, tuple[Tensor, float]] = field(default_factory=dict)
    columns: Tensor | None = None
    levels: Tensor | None = None
    free: Tensor | None = None
    strength: Tensor | None = None
    keys: Tensor | None = None
    kappas: Tensor | None = None

    def add(self, pulls: dict[int, tuple[Tensor, float]], pushes: Sequence[Pushes], size: int, limit: int) -> Probe:
        """This probe with one more Lagrangian's pulls and pushes (``size`` parameters; a row's newest push, the
        strongest ``limit`` kept)."""
        summed = dict(self.pulls)
        for k, (g, h) in pulls.items():
            g0, h0 = summed.get(k, (torch.zeros_like(g), 0.0))
            summed[k] = (g0 + g, h0 + h)
        new = Pushes.cat(pushes, size)
        if self.columns is not None:
            old = ~torch.isin(self.keys, new.keys)  # type: ignore[arg-type]
            kept = Pushes(self.columns[:, old], self.levels[old], self.free[old], self.strength[old], self.keys[old])  # type: ignore[index]
            new = Pushes.cat([kept, new], size)
        keep = new.strength.argsort(descending=True)[:limit]
        return Probe(self.calls + 1, summed, new.columns[:, keep], new.levels[keep], new.free[keep],
                     new.strength[keep], new.keys[keep])  # fmt: skip

    def complete(self, count: int, sync: Sync | None = None, limit: int = COLUMNS) -> Probe:
        r"""This probe with each probed level's :math:`\kappa` over the pushes of the levels above it (of ``count``
        levels). Under ``sync`` every rank's pulls are averaged and its pushes pooled (the strongest ``limit`` of the
        union, a row once): every rank decides alike, as one process over the union of their rows would."""
        probe = self if sync is None else self._pooled(sync, limit)
        out = torch.full((count,), math.nan, dtype=torch.float64)
        for k, (g, h) in probe.pulls.items():
            above = probe.levels < k  # type: ignore[operator]
            columns, free = probe.columns[:, above], probe.free[above]  # type: ignore[index]
            out[k] = ratio(g / probe.calls, h / probe.calls, columns, free)
        return replace(probe, kappas=out)

    def _pooled(self, sync: Sync, limit: int) -> Probe:
        """Every rank's pulls averaged and pushes pooled (see :meth:`complete`)."""
        pulls = {k: (sync.mean_(g.clone()), h) for k, (g, h) in sorted(self.pulls.items())}  # (h: every rank's)
        m = self.strength.numel()  # type: ignore[union-attr]

        def pad(t: Tensor, value: float) -> Tensor:
            return torch.cat([t, t.new_full((limit - m, *t.shape[1:]), value)])

        columns = sync.gather(pad(self.columns.T, 0.0))  # type: ignore[union-attr]
        meta = sync.gather(torch.stack([pad(t.double(), v) for t, v in ((self.levels, -1.0), (self.free, 0.0),
                                        (self.strength, -math.inf), (self.keys, -1.0))]))  # type: ignore[arg-type]  # fmt: skip
        columns, meta = columns.reshape(-1, columns.shape[-1]).T, meta.permute(1, 0, 2).reshape(4, -1)
        real = meta[2] > -math.inf
        keys, first = meta[3][real], torch.ones(int(real.sum()), dtype=torch.bool)
        order = keys.argsort(stable=True)
        first[order[1:]] = keys[order[1:]] != keys[order[:-1]]  # a row pushed on two ranks (a dense row) once
        pick = real.nonzero()[:, 0][first]
        pick = pick[meta[2][pick].argsort(descending=True)[:limit]]
        return Probe(self.calls, pulls, columns[:, pick], meta[0][pick].long(), meta[1][pick].bool(), meta[2][pick],
                     meta[3][pick].long())  # fmt: skip


def flat_grad(output: Tensor, params: Sequence[Tensor]) -> Tensor:
    """The gradient of a scalar ``output`` in ``params``, flattened to one float64 vector (zeros where unused); the
    graph is kept for the next one."""
    grads = torch.autograd.grad(output, list(params), retain_graph=True, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1).double() for g, p in zip(grads, params)])


def row_columns(c: Tensor, forces: Tensor, params: Sequence[Tensor], limit: int) -> tuple[Tensor, Tensor, Tensor]:
    r"""The pushes :math:`J_r^\top\hat y_r` of the (at most ``limit``) rows of ``c`` with the largest forces
    ``forces`` (:math:`y_r`, shaped as ``c``), as the columns of a ``(parameters, rows)`` float64 matrix, the forces'
    norms and which rows of ``c`` they are; one batched backward pass (a loop where an operation of the graph does
    not batch)."""
    norms = forces.reshape(forces.shape[0], -1).norm(dim=1)
    rows = norms.nonzero()[:, 0]
    rows = rows[norms[rows].argsort(descending=True)[:limit]]
    strength = norms[rows].double().cpu()
    if not rows.numel():
        return torch.zeros(sum(p.numel() for p in params), 0, dtype=torch.float64), strength, rows.cpu()
    outputs = torch.zeros((rows.numel(), *c.shape), dtype=c.dtype, device=c.device)
    unit = forces[rows] / norms[rows].reshape(-1, *[1] * (c.ndim - 1))
    outputs[torch.arange(rows.numel()), rows] = unit.to(c.dtype)
    try:
        grads = torch.autograd.grad(c, list(params), outputs, retain_graph=True, allow_unused=True,
                                    is_grads_batched=True)  # fmt: skip
        flat = [(torch.zeros(rows.numel(), p.numel(), dtype=torch.float64, device=p.device) if g is None
                 else g.reshape(rows.numel(), -1).double()) for g, p in zip(grads, params)]  # fmt: skip
        return torch.cat(flat, 1).T, strength, rows.cpu()
    except RuntimeError:  # an operation without a batching rule
        return torch.stack([flat_grad((c * o).sum(), params) for o in outputs], 1), strength, rows.cpu()


def nnls_residual(
    g: Tensor, columns: Sequence[Tensor] | Tensor, sweeps: int = 200, free: Tensor | None = None
) -> float:
    r""":math:`\min_{\alpha}\lVert g + \sum_j\alpha_j a_j\rVert` over :math:`\alpha_j\ge 0` (any sign where
    ``free``), by coordinate descent on the Gram form; ``columns`` a sequence of vectors or a matrix of them.

    Example:
        >>> import torch
        >>> from lexalm.methods.certificate import nnls_residual
        >>> round(nnls_residual(torch.tensor([1.0, 1.0]), [torch.tensor([-1.0, 0.0])]), 6)  # (1,1) - 1 (1,0)
        1.0
        >>> round(nnls_residual(torch.tensor([1.0, 1.0]), [torch.tensor([1.0, 0.0])]), 6)  # a column of the wrong sign
        1.414214
    """
    g = g.double()
    A = columns.double() if isinstance(columns, Tensor) else (
        torch.stack([a.double() for a in columns], 1) if len(columns) else g.new_zeros(g.numel(), 0))  # fmt: skip
    if not A.shape[1]:
        return float(g.norm())
    G, b = (A.T @ A).cpu(), (A.T @ g).cpu()
    lower = torch.zeros(A.shape[1], dtype=torch.float64)
    if free is not None:
        lower[free.cpu()] = -math.inf
    alpha = torch.zeros(A.shape[1], dtype=torch.float64)
    diag = G.diagonal().clamp_min(torch.finfo(torch.float64).tiny)
    for _ in range(sweeps):
        moved = 0.0
        for j in range(A.shape[1]):
            new = torch.maximum(alpha[j] - (G[j] @ alpha + b[j]) / diag[j], lower[j])
            moved, alpha[j] = max(moved, float((new - alpha[j]).abs())), new
        if moved <= 1e-12 * (1.0 + float(alpha.abs().max())):
            break
    return float((g + A @ alpha.to(A.device)).norm())


def ratio(g: Tensor, noise_sq: float, columns: Sequence[Tensor] | Tensor, free: Tensor | None = None) -> float:
    r""":math:`\kappa`: the cone residual of ``g`` over the columns, over the root of ``noise_sq`` (Hutchinson's
    estimate of :math:`\sum_r\lVert J_r^\top d_r\rVert^2`); :data:`LARGE` where there is no displacement."""
    if noise_sq <= 0.0:
        return LARGE
    return min(LARGE, nnls_residual(g, columns, free=free) / noise_sq**0.5)
