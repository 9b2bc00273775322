r"""The pure tensor math of the (hierarchical) inexact augmented Lagrangian method.

No state and no host synchronization: these work under ``torch.func`` and
``torch.compile``. Shapes: a residual ``c`` and its multipliers ``lam`` have
shape ``(R, *row)`` (``R`` rows); ``gamma`` is a positive float or 0-d tensor.

With :math:`z = c - \lambda/\gamma` and :math:`d = z - P_{\mathcal K}(z)`
(for a cone :math:`d = P_{\mathcal K^\circ}(z)`), a block contributes to the
augmented Lagrangian (up to the constant :math:`-\lVert\lambda\rVert^2/(2\gamma)`,
see :func:`penalty_term`)

.. math::
    \frac{\gamma}{2}\,\lVert d\rVert^2 \quad(\text{sum})
    \qquad\text{or}\qquad
    \frac{\gamma}{2R}\,\lVert d\rVert^2 \quad(\text{mean}),

and the multiplier update of Algorithm 1 is :math:`\lambda^{+} = -\gamma\, d`.
Multipliers follow the paper's sign: :math:`\lambda \in -\mathcal K^\circ`
and the Lagrangian is :math:`f - \langle\lambda, c\rangle` (cvxpy, Cooper and
most texts report :math:`\mu = -\lambda`).
"""

from __future__ import annotations

import warnings
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from .cones import ConvexSet, row_norms

Reduction = Literal["uniform", "mean", "sum"]
"""A block's reduction (see :mod:`lexalm.weights`); the functions here take ``"mean"`` or ``"sum"``."""

__all__ = [
    "MultiplierStep",
    "Reduction",
    "displacement",
    "distance_term",
    "multiplier_step",
    "multiplier_update",
    "multipliers_from_shift",
    "penalized_displacement",
    "penalty_term",
    "row_norms",
    "shift_estimate",
]


def all_finite(t: Tensor) -> bool:
    """Whether every entry of ``t`` is finite (one host sync). A sum holds a NaN or an Inf if any entry is one, so a
    finite sum says so in one pass, with no mask (about 30 times faster than ``isfinite(t).all()`` on 320k floats);
    only a sum that is not finite (an entry is, or finite entries overflow it) is checked entry by entry.

    Example:
        >>> import torch
        >>> from lexalm.functional import all_finite
        >>> big = torch.tensor([3e38, 3e38])  # finite entries whose sum overflows: checked entry by entry
        >>> all_finite(torch.tensor([1.0, 2.0])), all_finite(big), all_finite(torch.tensor([1.0, float("nan")]))
        (True, True, False)
    """
    return bool(torch.isfinite(t.sum())) or bool(torch.isfinite(t).all())


def penalized_displacement(c: Tensor, lam: Tensor, gamma: float | Tensor, cone: ConvexSet) -> Tensor:
    r""":math:`d = z - P_{\mathcal K}(z)` at the shifted point :math:`z = c - \lambda/\gamma`: what the penalty squares.

    (:meth:`ConvexSet.displacement <lexalm.cones.ConvexSet.displacement>` is the same at :math:`\lambda = 0`.)

    Example:
        >>> import torch
        >>> from lexalm import cones, functional as F
        >>> F.penalized_displacement(torch.tensor([1.0]), torch.tensor([-2.0]), 2.0, cones.Nonpositive()).tolist()
        [2.0]
    """
    return cone.displacement(c - lam / gamma)


def displacement(c: Tensor, lam: Tensor, gamma: float | Tensor, cone: ConvexSet) -> Tensor:
    """Deprecated name of :func:`penalized_displacement`."""
    warnings.warn("lexalm.functional.displacement is now penalized_displacement", DeprecationWarning, stacklevel=2)
    return penalized_displacement(c, lam, gamma, cone)


def penalty_term(
    c: Tensor, lam: Tensor, gamma: float | Tensor, cone: ConvexSet, reduction: Reduction = "sum"
) -> Tensor:
    r"""A block's augmented-Lagrangian term, summed or averaged over rows.

    .. math::
        \frac{\gamma}{2}\lVert d\rVert^2 - \frac{1}{2\gamma}\lVert\lambda\rVert^2
        = \frac{\gamma}{2}\lVert c - p\rVert^2 - \langle\lambda, c - p\rangle,
        \qquad p = P_{\mathcal K}(z),\; d = z - p,\; z = c - \lambda/\gamma.

    The paper drops the constant :math:`-\lVert\lambda\rVert^2/(2\gamma)`; it does not
    change the gradient :math:`\gamma d\,\partial c`, but keeping it makes the value
    meaningful (at a feasible point with :math:`\lambda` optimal it is
    :math:`-\langle\lambda, c\rangle`, the ordinary Lagrangian term) and, written as
    on the right, free of the cancellation of two terms of size
    :math:`\lVert\lambda\rVert^2/\gamma` that grow without bound on an infeasible
    level: line searches (LBFGS) keep their precision on long runs.
    ``"mean"`` divides by the number of rows ``R`` (zero rows give 0): on the
    full residual of ``N`` rows that is the ``"sum"`` term with
    :math:`\gamma/N` and :math:`\lambda/N`, so the multiplier update is the
    same formula.

    Args:
        c: Residual rows, shape ``(R, *row)``.
        lam: Their multipliers, same shape.
        gamma: The block's penalty :math:`\gamma > 0`.
        cone: The block's cone or set.
        reduction: ``"sum"`` (the paper's formula) or ``"mean"``.

    Returns:
        A 0-d tensor, differentiable in ``c``.

    Example:
        >>> import torch
        >>> from lexalm import cones, functional as F
        >>> c, lam = torch.tensor([1.0, -2.0]), torch.tensor([-1.0, 0.0])
        >>> float(F.penalty_term(c, lam, 2.0, cones.Nonpositive()))  # (2/2) 1.5^2 - 1/(2*2)
        2.0
    """
    r = c - cone.project(c - lam / gamma)
    value = 0.5 * gamma * r.square().sum() - (lam * r).sum()
    if reduction == "mean":
        value = value / max(c.shape[0], 1)
    return value


def distance_term(c: Tensor, weight: float | Tensor, cone: ConvexSet, reduction: Reduction = "sum") -> Tensor:
    r"""The squared distance to the set, :math:`\frac{w}{2}\lVert c - P_{\mathcal K}(c)\rVert^2`, summed or averaged.

    The objective of a stage of :class:`lexalm.StagedALM`: its minimizers share one
    shift :math:`c - P_{\mathcal K}(c)`, the closest-feasible one. It is
    :func:`penalty_term` at :math:`\lambda = 0`, :math:`\gamma = w`.

    Example:
        >>> import torch
        >>> from lexalm import cones, functional as F
        >>> float(F.distance_term(torch.tensor([3.0, -1.0]), 2.0, cones.Nonpositive()))  # (2/2) 3^2
        9.0
    """
    value = 0.5 * weight * cone.displacement(c).square().sum()
    if reduction == "mean":
        value = value / max(c.shape[0], 1)
    return value


def multiplier_update(c: Tensor, lam: Tensor, gamma: float | Tensor, cone: ConvexSet) -> Tensor:
    r"""Algorithm 1's multiplier line.

    :math:`\lambda^{+} = -\gamma\,(z - P_{\mathcal K}(z))` with :math:`z = c - \lambda/\gamma`.

    Example:
        >>> import torch
        >>> from lexalm import cones, functional as F
        >>> F.multiplier_update(torch.tensor([1.0, -3.0]), torch.zeros(2), 2.0, cones.Nonpositive()).tolist()
        [-2.0, -0.0]
    """
    return -gamma * penalized_displacement(c, lam, gamma, cone)


def shift_estimate(c: Tensor, lam: Tensor, gamma: float | Tensor, cone: ConvexSet) -> Tensor:
    r"""The closest-feasible shift estimate :math:`c - P_{\mathcal K}(z) = -(\lambda^{+} - \lambda)/\gamma`.

    On an infeasible level it converges to the level's (weighted)
    closest-feasible shift :math:`s` (:math:`c - s \in \mathcal K`); on a
    feasible level it tends to 0 even while the multipliers grow, since there
    the increment scales with the penalty of the lower level that pushes, not
    with the level's own. Computed as :math:`c - P_{\mathcal K}(z)`, not from
    the multiplier difference, which cancels catastrophically once
    :math:`\lambda/\gamma` is large (long runs, float32).

    Example:
        >>> import torch
        >>> from lexalm import cones, functional as F
        >>> F.shift_estimate(torch.tensor([1.0, -2.0]), torch.tensor([-1.0, 0.0]), 2.0, cones.Nonpositive()).tolist()
        [1.0, 0.0]
    """
    return c - cone.project(c - lam / gamma)


def multipliers_from_shift(lam: Tensor, shift: Tensor, gamma: float | Tensor) -> Tensor:
    r"""The multipliers an outer update gives, from the shift estimate it reads: :math:`\lambda^{+} = \lambda -
    \gamma\hat s` (:func:`shift_estimate`'s identity, :math:`\hat s = -(\lambda^{+}-\lambda)/\gamma`). Given an
    average of a row's estimates, the multipliers of that average.

    Example:
        >>> import torch
        >>> from lexalm import cones, functional as F
        >>> c, lam = torch.tensor([1.0, -2.0]), torch.tensor([-1.0, 0.0])
        >>> F.multipliers_from_shift(lam, F.shift_estimate(c, lam, 2.0, cones.Nonpositive()), 2.0).tolist()
        [-3.0, 0.0]
    """
    return lam - gamma * shift


class MultiplierStep(NamedTuple):
    r"""An outer update's two per-row results (:func:`multiplier_step`): ``multipliers``, :math:`\lambda^{+}`
    (:func:`multiplier_update`'s), and ``shift``, :math:`c - P_{\mathcal K}(z)` (:func:`shift_estimate`'s)."""

    multipliers: Tensor
    shift: Tensor


def multiplier_step(c: Tensor, lam: Tensor, gamma: float | Tensor, cone: ConvexSet) -> MultiplierStep:
    r""":func:`multiplier_update` and :func:`shift_estimate` at once, from one shifted point
    :math:`z = c - \lambda/\gamma` computed once: the same values, bit for bit, in fewer passes over the rows.

    Example:
        >>> import torch
        >>> from lexalm import cones, functional as F
        >>> step = F.multiplier_step(torch.tensor([1.0, -2.0]), torch.tensor([-1.0, 0.0]), 2.0, cones.Nonpositive())
        >>> step.multipliers.tolist(), step.shift.tolist()
        ([-3.0, -0.0], [1.0, 0.0])
    """
    z = (lam / gamma).neg_().add_(c)  # c - lam/gamma, bit for bit, in one new tensor
    return MultiplierStep(-gamma * cone.displacement(z), c - cone.project(z))
