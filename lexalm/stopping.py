r"""When to end an inner loop: a gradient-norm test against an error schedule that satisfies Hypothesis 1.

Algorithm 1 asks for an inner solution within :math:`\varepsilon_i` of the Lagrangian's
minimum value, with errors that fall fast enough (Hypothesis 1 of the paper; with
constant penalties :math:`\varepsilon_i = 1/((i+1)\ln(i+1))^2` satisfies every item, and the
``+2`` below keeps the first terms finite). The value gap is not observable, but for a
Lagrangian that is :math:`\mu`-strongly convex in the parameters

.. math:: L(u) - \min L \le \frac{\lVert\nabla L(u)\rVert^2}{2\mu},

so :math:`\lVert\nabla L\rVert^2 \le 2\mu\,\varepsilon_i` certifies the inner tolerance. For a
network the bound is a heuristic (there is no :math:`\mu`); the test still says when the
gradient has fallen to the scale the schedule asks for, which is what decides how close
any penalty schedule can get with Adam or SGD.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import Tensor

from ._checks import nonnegative_int, positive_finite

__all__ = ["InnerStop", "grad_sq_norm", "inner_tolerance"]


def inner_tolerance(i: int, scale: float = 1.0) -> float:
    r""":math:`\varepsilon_i = \text{scale} / \bigl((i+1)\ln(i+2)\bigr)^2`: summable, faster than :math:`1/i^2`.

    Example:
        >>> from lexalm.stopping import inner_tolerance
        >>> round(inner_tolerance(0), 4), round(inner_tolerance(9), 6)
        (2.0814, 0.001739)
    """
    try:
        i = nonnegative_int(i, "the outer iteration")
    except TypeError as err:
        raise ValueError(str(err)) from None
    return scale / ((i + 1) * math.log(i + 2)) ** 2


def grad_sq_norm(params: Iterable[Tensor]) -> Tensor:
    """:math:`\\sum_p \\lVert \\nabla p\\rVert^2` over parameters with a gradient, as a 0-d tensor (no host sync).

    Example:
        >>> import torch
        >>> from lexalm.stopping import grad_sq_norm
        >>> p = torch.zeros(2, requires_grad=True); (3 * p[0] + 4 * p[1]).backward()
        >>> float(grad_sq_norm([p]))
        25.0
    """
    total = torch.zeros(())
    for p in params:
        if p.grad is not None:
            g = p.grad.detach()
            g = g.float() if g.dtype in (torch.float16, torch.bfloat16) else g  # no overflow in half precision
            total = total.to(g.device) + g.square().sum()
    return total


class InnerStop:
    r"""Whether the inner loop of outer iteration ``i`` may end: :math:`\lVert\nabla L\rVert^2\le 2\mu\varepsilon_i`.

    Call it after ``backward()``; it reads the gradients of ``params`` (one host sync per call,
    so test every few steps on a GPU).

    Args:
        params: The parameters the inner loop optimizes.
        strong_convexity: :math:`\mu` (a guess for a network; exact for a QP's smallest curvature).
        scale: The error schedule's scale (see :func:`inner_tolerance`).

    Example:
        >>> import torch
        >>> from lexalm.stopping import InnerStop
        >>> x = torch.tensor([1.0], requires_grad=True)
        >>> done = InnerStop([x], strong_convexity=1.0, scale=1e-2)
        >>> (0.5 * x.square()).sum().backward()        # gradient 1: far from done
        >>> done(0)
        False
        >>> _ = x.grad.fill_(1e-3)                     # gradient 1e-3: 1e-6 <= 2 * 0.0208
        >>> done(0)
        True
    """

    def __init__(self, params: Iterable[Tensor], strong_convexity: float = 1.0, scale: float = 1.0) -> None:
        self.params = list(params)
        self.mu = positive_finite(strong_convexity, "strong_convexity")
        self.scale = positive_finite(scale, "scale")

    def __call__(self, i: int) -> bool:
        return bool(grad_sq_norm(self.params) <= 2 * self.mu * inner_tolerance(i, self.scale))
