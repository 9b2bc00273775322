"""Exact lexicographic answers of convex QPs by cvxpy, level by level with frozen optimal shifts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class QPLevel:
    """Equalities A x = b and inequalities G x <= h, as residuals A x - b in {0}, G x - h <= 0."""

    A: np.ndarray
    b: np.ndarray
    G: np.ndarray
    h: np.ndarray


SOLVER = {"solver": "CLARABEL", "tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "max_iter": 500}


def lexicographic(c: np.ndarray, levels: list[QPLevel], flat: bool = False) -> tuple[np.ndarray, list[float]]:
    """Solve min 0.5||x - c||^2 over the lexicographic closest-feasible set.

    For each level k (highest first): minimize ||s_k||^2 with C_k(x) - s_k in K_k,
    each higher level held at its optimal shift; then the objective with every
    shift frozen. ``flat=True`` treats all levels as one (sum of squares).
    Returns x and the optimal violation per level.
    """
    import cvxpy as cp

    if flat:
        levels = [QPLevel(*(np.concatenate([getattr(lv, f) for lv in levels]) for f in "AbGh"))]
    n = c.size
    x = cp.Variable(n)
    frozen: list = []
    viol = []
    for lv in levels:
        se, si = cp.Variable(max(lv.b.size, 1)), cp.Variable(max(lv.h.size, 1))
        cons = list(frozen)
        if lv.b.size:
            cons.append(lv.A @ x - lv.b == se)
        if lv.h.size:
            cons.append(lv.G @ x - lv.h <= si)
        size = (cp.sum_squares(se) if lv.b.size else 0) + (cp.sum_squares(si) if lv.h.size else 0)
        cp.Problem(cp.Minimize(size), cons).solve(**SOLVER)
        xv = x.value
        s_eq, s_in = lv.A @ xv - lv.b, np.maximum(lv.G @ xv - lv.h, 0)
        viol.append(float(np.sqrt(s_eq @ s_eq + s_in @ s_in)))
        if lv.b.size:
            frozen.append(lv.A @ x - lv.b == s_eq)
        if lv.h.size:
            frozen.append(lv.G @ x - lv.h <= s_in)
    cp.Problem(cp.Minimize(0.5 * cp.sum_squares(x - c)), frozen).solve(**SOLVER)
    return x.value, viol


def random_levels(rng: np.random.Generator, n: int, num_levels: int) -> list[QPLevel]:
    """Random levels in conflict: level k > 0 contains a row that asks G_{k-1,0} x >= h_{k-1,0} + 1.

    Level 0 is feasible (built around a random point); each lower level also
    carries random equalities and inequalities of its own, around another point.
    """
    levels = []
    for k in range(num_levels):
        x0 = rng.normal(size=n)
        m_eq = 2 if k < num_levels - 1 else 1
        A = rng.normal(size=(m_eq, n))
        G = rng.normal(size=(2, n))
        h = G @ x0 + rng.uniform(0.1, 1.0, size=2)
        if k > 0:
            prev = levels[-1]
            G[0], h[0] = -prev.G[0], -prev.h[0] - 1.0
        levels.append(QPLevel(A, A @ x0, G, h))
    return levels


def touching(M: np.ndarray, a: np.ndarray, r: float, V: np.ndarray, h: np.ndarray, c: np.ndarray):
    """The answer of: ``||M x - a|| <= r`` (feasible) over ``V M x - h <= 0`` (infeasible), objective
    ``0.5||x - c||^2``, with ``M`` of full row rank.

    Both levels act on ``y = M x`` alone. Level 1's closest-feasible problem, min ``||(V y - h)_+||^2`` over the
    ball, is strictly convex in ``y`` where a row is violated (it touches the ball at one point ``y*``, solved by
    cvxpy in ``y``, a problem with regular multipliers); the answer is the projection of ``c`` onto
    ``{x : M x = y*}``, in closed form. (cvxpy on the frozen-shift problem itself meets the tangency that has no
    multiplier: Clarabel warns "inaccurate" and lands 9e-8 to 1e-7 from this answer on the seeds 0-2 of
    :func:`problems.touching_case`.)

    Returns:
        x, the level's optimal violation norm, and ``y*``.
    """
    import cvxpy as cp

    y, s = cp.Variable(a.size), cp.Variable(h.size)
    cp.Problem(cp.Minimize(cp.sum_squares(s)), [cp.norm(y - a) <= r, V @ y - h <= s]).solve(**SOLVER)
    ys = y.value
    x = c + M.T @ np.linalg.solve(M @ M.T, ys - M @ c)
    return x, float(np.linalg.norm(np.maximum(V @ ys - h, 0))), ys
