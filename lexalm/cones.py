r"""Convex cones and sets with their projections.

A constraint block asks that its residual lie in a closed convex set
:math:`\mathcal K`. Every set here provides the Euclidean projection
:math:`P_{\mathcal K}` and the *displacement* :math:`z - P_{\mathcal K}(z)`,
whose norm is :math:`\operatorname{dist}(z, \mathcal K)`. Cones also provide the
projection onto the polar cone
:math:`\mathcal K^\circ = \{y : \langle y, x\rangle \le 0\ \forall x \in \mathcal K\}`;
by Moreau's decomposition :math:`z = P_{\mathcal K}(z) + P_{\mathcal K^\circ}(z)`
with orthogonal parts, so for a cone the displacement *is* :math:`P_{\mathcal K^\circ}(z)`.

Every method is batched: a tensor of shape ``(R, *event)`` holds ``R`` rows and
the set acts on each row independently, with no Python loop over rows.
Elementwise sets (``event_ndim == 0``) act on each entry; :class:`SecondOrder`
acts on the last dim (``event_ndim == 1``).

Writing your own set: subclass :class:`ConvexSet` (or :class:`Cone`),
implement :meth:`~ConvexSet.project` (and :meth:`~Cone.project_polar` for a
cone), set :attr:`~ConvexSet.event_ndim`, and override
:meth:`~ConvexSet.check_shape` if the set only fits some residual shapes.
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod

import torch
from torch import Tensor

__all__ = ["Box", "Cone", "ConvexSet", "Enlarged", "Nonnegative", "Nonpositive", "SecondOrder", "Zero"]


def row_norms(x: Tensor) -> Tensor:
    """The 2-norm of each row of ``x`` over its trailing dims (shape ``(R, ...)`` to ``(R,)``).

    Example:
        >>> import torch
        >>> from lexalm.cones import row_norms
        >>> row_norms(torch.tensor([[3.0, 4.0], [0.0, -2.0]])).tolist()
        [5.0, 2.0]"""
    if x.ndim == 1:
        return x.abs()
    return torch.linalg.vector_norm(x, dim=tuple(range(1, x.ndim)))


class ConvexSet(ABC):
    """A closed convex set, applied row by row.

    Attributes:
        event_ndim: How many trailing dims form one copy of the set
            (0: elementwise; 1: the last dim, as for a second-order cone).
    """

    event_ndim: int = 0

    @abstractmethod
    def project(self, z: Tensor) -> Tensor:
        r"""Euclidean projection :math:`P_{\mathcal K}(z)`, the nearest point of the set."""

    def displacement(self, z: Tensor) -> Tensor:
        r""":math:`z - P_{\mathcal K}(z)`; its norm is :math:`\operatorname{dist}(z, \mathcal K)`."""
        return z - self.project(z)

    def violation(self, c: Tensor) -> Tensor:
        r"""Per-row distance :math:`\operatorname{dist}(c_r, \mathcal K)` of ``c`` of shape ``(R, ...)``.

        The distance of a row is the 2-norm of its displacement over all its
        trailing dims, so a row may hold several copies of the set.
        """
        return row_norms(self.displacement(c))

    def indexable(self, shape: tuple[int, ...]) -> bool:
        """Whether rows of a residual of ``shape`` may be given by index (False: the set differs from row to row)."""
        return True

    def check_shape(self, shape: tuple[int, ...]) -> None:
        """Raise ``ValueError`` if the set cannot act on a residual of ``shape``.

        Args:
            shape: The full residual shape (with the row dim if there is one).
        """
        if len(shape) < self.event_ndim:
            raise ValueError(
                f"{self!r} acts on the last {self.event_ndim} dim(s), "
                f"but the residual shape {tuple(shape)} has only {len(shape)}"
            )


class Cone(ConvexSet):
    """A closed convex cone: a set that also provides the polar projection."""

    @abstractmethod
    def project_polar(self, z: Tensor) -> Tensor:
        r"""Projection :math:`P_{\mathcal K^\circ}(z)` onto the polar cone."""

    def displacement(self, z: Tensor) -> Tensor:
        r"""Moreau: :math:`z - P_{\mathcal K}(z) = P_{\mathcal K^\circ}(z)`."""
        return self.project_polar(z)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Zero(Cone):
    r"""The zero cone :math:`\{0\}` (equality constraints :math:`c = 0`); its polar is the whole space.

    Example:
        >>> import torch
        >>> from lexalm import cones
        >>> cones.Zero().violation(torch.tensor([[3.0, 4.0]])).tolist()
        [5.0]
    """

    def project(self, z: Tensor) -> Tensor:
        return torch.zeros_like(z)

    def project_polar(self, z: Tensor) -> Tensor:
        return z


class Nonpositive(Cone):
    r"""The nonpositive orthant (:math:`c \le 0`); its polar is the nonnegative orthant.

    Example:
        >>> import torch
        >>> from lexalm import cones
        >>> z = torch.tensor([-1.0, 2.0])
        >>> cones.Nonpositive().project(z).tolist(), cones.Nonpositive().project_polar(z).tolist()
        ([-1.0, 0.0], [0.0, 2.0])
    """

    def project(self, z: Tensor) -> Tensor:
        return z.clamp(max=0)

    def project_polar(self, z: Tensor) -> Tensor:
        return z.clamp(min=0)


class Nonnegative(Cone):
    r"""The nonnegative orthant (:math:`c \ge 0`); its polar is the nonpositive orthant.

    Example:
        >>> import torch
        >>> from lexalm import cones
        >>> cones.Nonnegative().violation(torch.tensor([-3.0, 1.0])).tolist()
        [3.0, 0.0]
    """

    def project(self, z: Tensor) -> Tensor:
        return z.clamp(min=0)

    def project_polar(self, z: Tensor) -> Tensor:
        return z.clamp(max=0)


class SecondOrder(Cone):
    r"""The second-order (Lorentz) cone :math:`\{(t, x) : \lVert x\rVert_2 \le t\}` on the last dim, ``t`` first.

    The cone is self-dual, so its polar is :math:`-\mathcal K` and
    :math:`P_{\mathcal K^\circ}(z) = -P_{\mathcal K}(-z)`. With
    :math:`z = (t, x)`:

    .. math::
        P_{\mathcal K}(z) = \begin{cases}
        z & \lVert x\rVert \le t \\
        0 & \lVert x\rVert \le -t \\
        \tfrac{t + \lVert x\rVert}{2}\,\bigl(1, x / \lVert x\rVert\bigr) & \text{otherwise.}
        \end{cases}

    A residual of shape ``(N, 1 + d)`` holds one cone per row; shape ``(1 + d,)``
    is a single cone with no row index. ``d >= 1``.

    Example:
        >>> import torch
        >>> from lexalm import cones
        >>> cones.SecondOrder().project(torch.tensor([0.0, 3.0, 4.0])).tolist()
        [2.5, 1.5, 2.0]
    """

    event_ndim = 1

    def project(self, z: Tensor) -> Tensor:
        t, x = z[..., :1], z[..., 1:]
        nx = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
        half = (t + nx) / 2
        mid = torch.cat([half, half * x / nx.clamp_min(torch.finfo(z.dtype).tiny)], dim=-1)
        return torch.where(nx <= t, z, torch.where(nx <= -t, torch.zeros_like(z), mid))

    def project_polar(self, z: Tensor) -> Tensor:
        return -self.project(-z)

    def check_shape(self, shape: tuple[int, ...]) -> None:
        super().check_shape(shape)
        if shape[-1] < 2:
            raise ValueError(
                f"SecondOrder needs a trailing dim of 1 + d >= 2 (t first, then x), got residual shape {tuple(shape)}"
            )


class Box(ConvexSet):
    r"""The box :math:`\{c : l \le c \le u\}`, elementwise; a set, not a cone (it has no polar).

    Args:
        lower: Scalar, tensor broadcastable to a row's shape (the same bounds for
            every row), or tensor of the full residual's shape (one bound per row:
            a batch of problems; then the full residual must be given, not rows by
            index). ``-inf`` for no bound.
        upper: Likewise (``+inf`` for no bound).

    Example:
        >>> import torch
        >>> from lexalm import cones
        >>> cones.Box(-1.0, 1.0).project(torch.tensor([-3.0, 0.5, 2.0])).tolist()
        [-1.0, 0.5, 1.0]
    """

    def __init__(self, lower: float | Tensor = -math.inf, upper: float | Tensor = math.inf) -> None:
        lo, up = torch.as_tensor(lower).detach().clone(), torch.as_tensor(upper).detach().clone()  # never the caller's
        if lo.is_complex() or up.is_complex():
            raise ValueError("Box bounds must be real")
        if torch.isnan(lo).any() or torch.isnan(up).any():
            raise ValueError("Box bounds must not be NaN")
        try:
            bad = bool((lo > up).any())
        except RuntimeError as err:
            raise ValueError(f"Box bounds of shapes {tuple(lo.shape)} and {tuple(up.shape)} do not broadcast") from err
        if bad:
            raise ValueError("Box needs lower <= upper everywhere")
        self.lower: float | Tensor = float(lo) if lo.ndim == 0 else lo
        self.upper: float | Tensor = float(up) if up.ndim == 0 else up

    def project(self, z: Tensor) -> Tensor:
        lo, up = self.lower, self.upper
        if isinstance(lo, float) and isinstance(up, float):
            return z.clamp(min=lo, max=up)
        lo_t = torch.as_tensor(lo, dtype=z.dtype, device=z.device)
        up_t = torch.as_tensor(up, dtype=z.dtype, device=z.device)
        for b in (lo_t, up_t):
            if b.ndim == z.ndim and b.ndim > 0 and b.shape[0] not in (1, z.shape[0]):
                raise ValueError(
                    f"Box bounds of shape {tuple(b.shape)} are per row of a {b.shape[0]}-row residual, but "
                    f"{z.shape[0]} rows were given: give the block's full residual, not rows by index (or subtract "
                    "the bounds from the residual and use scalar bounds)"
                )
        return torch.minimum(torch.maximum(z, lo_t), up_t)

    def indexable(self, shape: tuple[int, ...]) -> bool:
        """False with bounds per row (a bound of the residual's full shape): rows by index would lose their boxes."""
        return not any(isinstance(b, Tensor) and b.ndim == len(shape) and b.ndim > 0 and b.shape[0] > 1
                       for b in (self.lower, self.upper))  # fmt: skip

    def check_shape(self, shape: tuple[int, ...]) -> None:
        # Bounds broadcast against one row (the trailing shape shape[1:] of a row-indexed residual, or () for a
        # scalar), or against the whole residual: one bound per row (then only the full residual can be given).
        row, full = tuple(shape[1:]), tuple(shape)
        for name, b in (("lower", self.lower), ("upper", self.upper)):
            if isinstance(b, Tensor):
                fits = False
                for target in (row, full):
                    with contextlib.suppress(RuntimeError):
                        fits = fits or torch.broadcast_shapes(b.shape, target) == target
                if not fits:
                    raise ValueError(
                        f"Box {name} bound of shape {tuple(b.shape)} does not broadcast to a row of the residual "
                        f"(row shape {row}) nor to the residual (shape {full})"
                    )

    def __repr__(self) -> str:
        def fmt(b: float | Tensor) -> str:
            return repr(b) if isinstance(b, float) else f"tensor{tuple(b.shape)}"

        return f"Box(lower={fmt(self.lower)}, upper={fmt(self.upper)})"


class Enlarged(ConvexSet):
    r"""A set enlarged by a ball, row by row: :math:`\{c_r : \operatorname{dist}(c_r, \mathcal K) \le \rho_r\}`.

    The Minkowski sum :math:`\mathcal K \oplus B(\rho_r)` of each row, a closed convex set with

    .. math:: P(z) = P_{\mathcal K}(z) + \min\Bigl(1, \frac{\rho_r}{\lVert z - P_{\mathcal K}(z)\rVert}\Bigr)\,
              \bigl(z - P_{\mathcal K}(z)\bigr),

    the norm over a row's trailing dims (as :meth:`ConvexSet.violation`). It is how a level whose least violation
    is known becomes a *feasible* constraint: "violate no row by more than its share of the least violation"
    (:class:`lexalm.methods.shift.ShiftAware`). With :math:`\rho_r` the rows' optimal shifts exactly, the points of the
    level's solution set are those of the enlarged set (the least violation is reached nowhere else).

    Args:
        cone: :math:`\mathcal K`.
        radius: :math:`\rho_r \ge 0`, one per row (shape ``(R,)``).

    Example:
        >>> import torch
        >>> from lexalm import cones
        >>> cones.Enlarged(cones.Nonpositive(), torch.tensor([1.0, 1.0])).project(torch.tensor([3.0, -2.0])).tolist()
        [1.0, -2.0]
    """

    def __init__(self, cone: ConvexSet, radius: Tensor) -> None:
        self.cone, self.radius = cone, radius
        self.event_ndim = cone.event_ndim

    def project(self, z: Tensor) -> Tensor:
        p = self.cone.project(z)
        d = z - p
        n = row_norms(d) if d.ndim > 0 else d.abs()
        scale = torch.clamp(self.radius.to(z.dtype) / n.clamp_min(torch.finfo(z.dtype).tiny), max=1.0)
        return p + scale.reshape(scale.shape + (1,) * (d.ndim - scale.ndim)) * d

    def __repr__(self) -> str:
        return f"Enlarged({self.cone!r}, radius=tensor{tuple(self.radius.shape)})"
