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

**Rows given in part.** Where a Lagrangian gives only some of a level's rows (a minibatch by index), its pull is
an estimate of the level's: averaged over a few Lagrangians, the residual's square holds the estimate's sampling
variance besides the true residual's, of order :math:`(1-m/N)/\text{calls}` of the denominator's square (about
0.45 in :math:`\kappa` at 10 of 50 rows and four calls, whatever the truth). That part is taken away: the
variance outside the cone's active columns (the noise the fit cannot absorb), estimated twice, from each call's rows
(:math:`\frac{1-m/N}{m-1}(m\lVert Q J^\top(\varepsilon\odot d)\rVert^2-\lVert QJ^\top d\rVert^2)`, unbiased for
a uniform sample without replacement) and from the spread of the calls' pulls (free of any sampling assumption:
near 0 when every call gives the same rows), and the smaller taken (:func:`sampling_variance`). A Lagrangian given
all the level's rows has none: full-batch figures are unchanged. A variance estimated from one call's rows is no
evidence: where the calls' spread is carried by fewer than :data:`EFFECTIVE` calls (a level violated on a row or two,
seen in one minibatch: the estimate then equals the whole pull, by construction, and the ratio reads
:math:`\sqrt{f/T}` — 0.056 at 100 of 2,000 rows and 16 calls — whether the level is stationary or not), the ratio
is not read (:data:`LARGE`: no stationarity shown).

These are pure functions of tensors; :class:`~lexalm.methods.ladder.Ladder` computes the vectors in the Lagrangian
(where the residuals have their graph) and keeps the ratios.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ..distributed import Sync

__all__ = [
    "BUDGET",
    "COLUMNS",
    "EFFECTIVE",
    "LARGE",
    "Probe",
    "Pushes",
    "Sample",
    "Variance",
    "cone_fit",
    "flat_grad",
    "nnls_residual",
    "ratio",
    "row_columns",
    "sampling_variance",
]

LARGE = 1e9  # the ratio of a level with no displacement at all (satisfied exactly: nothing to certify)
COLUMNS = 128  # the most rows above whose pushes a probe keeps (the strongest)
BUDGET = 2**24  # the most floats the kept pushes take (fewer columns for a model of many parameters)
EFFECTIVE = 2.0  # the fewest calls a sampling variance taken away must be spread over (Variance.calls)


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


class Sample(NamedTuple):
    r"""One Lagrangian's pull of a level given only some of its rows: :math:`J^\top d` over them and Hutchinson's
    :math:`J^\top(\varepsilon\odot d)` (the level's mean units, float64), how many rows and their share of the
    level's."""

    pull: Tensor
    noise: Tensor
    rows: int
    share: float


@dataclass(frozen=True)
class Probe:
    r"""What the probes of one inner loop gathered (not checkpointed: a resumed run probes again).

    Attributes:
        calls: How many Lagrangians were probed.
        pulls: Per level probed, the sums over the calls that probed it of :math:`J_k^\top d_k` and of the squared
            norm of Hutchinson's :math:`J_k^\top(\varepsilon\odot d_k)` (under ``torch.distributed``: of every
            rank's rows).
        columns: The kept pushes of rows above, ``(parameters, m)``; ``levels``, ``free``, ``strength`` and ``keys``
            per column: its level, whether its sign is free (an equality's row), its force's norm (the strongest are
            kept) and which row it is (a row seen again replaces its earlier push).
        samples: Per level given only some of its rows, each such call's :class:`Sample` (for its pull's sampling
            variance; none kept beyond :data:`BUDGET` floats).
        counts: Per level probed, how many calls probed it.
        kappas: Once complete, each level's ratio (NaN: not probed).
    """

    calls: int = 0
    pulls: dict[int, tuple[Tensor, float]] = field(default_factory=dict)
    columns: Tensor | None = None
    levels: Tensor | None = None
    free: Tensor | None = None
    strength: Tensor | None = None
    keys: Tensor | None = None
    samples: dict[int, tuple[Sample, ...]] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    kappas: Tensor | None = None

    def add(
        self, pulls: dict[int, tuple[Tensor, float]], pushes: Sequence[Pushes], size: int, limit: int,
        samples: Mapping[int, Sample] | None = None,
    ) -> Probe:  # fmt: skip
        """This probe with one more Lagrangian's pulls and pushes (``size`` parameters; a row's newest push, the
        strongest ``limit`` kept) and the samples of the levels it gave in part."""
        given = dict(self.samples)
        for k, sample in (samples or {}).items():
            if 2 * size * (sum(map(len, given.values())) + 1) <= BUDGET:
                given[k] = (*given.get(k, ()), sample)
        summed, counts = dict(self.pulls), dict(self.counts)
        for k, (g, h) in pulls.items():
            g0, h0 = summed.get(k, (torch.zeros_like(g), 0.0))
            summed[k], counts[k] = (g0 + g, h0 + h), counts.get(k, 0) + 1
        new = Pushes.cat(pushes, size)
        if self.columns is not None:
            old = ~torch.isin(self.keys, new.keys)  # type: ignore[arg-type]
            kept = Pushes(self.columns[:, old], self.levels[old], self.free[old], self.strength[old], self.keys[old])  # type: ignore[index]
            new = Pushes.cat([kept, new], size)
        keep = new.strength.argsort(descending=True)[:limit]
        return Probe(self.calls + 1, summed, new.columns[:, keep], new.levels[keep], new.free[keep],
                     new.strength[keep], new.keys[keep], given, counts)  # fmt: skip

    def complete(self, count: int, sync: Sync | None = None, limit: int = COLUMNS) -> Probe:
        r"""This probe with each probed level's :math:`\kappa` over the pushes of the levels above it (of ``count``
        levels). Under ``sync`` every rank's pulls are averaged and its pushes pooled (the strongest ``limit`` of the
        union, a row once): every rank decides alike, as one process over the union of their rows would.
        The residual's sampling variance (a level given in part) is each rank's, averaged and divided by the ranks:
        the variance of the ranks' mean pull."""
        probe = self if sync is None else self._pooled(sync, limit)
        levels = sorted(probe.pulls)
        squares, variances = (torch.zeros(len(levels), dtype=torch.float64) for _ in range(2))
        for i, k in enumerate(levels):
            above = probe.levels < k  # type: ignore[operator]
            calls = probe.counts[k]
            residual, active = cone_fit(probe.pulls[k][0] / calls, probe.columns[:, above], probe.free[above])  # type: ignore[index]
            squares[i] = residual.square().sum()
            variance = sampling_variance(self.samples.get(k, ()), active, calls)
            variances[i] = variance.least if variance.calls >= EFFECTIVE or not variance.least else math.nan
        if sync is not None:
            variances = sync.mean_(variances) / sync.world
        out = torch.full((count,), math.nan, dtype=torch.float64)
        for i, k in enumerate(levels):  # (NaN: one call's variance taken away, no evidence)
            residual = float(squares[i] - variances[i])
            out[k] = LARGE if math.isnan(residual) else _kappa(residual, probe.pulls[k][1] / probe.counts[k])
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
                     meta[3][pick].long(), self.samples, self.counts)  # fmt: skip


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


def cone_fit(
    g: Tensor, columns: Sequence[Tensor] | Tensor, free: Tensor | None = None, sweeps: int = 200
) -> tuple[Tensor, Tensor]:
    r"""The residual :math:`g + A\alpha` of :math:`\min_{\alpha}\lVert g + A\alpha\rVert` over :math:`\alpha_j\ge 0`
    (any sign where ``free``), by coordinate descent on the Gram form, and the active columns (:math:`\alpha_j\ne 0`):
    the residual is orthogonal to them."""
    g = g.double()
    A = columns.double() if isinstance(columns, Tensor) else (
        torch.stack([a.double() for a in columns], 1) if len(columns) else g.new_zeros(g.numel(), 0))  # fmt: skip
    if not A.shape[1]:
        return g, A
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
    return g + A @ alpha.to(A.device), A[:, (alpha != 0).to(A.device)]


def nnls_residual(
    g: Tensor, columns: Sequence[Tensor] | Tensor, sweeps: int = 200, free: Tensor | None = None
) -> float:
    r""":math:`\min_{\alpha}\lVert g + \sum_j\alpha_j a_j\rVert` over :math:`\alpha_j\ge 0` (any sign where
    ``free``): the norm of :func:`cone_fit`'s residual; ``columns`` a sequence of vectors or a matrix of them.

    Example:
        >>> import torch
        >>> from lexalm.methods.certificate import nnls_residual
        >>> round(nnls_residual(torch.tensor([1.0, 1.0]), [torch.tensor([-1.0, 0.0])]), 6)  # (1,1) - 1 (1,0)
        1.0
        >>> round(nnls_residual(torch.tensor([1.0, 1.0]), [torch.tensor([1.0, 0.0])]), 6)  # a column of the wrong sign
        1.414214
    """
    return float(cone_fit(g, columns, free, sweeps)[0].norm())


class Variance(NamedTuple):
    r"""The two estimates of a mean pull's sampling variance (:func:`sampling_variance`); :attr:`least` is used.
    ``calls``: how many calls the spread is carried by, :math:`(\sum_i e_i)^2/\sum_i e_i^2` of the calls' squared
    deviations :math:`e_i` from their mean (``inf`` where they do not deviate): 1 where one call holds it all."""

    rows: float
    spread: float
    calls: float = math.inf

    @property
    def least(self) -> float:
        """The smaller, at least 0 (each estimate's failure mode is an excess: taking less away is the safe side)."""
        return max(0.0, min(self.rows, self.spread))


def sampling_variance(samples: Sequence[Sample], active: Tensor, calls: int) -> Variance:
    r"""The sampling variance, outside the span of the ``active`` columns (:math:`Q` projects onto its complement),
    of the mean of ``calls`` pulls of which ``samples`` gave the level in part (0 for none), estimated twice: from
    each call's rows,

    .. math::
        \frac{1}{T^2}\sum_i \frac{1-f_i}{m_i-1}\bigl(m_i\lVert Q u_i\rVert^2 - \lVert Q g_i\rVert^2\bigr)

    (:math:`g_i` a call's pull over its :math:`m_i` rows, a share :math:`f_i` of the level's, :math:`u_i` its
    Hutchinson vector: :math:`m_i\,\mathbb E\,u_iu_i^\top - g_ig_i^\top` is :math:`m_i-1` times the rows' sample
    covariance; unbiased for uniform samples without replacement, infinite from one row), and, where every call gave
    the level in part, from the calls' spread :math:`\frac{1}{T(T-1)}\sum_i\lVert Q(g_i-\bar g)\rVert^2` (unbiased
    for independent calls, whatever their sampling: 0 where every call gives the same rows; it also holds the
    iterate's drift over the calls, which the first does not; infinite otherwise).

    Example:
        >>> import torch
        >>> from lexalm.methods.certificate import Sample, sampling_variance
        >>> rows = torch.eye(3, dtype=torch.float64)  # rows 0 and 1 of 3, then rows 1 and 2, each of pull e_r / 2
        >>> a = Sample((rows[0] + rows[1]) / 2, (rows[0] - rows[1]) / 2, 2, 2 / 3)
        >>> b = Sample((rows[1] + rows[2]) / 2, (rows[1] + rows[2]) / 2, 2, 2 / 3)
        >>> [round(v, 6) for v in sampling_variance([a, b], rows[:, :0], 2)]  # the truth: 1/12; two calls alike
        [0.083333, 0.125, 2.0]
    """
    if not samples:
        return Variance(0.0, 0.0)
    basis = torch.linalg.pinv(active.T @ active) if active.shape[1] else None

    def outside(x: Tensor) -> float:  # the squared norm of Q x
        if basis is None:
            return float(x.square().sum())
        y = active.T @ x
        return float(x.square().sum() - y @ basis @ y)

    rows = sum(math.inf if s.rows < 2 else (1 - s.share) / (s.rows - 1) * (s.rows * outside(s.noise) - outside(s.pull))
               for s in samples) / calls**2  # fmt: skip
    mean = sum(s.pull for s in samples) / len(samples)
    deviations = [outside(s.pull - mean) for s in samples]
    spread = sum(deviations) / (calls * (calls - 1)) if len(samples) == calls > 1 else math.inf
    square = sum(e * e for e in deviations)
    return Variance(rows, spread, sum(deviations) ** 2 / square if square > 0 else math.inf)


def ratio(g: Tensor, noise_sq: float, columns: Sequence[Tensor] | Tensor, free: Tensor | None = None) -> float:
    r""":math:`\kappa`: the cone residual of ``g`` over the columns, over the root of ``noise_sq`` (Hutchinson's
    estimate of :math:`\sum_r\lVert J_r^\top d_r\rVert^2`); :data:`LARGE` where there is no displacement."""
    return _kappa(nnls_residual(g, columns, free=free) ** 2, noise_sq)


def _kappa(residual_sq: float, noise_sq: float) -> float:
    """The ratio of a squared residual (less any sampling variance: at least 0) to a squared denominator."""
    if noise_sq <= 0.0:
        return LARGE
    return min(LARGE, max(residual_sq, 0.0) ** 0.5 / noise_sq**0.5)
