"""Test problems with known lexicographic answers, and an exact-inner-solve ALM driver.

The reference cases are copied here (the repo tests without ../shared). Each
case: objective 0.5 * ||x - c||^2, levels from the highest priority down, all
in the sum form of the augmented Lagrangian (``reduction="sum"``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones
from lexalm.cones import ConvexSet

Fn = Callable[[Tensor], Tensor]


@dataclass
class Block:
    level: int
    cone: ConvexSet
    fn: Fn  # x -> residual (1-D or (1+d,) for SOC)
    shape: tuple[int, ...]


@dataclass
class Case:
    name: str
    c: list[float]
    blocks: list[Block]
    answer: list[float]
    residuals: list[float]  # optimal violation per level
    flat: list[float] | None = None
    extra: dict = field(default_factory=dict)

    @property
    def num_levels(self) -> int:
        return 1 + max(b.level for b in self.blocks)


def lin(rows: Sequence[Sequence[float]], rhs: Sequence[float]) -> Fn:
    """x -> A x - b."""

    def fn(x: Tensor) -> Tensor:
        A = torch.tensor(rows, dtype=x.dtype)
        return A @ x - torch.tensor(rhs, dtype=x.dtype)

    fn.A, fn.b = rows, rhs  # type: ignore[attr-defined]
    return fn


NP, NN, Z = cones.Nonpositive(), cones.Nonnegative(), cones.Zero()

CASES = [
    Case(
        "1",
        [5.0],
        [
            Block(0, NP, lin([[1]], [1]), (1,)),
            Block(1, NN, lin([[1]], [2]), (1,)),
            Block(2, NP, lin([[1]], [0.5]), (1,)),
        ],
        [1.0],
        [0, 1, 0.5],
    ),
    Case(
        "2",
        [0.3, -0.7, 2.0],
        [Block(0, NN, lin([[1, 2, -1]], [3]), (1,)), Block(1, NP, lin([[1, 2, -1]], [-1]), (1,))],
        [1.3166666666666667, 1.3333333333333333, 0.9833333333333333],
        [0, 4],
    ),
    Case(
        "3",
        [0.0, 0.0, 7.0],
        [Block(0, Z, lin([[1, 1, 0]], [2]), (1,)), Block(1, Z, lin([[1, 0, 0], [0, 1, 0]], [3, 3]), (2,))],
        [1.0, 1.0, 7.0],
        [0, 2 * math.sqrt(2)],
    ),
    Case(
        "4",
        [-2.0, 0.0],
        [
            Block(0, NP, lambda x: (x.norm() - 1).reshape(1), (1,)),
            Block(1, NP, lambda x: ((x - torch.tensor([3.0, 4.0], dtype=x.dtype)).norm() - 0.5).reshape(1), (1,)),
        ],
        [0.6, 0.8],
        [0, 3.5],
    ),
    Case(
        "5",
        [5.0, 5.0, 7.0],
        [
            Block(0, NP, lin([[1, 0, 0]], [0]), (1,)),
            Block(1, NP, lin([[-1, 0, 0], [0, 1, 0]], [-1, 0]), (2,)),
            Block(2, NN, lin([[1, 1, 0]], [3]), (1,)),
        ],
        [0.0, 0.0, 7.0],
        [0, 1, 3],
    ),
    Case(
        "6",
        [1.0, 0.0],
        [
            Block(0, Z, lin([[1, 1]], [1]), (1,)),
            Block(0, NN, lin([[1, 0], [0, 1]], [0, 0]), (2,)),
            Block(1, NN, lin([[1, 0], [0, 1]], [0.6, 0.6]), (2,)),
        ],
        [0.5, 0.5],
        [0, 0.1 * math.sqrt(2)],
    ),
    Case(
        "7",
        [1.0, 2.0, 3.0],
        [Block(0, NN, lin([[1, 1, 0]], [2]), (1,)), Block(1, NP, lin([[1, 1, 0], [0, 0, 1]], [0, -1]), (2,))],
        [0.5, 1.5, -1.0],
        [0, 2],
        flat=[0.0, 1.0, -1.0],
    ),
]
CASE = {c.name: c for c in CASES}


def soc_ball_case() -> Case:
    """Case 4 with its balls written as second-order cones (t, x - p) with t = rho.

    The SOC violation of (rho, y) with ||y|| = r > rho is (r - rho)/sqrt(2), so
    the level-1 residual is 3.5/sqrt(2); the answer is unchanged, (0.6, 0.8).
    """
    soc = cones.SecondOrder()

    def ball(p: Sequence[float], rho: float) -> Fn:
        def fn(x: Tensor) -> Tensor:
            return torch.cat([torch.tensor([rho], dtype=x.dtype), x - torch.tensor(p, dtype=x.dtype)])

        return fn

    return Case(
        "4-soc",
        [-2.0, 0.0],
        [Block(0, soc, ball([0, 0], 1.0), (3,)), Block(1, soc, ball([3, 4], 0.5), (3,))],
        [0.6, 0.8],
        [0, 3.5 / math.sqrt(2)],
    )


def make_alm(
    case: Case,
    x: Tensor,
    schedules: Sequence[Callable[[int], float]] | None,
    flat: bool = False,
    optimizer: torch.optim.Optimizer | None = None,
    reduction: str = "sum",
) -> HierarchicalALM:
    opt = optimizer or torch.optim.LBFGS(
        [x],
        lr=1,
        max_iter=1000,
        tolerance_grad=1e-13,
        tolerance_change=1e-16,
        history_size=20,
        line_search_fn="strong_wolfe",
    )
    blocks = [
        ConstraintBlock(
            f"b{k}",
            b.cone,
            priority=0 if flat else b.level,
            penalty=None if schedules is None else schedules[0 if flat else b.level],
            shape=b.shape,
            reduction=reduction,
            dtype=x.dtype,
        )
        for k, b in enumerate(case.blocks)
    ]
    return HierarchicalALM(opt, blocks, check_schedules=False, method=IALM())


def residuals(case: Case, x: Tensor) -> dict[str, Tensor]:
    return {f"b{k}": b.fn(x) for k, b in enumerate(case.blocks)}


def objective(case: Case, x: Tensor) -> Tensor:
    return 0.5 * (x - torch.tensor(case.c, dtype=x.dtype)).square().sum()


def run_alm(
    case: Case,
    schedules: Sequence[Callable[[int], float]] | None,
    outer: int,
    flat: bool = False,
    reduction: str = "sum",
    dtype: torch.dtype = torch.float64,
    rounding: float = 0.0,
) -> tuple[HierarchicalALM, list[Tensor]]:
    """Algorithm 1 with (near) exact inner solves by LBFGS (``rounding``: see :func:`inner_solve`); returns the ALM
    and x after each outer iteration."""
    x = torch.tensor(case.c, dtype=dtype).requires_grad_(True)
    alm = make_alm(case, x, schedules, flat=flat, reduction=reduction)
    return alm, iterate(alm, case, x, outer, functools.partial(inner_solve, rounding=rounding))


def iterate(alm: HierarchicalALM, case: Case, x: Tensor, outer: int, solve: Callable) -> list[Tensor]:
    """``outer`` outer iterations: ``solve(alm, case, x)`` in place, then the multiplier update; x after each."""
    xs = []
    for _ in range(outer):
        solve(alm, case, x)
        alm.update_multipliers(residuals(case, x.detach()))
        xs.append(x.detach().clone())
    return xs


def inner_solve(alm: HierarchicalALM, case: Case, x: Tensor, rounds: int = 3, rounding: float = 0.0) -> None:
    """LBFGS to the gradient tolerance; with ``rounding > 0``, once a penalty reaches 1e6, also stopped when the loss
    changes by less than that part of its value (there float64 rounding stalls the line search short of the
    gradient tolerance, and an outer iteration would take thousands of evaluations)."""
    if rounding > 0 and max(alm.penalty(b.name) for b in alm.blocks) >= 1e6:
        with torch.no_grad():
            scale = abs(float(alm.lagrangian(objective(case, x), residuals(case, x))))
        for group in alm.optimizer.param_groups:
            group["tolerance_change"] = max(1e-16, rounding * scale)

    def closure() -> Tensor:
        alm.zero_grad()
        loss = alm.lagrangian(objective(case, x), residuals(case, x))
        loss.backward()
        return loss

    for _ in range(rounds):  # LBFGS restarts help on piecewise quadratics
        alm.step(closure)
        if x.grad is not None and float(x.grad.abs().max()) < 1e-11:
            break


def qp_levels(case: Case, flat: bool = False) -> list:
    """The case's levels as :class:`exact.QPLevel` (linear cases only), for cvxpy."""
    import numpy as np
    from exact import QPLevel

    out = []
    for k in range(case.num_levels):
        A, b, G, h = [], [], [], []
        for blk in case.blocks:
            if blk.level != k and not flat:
                continue
            rows, rhs = np.array(blk.fn.A, float), np.array(blk.fn.b, float)
            if isinstance(blk.cone, cones.Zero):
                A.append(rows), b.append(rhs)
            elif isinstance(blk.cone, cones.Nonpositive):
                G.append(rows), h.append(rhs)
            else:  # Nonnegative: -(A x - b) <= 0
                G.append(-rows), h.append(-rhs)
        n = len(case.c)
        cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)  # noqa: E731
        out.append(QPLevel(cat(A, (0, n)), cat(b, (0,)), cat(G, (0, n)), cat(h, (0,))))
        if flat:
            break
    return out


def random_case(seed: int, num_levels: int, n: int = 6) -> Case:
    """A seeded random QP with conflicting levels (equalities and inequalities), exact answers by cvxpy."""
    import numpy as np
    from exact import lexicographic, random_levels

    rng = np.random.default_rng(seed)
    levels = random_levels(rng, n, num_levels)
    c = rng.normal(size=n)
    blocks = []
    for k, lv in enumerate(levels):
        blocks.append(Block(k, cones.Zero(), lin(lv.A.tolist(), lv.b.tolist()), (lv.b.size,)))
        blocks.append(Block(k, cones.Nonpositive(), lin(lv.G.tolist(), lv.h.tolist()), (lv.h.size,)))
    x, viol = lexicographic(c, levels)
    xf, _ = lexicographic(c, levels, flat=True)
    return Case(f"qp{num_levels}-{seed}", c.tolist(), blocks, x.tolist(), viol, flat=xf.tolist())


def newton_solve(alm: HierarchicalALM, case: Case, x: Tensor, iters: int = 80) -> None:
    """An exact inner solve for small problems: damped (semismooth) Newton on the Lagrangian as a function of x.

    Minimum-norm steps (the pseudo-inverse, from an eigendecomposition) where the Hessian is singular, as on an
    objective-free stage of :class:`lexalm.StagedALM`; Armijo backtracking. Not ``torch.linalg.lstsq``: its default
    CPU driver (MKL's gelsy) gives [[1, 1, 0], [1, 1, 0], [0, 0, 1]] rank 1 on some calls and rank 2 on others
    (measured: both within 200 identical calls), and rank 1 drops its third direction: that stalled case 7's
    level-1 stage on CI. Stops when the gradient's largest entry is below 1e-12 (round-off of float64 at penalties
    of 1e3), or below 1e-14 times the largest multiplier if that is more (StagedALM's pin makes them large), when
    the Newton decrement is below 1e-24, or when the line search finds no decrease; a step whose value does not
    pass Armijo's test is taken if it lowers the gradient's norm (at large multipliers the value's round-off hides
    the decrease).
    """
    from torch.func import grad, hessian

    def f(v: Tensor) -> Tensor:
        return alm.lagrangian(objective(case, v), residuals(case, v))

    v = x.detach().clone()
    scale = max(
        [1.0, *(float(alm.multipliers(b.name).abs().max()) for b in alm.blocks if b.shape and math.prod(b.shape))]
    )
    for _ in range(iters):
        g = grad(f)(v)
        if float(g.abs().max()) < max(1e-12, 1e-14 * scale):  # and the round-off of multipliers of that size
            break
        step = -torch.linalg.pinv(hessian(f)(v), hermitian=True) @ g  # eigh-based: see the docstring
        slope = float(g @ step)
        if not slope < 0:
            step, slope = -g, -float(g @ g)
        if -slope < 1e-24:  # the Newton decrement: nothing left to gain in float64
            break
        t, f0, g0 = 1.0, float(f(v)), float(g.norm())
        while t > 1e-12 and float(f(v + t * step)) > f0 + 1e-4 * t * slope + 1e-15 * abs(f0):
            if float(grad(f)(v + t * step).norm()) <= (1 - 1e-4 * t) * g0:  # the value's round-off hides a decrease
                break
            t *= 0.5
        if t <= 1e-12:
            break
        v = v + t * step
    with torch.no_grad():
        x.copy_(v)
    x.grad = grad(f)(v).detach()  # as a torch optimizer leaves it: the gradient at the point returned


def run_staged(case: Case, outer: int, **kwargs) -> tuple[HierarchicalALM, list[Tensor]]:
    """:class:`lexalm.StagedALM` with exact (Newton) inner solves, float64; x after each outer iteration."""
    from lexalm import StagedALM

    return run_exact(case, outer, StagedALM, **kwargs)


def run_exact(
    case: Case, outer: int, alm_class: type = HierarchicalALM, reports: list | None = None, **kwargs
) -> tuple[HierarchicalALM, list[Tensor]]:
    """``alm_class`` (lexalm's defaults: a bare HierarchicalALM) with exact (Newton) inner solves, float64, the sum
    form, no penalty given; x after each outer iteration (and, into ``reports``, the report after each)."""
    x = torch.tensor(case.c, dtype=torch.float64).requires_grad_(True)
    blocks = [
        ConstraintBlock(f"b{k}", b.cone, priority=b.level, shape=b.shape, reduction="sum", dtype=torch.float64)
        for k, b in enumerate(case.blocks)
    ]
    alm = alm_class(torch.optim.SGD([x], lr=0.0), blocks, **kwargs)

    xs = []
    for _ in range(outer):
        newton_solve(alm, case, x)
        alm.update_multipliers(residuals(case, x.detach()))
        xs.append(x.detach().clone())
        if reports is not None:
            reports.append(alm.report())
    return alm, xs


def scaled(case: Case, s: float) -> Case:
    """The case with every residual times ``s`` (the same sets for cones; the same answer)."""
    blocks = [Block(b.level, b.cone, (lambda fn: lambda x: s * fn(x))(b.fn), b.shape) for b in case.blocks]
    return Case(f"{case.name}x{s:g}", case.c, blocks, case.answer, [s * r for r in case.residuals], case.flat)


def errors(case: Case, xs: Sequence[Tensor]) -> list[float]:
    """Each iterate's distance to the case's exact answer."""
    answer = torch.tensor(case.answer, dtype=torch.float64)
    return [float((x - answer).norm()) for x in xs]


def reached(errors: Sequence[float], tol: float) -> int | None:
    """The first outer iteration (1-based) from which every error is at most ``tol``; None if the last is above."""
    if not errors or errors[-1] > tol:
        return None
    above = [i for i, e in enumerate(errors) if e > tol]
    return above[-1] + 2 if above else 1


def interval_run(T: float, outer: int, schedules=None, c: float | None = None, dtype=torch.float64):
    """x <= 0 at priority 0 over x >= T at priority 1, objective (x - c)^2 / 2 (c = T/2 by default), sum form.

    The inner problem is solved exactly: the augmented Lagrangian is a convex piecewise quadratic in x, so its
    minimizer is the stationary point of one of its four pieces, the one of least value. Returns the ALM and its
    report after every outer iteration.
    """
    c = T / 2 if c is None else c
    x = torch.zeros(1, dtype=dtype, requires_grad=True)
    pen = [None, None] if schedules is None else list(schedules)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("high", cones.Nonpositive(), priority=0, shape=(1,), reduction="sum", dtype=dtype, penalty=pen[0]),
        ConstraintBlock("low", cones.Nonnegative(), priority=1, shape=(1,), reduction="sum", dtype=dtype, penalty=pen[1]),
    ], check_schedules=False, method=IALM())  # fmt: skip
    reports = []
    for _ in range(outer):
        g0, g1 = alm.penalty("high"), alm.penalty("low")
        t0 = float(alm.multipliers("high")) / g0  # the high piece is active where x - lam0/g0 > 0
        t1 = T + float(alm.multipliers("low")) / g1  # the low piece where x - T - lam1/g1 < 0

        def value(v, g0=g0, g1=g1, t0=t0, t1=t1):
            return 0.5 * (v - c) ** 2 + 0.5 * g0 * max(v - t0, 0) ** 2 + 0.5 * g1 * min(v - t1, 0) ** 2

        xv = min(((c + a * g0 * t0 + b * g1 * t1) / (1 + a * g0 + b * g1) for a in (0, 1) for b in (0, 1)), key=value)
        alm.update_multipliers({"high": torch.tensor([xv], dtype=dtype), "low": torch.tensor([xv - T], dtype=dtype)})
        reports.append(alm.report())
    return alm, reports


def exact_1d(levels, objective, outer: int = 30) -> list[list[str]]:
    """x in R (float64) under ``levels`` [(cone, offset)] (residual x - offset, priority = position), objective
    ``objective(x)``, lexalm's defaults, LBFGS to convergence at every outer iteration; per level, its status
    after each update."""
    x = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    blocks = [ConstraintBlock(f"l{k}", cone, priority=k, shape=(1,), dtype=torch.float64)
              for k, (cone, _) in enumerate(levels)]  # fmt: skip
    opt = torch.optim.LBFGS([x], lr=1, max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14, history_size=20,
                            line_search_fn="strong_wolfe")  # fmt: skip
    alm = HierarchicalALM(opt, blocks, method=IALM())

    def res():
        return {f"l{k}": x - offset for k, (_, offset) in enumerate(levels)}

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(objective(x), res())
        loss.backward()
        return loss

    statuses = []
    for _ in range(outer):
        alm.step(closure)
        with torch.no_grad():
            alm.update_multipliers(res())
        statuses.append([lv.status for lv in alm.report().levels])
    return [list(s) for s in zip(*statuses, strict=True)]


def touching_case(seed: int, soc: bool = False, n: int = 4, k: int = 2) -> Case:
    """A seeded random infeasible level that touches a curved feasible level above it at one point.

    Level 0: ``||M x - a|| <= r`` (an elliptic cylinder in R^n, ``M`` k x n), as ``||M x - a|| - r <= 0`` or, with
    ``soc``, as the second-order cone ``(r, M x - a)``; level 1: two rows ``V M x <= h``, the first one's
    half-space missing the cylinder by 0.3 to 1. The shifted level-1 set meets the cylinder only where
    ``M x = y*`` (a tangency in ``y = M x``: the shifted problem has no multiplier), the objective
    ``0.5||x - c||^2`` picks the point along the other ``n - k`` directions. Exact answer: :func:`exact.touching`.
    """
    import numpy as np
    from exact import touching

    rng = np.random.default_rng(seed)
    M, a, r = rng.normal(size=(k, n)), rng.normal(size=k), float(rng.uniform(0.5, 1.5))
    V = rng.normal(size=(2, k))
    h = np.array([V[0] @ a - r * np.linalg.norm(V[0]) - rng.uniform(0.3, 1.0),
                  V[1] @ a + rng.uniform(-0.5, 0.5) * r * np.linalg.norm(V[1])])  # fmt: skip
    c = rng.normal(size=n)
    x, violation, _ = touching(M, a, r, V, h, c)
    Mt, at = torch.tensor(M), torch.tensor(a)

    def ball(x: Tensor) -> Tensor:
        y = Mt.to(x.dtype) @ x - at.to(x.dtype)
        return torch.cat([torch.tensor([r], dtype=x.dtype), y]) if soc else (y.norm() - r).reshape(1)

    top = Block(0, cones.SecondOrder() if soc else NP, ball, (k + 1,) if soc else (1,))
    low = Block(1, NP, lin((V @ M).tolist(), h.tolist()), (2,))
    return Case(f"touch{'-soc' if soc else ''}-{seed}", c.tolist(), [top, low], x.tolist(), [0.0, violation])


# a 7-joint arm (standard Denavit-Hartenberg a, d, alpha; the Franka Panda's lengths), for differential IK stacks
ARM = [(0.0, 0.333, -math.pi / 2), (0.0, 0.0, math.pi / 2), (0.0825, 0.316, math.pi / 2), (-0.0825, 0.0, -math.pi / 2),
       (0.0, 0.384, math.pi / 2), (0.088, 0.0, math.pi / 2), (0.0, 0.107, 0.0)]  # fmt: skip


def arm_jacobian(q):
    """The 6 x 7 geometric Jacobian (linear velocity of the flange, then angular) of :data:`ARM` at joints ``q``."""
    import numpy as np

    T, origins, axes = np.eye(4), [np.zeros(3)], [np.array([0.0, 0.0, 1.0])]
    for (a, d, alpha), theta in zip(ARM, q, strict=True):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        T = T @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        )
        origins.append(T[:3, 3].copy())
        axes.append(T[:3, 2].copy())
    return np.vstack([np.stack([np.cross(z, origins[-1] - o) for z, o in zip(axes[:7], origins[:7])], axis=1),
                      np.stack(axes[:7], axis=1)])  # fmt: skip


def ik_stack(seed: int):
    """The data of :func:`ik_case`: the task's Jacobian ``J`` and target ``v``, the joint limits as ``G dq <= h``
    (upper rows first) and the posture target."""
    import numpy as np

    rng = np.random.default_rng(seed)
    q = rng.uniform(-2, 2, 7)
    J = arm_jacobian(q)
    hi, lo = np.minimum(0.5, 2.5 - q), np.maximum(-0.5, -2.5 - q)
    v = rng.normal(size=6) * rng.uniform(0.02, 0.3)
    posture = 0.5 * (rng.uniform(-1, 1, 7) - q)
    return J, v, np.vstack([np.eye(7), -np.eye(7)]), np.concatenate([hi, -lo]), posture


def ik_case(seed: int) -> Case:
    """A seeded differential-IK stack of :data:`ARM`: joint limits | a 6-D flange velocity task | a posture task.

    Joints ``q`` uniform in [-2, 2]; the step ``dq`` within ``|dq| <= 0.5`` and ``|q + dq| <= 2.5`` (14 rows,
    priority 0); the task ``J dq = v`` (``v`` Gaussian, scaled by 0.02-0.3: sometimes within reach of the limits,
    sometimes not) at priority 1; the posture ``dq = (q0 - q)/2`` (7 rows, ``q0`` uniform in [-1, 1]: infeasible
    under the task) at priority 2; objective ``0.5||dq||^2``. Exact answer: :func:`exact.lexicographic`.
    """
    import numpy as np
    from exact import QPLevel, lexicographic

    J, v, G, h, posture = ik_stack(seed)
    none = (np.zeros((0, 7)), np.zeros(0))
    levels = [QPLevel(*none, G, h), QPLevel(J, v, *none), QPLevel(np.eye(7), posture, *none)]
    x, violation = lexicographic(np.zeros(7), levels)
    blocks = [Block(0, NP, lin(G.tolist(), h.tolist()), (14,)), Block(1, Z, lin(J.tolist(), v.tolist()), (6,)),
              Block(2, Z, lin(np.eye(7).tolist(), posture.tolist()), (7,))]  # fmt: skip
    return Case(f"ik-{seed}", [0.0] * 7, blocks, x.tolist(), violation)


def ik_conditioning(seed: int) -> tuple[float, list[float]] | None:
    r"""How fast leaving the lexicographic point of the levels above the posture costs violation of them: the
    :math:`\sigma` of a posture stage's rate :math:`w/(w+\gamma\sigma^2)`, with one-sided rows counted one way.

    At the exact answer :math:`x^*` with active limit rows :math:`A`, :math:`\sigma = \min_{\|u\|=1}
    \|(J u,\ (G_A u)_+)\|`: a limit row that ``u`` leaves (:math:`G_i u \le 0`) costs nothing, so this can be far
    below the smallest singular value of the stacked active rows. Enumerated here over the sets of rows left (the
    smallest singular vector of the rows kept, where it leaves the others): an upper bound on the minimum, and the
    direction returned costs at most that much. ``None`` where the levels above leave more than a point (a zero
    value: the posture level then picks within a face, and its own rows condition the stage).
    """
    import itertools

    import numpy as np

    J, _, G, h, _ = ik_stack(seed)
    x = np.array(ik_case(seed).answer)
    active = np.flatnonzero(np.abs(G @ x - h) < 1e-7)
    best: tuple[float, np.ndarray] | None = None
    for k in range(len(active) + 1):
        for left in itertools.combinations(active, k):
            kept = np.vstack([J, G[[i for i in active if i not in left]]])
            _, s, vt = np.linalg.svd(kept)
            value = s[-1] if kept.shape[0] >= kept.shape[1] else 0.0
            for u in (vt[-1], -vt[-1]):
                if all(G[i] @ u <= 1e-12 for i in left) and (best is None or value < best[0]):
                    best = (float(value), u)
    assert best is not None  # (leaving no row is always allowed)
    return None if best[0] < 1e-10 else (best[0], best[1].tolist())


if __name__ == "__main__":  # python tests/problems.py: the conditioning of the IK stacks (benchmarks/README.md)
    import warnings

    warnings.simplefilter("ignore")  # (cvxpy's accuracy notes)
    for seed in range(20):
        found = ik_conditioning(seed)
        print(f"ik-{seed}: sigma {'- (a face for the posture)' if found is None else f'{found[0]:.3g}'}")
