r"""The problems of ``benchmarks/practical.py``, each an example of its class, with exact lexicographic answers.

Every problem is a :class:`Case`: the levels (blocks of a cone and a row count, highest priority first), a model
built after ``torch.manual_seed(seed)``, its objective and residuals over all the data (``full``) and over one
minibatch (``step``), the data order of a loop (``batches``) and of an outer update (``update_index``), and its
exact answer (:class:`Exact`), computed independently by cvxpy level by level:

- in function space (the predictions free) for the four MLP problems of ``tests/practical.py`` (its ``exact``);
- in parameter space for the linear models (:func:`cascade`): minimise level k's squared violation
  :math:`\sum_r \operatorname{dist}(c_r, \mathcal K)^2` with every row of the levels above held within 1e-7 of
  its optimal violation, then the objective.

The problems (the classes of issue 33's items):

- ``quickstart``, ``mono-cap-eq``, ``eq-cap-band``, ``minibatch``: ``tests/practical.py``'s (1-64-1 MLP).
- ``logistic-fair`` (item 1, per-sample and aggregate constraints): a logistic score, 5 features and a bias (6
  parameters), 2,000 samples in shuffled minibatches of 100 (an epoch a loop's inner loop): priority 0
  ``Box(-2, 2)`` on every logit (rows by index); priority 1 a parity band (group-mean gap in ``Box(-0.2, 0.2)``)
  and a budget (``mean(z) + 0.3 <= 0``), one row each, jointly feasible (``z = -0.3`` meets both); priority 2 the
  mean logit over positives ``>= 1.8`` and over negatives ``<= -1.8``, which cannot both be met under the budget.
  The aggregates are estimated on the minibatch in the Lagrangian and on the full set at the updates.
- ``box-regression`` (item 2, a feasible top level pushed against): linear regression on 400 samples (4 features
  and a bias), labels mostly outside ``[-1, 1]``: priority 0 ``Box(-1, 1)`` on the 400 predictions, priority 1 a
  group-mean equality, priority 2 three mean targets (1.3, -1.3, 1.1 on three subsets; the box caps each mean at
  1 in size). Full batch.
- ``indexed-cap-floor`` (item 4, outer updates over a few rows by index): x in R^32 directly, objective
  mean (x - y)^2 / 2, priority 0 ``x_r <= 0``, priority 1 ``x_r >= b_r > 0`` on 8 rows; every outer update is
  given 8 random rows of the 32 (the cap's, and the floor's among them: some updates have none of the floor).
  Closed form: x* = min(y, 0) off the floor, 0 on it; the floor's least violation ``||b||``.
- ``stall-small`` (item 5, a small problem where float32 LBFGS stalls): case 7 of the reference cases,
  ``x0 + x1 >= 2`` over ``(x0 + x1 <= 0, x2 <= -1)``, objective ``0.5 ||x - (1, 2, 3)||^2``: x* = (0.5, 1.5, -1),
  least violations 0 and 2, objective 8.25.
- ``two-level`` (item 6, SGD on a 2-level problem): ``x0 <= 0`` over ``(x0 >= 1, x1 <= 0)``, objective
  ``0.5 ||x - (5, 5)||^2``: x* = (0, 0), least violations 0 and 1, objective 25.
"""

from __future__ import annotations

import functools
import itertools
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lexalm import cones

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import practical as mlp  # tests/practical.py: the MLP problems and their function-space answers

Levels = list[list[tuple[str, cones.ConvexSet, int]]]
Residuals = dict[str, object]  # a block's residual: a full tensor, or (rows, index)
FEASIBLE = 1e-5
"""A level whose least violation (2-norm over its rows) is at most this is feasible (the cascade's slack is 1e-7 a
row)."""
SLACK = 1e-7


@dataclass(frozen=True)
class Exact:
    """A problem's exact lexicographic answer.

    Attributes:
        feasible: Per level, whether its least violation is 0 (within :data:`FEASIBLE`).
        violations: Per level, its least violation (2-norm over its rows of the distance to its sets).
        objective: The objective at the answer.
        shifts: Per block, each row's distance to its set at the answer (0 on a feasible level): the rows' share of
            the least violation, the radii of the oracle's :class:`lexalm.cones.Enlarged` sets.
        point: The answer (the predictions for an MLP problem, the parameters for a linear one).
        residuals: Every block's full residual at the answer (float64).
    """

    feasible: tuple[bool, ...]
    violations: tuple[float, ...]
    objective: float
    shifts: dict[str, Tensor]
    point: np.ndarray
    residuals: dict[str, Tensor]

    @property
    def lowest_infeasible(self) -> int:
        return max(k for k, f in enumerate(self.feasible) if not f)


@dataclass
class Case:
    """A problem and the loop's data order (see the module's docstring).

    ``full(model) -> (objective, residuals)`` over all the data; ``step(model, index) -> (objective, residuals)`` over
    a minibatch of samples (``None``: all); ``update(model, index)`` the residuals an outer update gives (``index``
    from ``update_index``, ``None``: all rows).
    ``lr``: Adam's and AdamW's rate; ``sgd``: SGD's low and high rates (momentum 0.9). ``data``: what the problem
    is built of (for independent checks of its answer).
    """

    name: str
    levels: Levels
    model: Callable[[], torch.nn.Module]
    full: Callable[[torch.nn.Module], tuple[Tensor, dict[str, Tensor]]]
    step: Callable[[torch.nn.Module, Tensor | None], tuple[Tensor, Residuals]]
    solve: Callable[[], Exact]
    lr: float
    sgd: tuple[float, float]
    outer: int = 30
    inner: int = 200
    batches: Callable[[torch.Generator], Iterator[Tensor | None]] = lambda g: itertools.repeat(None)
    update_index: Callable[[torch.Generator], Tensor] | None = None
    update: Callable[[torch.nn.Module, Tensor | None], Residuals] | None = None
    data: dict[str, object] = field(default_factory=dict)

    @functools.cached_property
    def exact(self) -> Exact:
        return self.solve()

    @property
    def cones(self) -> dict[str, cones.ConvexSet]:
        return {n: c for lv in self.levels for n, c, _ in lv}

    def level_of(self, name: str) -> int:
        return next(k for k, lv in enumerate(self.levels) if name in [n for n, _, _ in lv])


def shifts_at(levels: Levels, residuals: dict[str, Tensor], feasible: list[bool]) -> dict[str, Tensor]:
    """Each row's distance to its set, per block (zeros on the feasible levels)."""
    out = {}
    for k, lv in enumerate(levels):
        for name, cone, _ in lv:
            v = cone.violation(residuals[name].double())
            out[name] = torch.zeros_like(v) if feasible[k] else v
    return out


# ---------------------------------------------------------------------------------------------- the MLP problems
def mlp_case(problem: mlp.Problem) -> Case:
    """A problem of ``tests/practical.py``: its loop's model, data order and function-space answer."""
    x, y = problem.x, torch.sin(2 * problem.x).squeeze(1)

    def model() -> torch.nn.Module:
        return torch.nn.Sequential(torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))

    def full(m: torch.nn.Module) -> tuple[Tensor, dict[str, Tensor]]:
        f = m(x).squeeze(1)
        return (f - y).square().mean(), problem.residuals(f)

    def step(m: torch.nn.Module, idx: Tensor | None) -> tuple[Tensor, Residuals]:
        if idx is None:
            return full(m)
        f = m(x[idx]).squeeze(1)
        return (f - y[idx]).square().mean(), problem.indexed(f, idx)

    def batches(g: torch.Generator) -> Iterator[Tensor]:
        while True:  # tests/practical.py's train: a fresh random minibatch every step
            yield torch.randperm(len(x), generator=g)[: problem.batch]

    def solve() -> Exact:
        objective, violations = mlp.exact(problem)
        f = torch.from_numpy(mlp.exact_point(problem))
        feasible, residuals = [v <= FEASIBLE for v in violations], problem.residuals(f)
        shifts = shifts_at(problem.levels, residuals, feasible)
        return Exact(tuple(feasible), tuple(violations), objective, shifts, f.numpy(), residuals)

    return Case(problem.name, problem.levels, model, full, step, solve, lr=3e-3,
                sgd=(2e-3, 2e-2), batches=batches if problem.batch else (lambda g: itertools.repeat(None)),
                data={"problem": problem})  # fmt: skip


# ---------------------------------------------------------------------------------- the parameter-space cascade
def cascade(
    levels: list[list[tuple[cones.ConvexSet, np.ndarray, np.ndarray]]], objective: Callable, n: int
) -> tuple[np.ndarray, list[float]]:
    """The lexicographic answer of affine residuals ``M θ + r0`` in sets (Zero, Nonpositive, Nonnegative, a scalar
    Box), by cvxpy (Clarabel) level by level.

    For each level k: minimise ``||t_k||^2`` over θ and per-row slacks ``t`` with ``dist(c_r, K) <= max(t_r, 0)``
    (written linearly per set), every row of the levels above held at ``t_r <= t*_r + 1e-7``; then
    ``objective(θ)`` (a cvxpy expression) with every level held; a feasible level (``||t*_k|| <= FEASIBLE``) is
    held at ``t_r <= 1e-7``. Returns θ* and each level's least violation ``||t*_k||``.
    """
    import cvxpy as cp

    theta, held, violations = cp.Variable(n), [], []
    for lv in levels:
        t = [cp.Variable(M.shape[0]) for _, M, _ in lv]  # free: min ||t||^2 makes them >= 0 (IPMs need no sign)
        rows = [c for (cone, M, r0), tk in zip(lv, t, strict=True) for c in _within(cone, M @ theta + r0, tk)]
        _solve(cp.Problem(cp.Minimize(sum(cp.sum_squares(tk) for tk in t)), held + rows))
        values = [np.maximum(tk.value, 0.0) for tk in t]
        violations.append(float(math.sqrt(sum(float(v @ v) for v in values))))
        if violations[-1] <= FEASIBLE:  # feasible: its rows held in their sets (t* is only as exact as sqrt(tol))
            values, violations[-1] = [np.zeros_like(v) for v in values], 0.0
        held += [c for (cone, M, r0), v in zip(lv, values, strict=True)
                 for c in _within(cone, M @ theta + r0, v + SLACK)]  # fmt: skip
    _solve(cp.Problem(cp.Minimize(objective(theta)), held))
    return theta.value, violations


def _within(cone: cones.ConvexSet, r, t) -> list:
    """cvxpy constraints saying that every row of ``r`` is within ``t`` of ``cone``."""
    if isinstance(cone, cones.Zero):
        return [r <= t, -r <= t]
    if isinstance(cone, cones.Nonpositive):
        return [r <= t]
    if isinstance(cone, cones.Nonnegative):
        return [-r <= t]
    if isinstance(cone, cones.Box) and not isinstance(cone.lower, Tensor) and not isinstance(cone.upper, Tensor):
        return [r <= cone.upper + t, cone.lower - t <= r]
    raise TypeError(f"cascade: no linear form for {cone!r}")


def _solve(problem) -> None:
    """Clarabel at 1e-10, or at 1e-8 where 1e-10 ends inaccurate (the logistic's exponential cones: the two agree to
    1e-8 of the objective)."""
    import warnings

    for tol in (1e-10, 1e-8):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # cvxpy's "may be inaccurate": the status says it
            problem.solve(solver="CLARABEL", tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol, max_iter=500)
        if problem.status == "optimal":
            return
    raise RuntimeError(f"cascade: cvxpy ended {problem.status}")


def affine(residuals: Callable[[Tensor], dict[str, Tensor]], design: Tensor, names: list[str]) -> dict:
    """Each block's residual as ``M θ + r0`` in the parameters θ of predictions ``z = design θ`` (read off the
    Jacobian at θ = 0, float64)."""
    design = design.double()
    zero = torch.zeros(design.shape[1], dtype=torch.float64)
    jac = torch.func.jacrev(lambda th: residuals(design @ th))(zero)
    at0 = residuals(design @ zero)
    return {n: (jac[n].reshape(-1, design.shape[1]).numpy(), at0[n].reshape(-1).numpy()) for n in names}


def linear_answer(levels: Levels, residuals: Callable, design: Tensor, objective: Callable, torch_objective) -> Exact:
    """:func:`cascade` on residuals of predictions ``z = design θ``; the exact objective is ``torch_objective(z*)``
    (float64)."""
    names = [n for lv in levels for n, _, _ in lv]
    forms = affine(residuals, design, names)
    blocks = [[(cone, *forms[n]) for n, cone, _ in lv] for lv in levels]
    X = design.double().numpy()
    theta, violations = cascade(blocks, lambda th: objective(X @ th), design.shape[1])
    z = design.double() @ torch.from_numpy(theta)
    feasible, at = [v <= FEASIBLE for v in violations], residuals(z)
    return Exact(tuple(feasible), tuple(violations), float(torch_objective(z)), shifts_at(levels, at, feasible), theta,
                 at)  # fmt: skip


class Direct(torch.nn.Module):
    """The parameters themselves as the model: ``model()`` is x (started at 0.1 N(0, 1) under the run's seed)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.x = torch.nn.Parameter(0.1 * torch.randn(n))

    def forward(self) -> Tensor:
        return self.x


def _bce(z: Tensor, y: Tensor) -> Tensor:
    return torch.nn.functional.binary_cross_entropy_with_logits(z, y.to(z.dtype))


def _with_bias(X: Tensor) -> Tensor:
    """The design of ``torch.nn.Linear(d, 1)``: its predictions are ``[X, 1] θ`` with θ = (weight, bias)."""
    return torch.cat([X, torch.ones(len(X), 1)], 1)


def _epochs(n: int, batch: int) -> Callable[[torch.Generator], Iterator[Tensor]]:
    def batches(g: torch.Generator) -> Iterator[Tensor]:
        while True:  # a DataLoader with shuffle=True: every sample once an epoch, in a new order
            yield from torch.randperm(n, generator=g).split(batch)

    return batches


# ----------------------------------------------------------------------------------------- the linear problems
def logistic_fair() -> Case:
    """Issue 33's item 1 (see the module's docstring)."""
    import cvxpy as cp

    g = torch.Generator().manual_seed(301)
    n, d = 2000, 5
    X = torch.randn(n, d, generator=g)
    group = torch.rand(n, generator=g) < 0.4
    logit = X @ torch.tensor([2.0, -1.5, 1.0, 0.5, 1.5]) + 0.5 * group - 0.2
    y = (torch.rand(n, generator=g) < torch.sigmoid(logit)).float()
    pos = y > 0.5
    levels = [[("box", cones.Box(-2.0, 2.0), n)],
              [("parity", cones.Box(-0.2, 0.2), 1), ("budget", cones.Nonpositive(), 1)],
              [("pos", cones.Nonnegative(), 1), ("neg", cones.Nonpositive(), 1)]]  # fmt: skip

    def aggregates(z: Tensor, grp: Tensor, positive: Tensor) -> dict[str, Tensor]:
        return {"parity": (z[grp].mean() - z[~grp].mean()).reshape(1), "budget": (z.mean() + 0.3).reshape(1),
                "pos": (z[positive].mean() - 1.8).reshape(1),
                "neg": (z[~positive].mean() + 1.8).reshape(1)}  # fmt: skip

    def residuals(z: Tensor) -> dict[str, Tensor]:
        return {"box": z, **aggregates(z, group, pos)}

    def full(m: torch.nn.Module) -> tuple[Tensor, dict[str, Tensor]]:
        z = m(X).squeeze(1)
        return _bce(z, y), residuals(z)

    def step(m: torch.nn.Module, idx: Tensor | None) -> tuple[Tensor, Residuals]:
        if idx is None:
            return full(m)
        z = m(X[idx]).squeeze(1)  # the aggregates estimated on the minibatch
        return _bce(z, y[idx]), {"box": (z, idx), **aggregates(z, group[idx], pos[idx])}

    yn = y.double().numpy()
    solve = functools.partial(linear_answer, levels, residuals, _with_bias(X),
                              lambda z: cp.sum(cp.logistic(z) - cp.multiply(yn, z)) / n,
                              lambda z: _bce(z, y))  # fmt: skip
    return Case("logistic-fair", levels, lambda: torch.nn.Linear(d, 1), full, step, solve, lr=1e-2,
                sgd=(3e-3, 3e-2), inner=n // 100, batches=_epochs(n, 100),
                data={"X": X, "y": y, "group": group, "pos": pos})  # fmt: skip


def box_regression() -> Case:
    """Issue 33's item 2 (see the module's docstring)."""
    import cvxpy as cp

    g = torch.Generator().manual_seed(302)
    n, d = 400, 4
    X = torch.randn(n, d, generator=g)
    y = X @ torch.tensor([1.5, -1.0, 0.8, 0.3]) + 0.3 * torch.randn(n, generator=g)
    group = X[:, 3] > 0
    subsets = [X[:, 0] > 0.8, X[:, 0] < -0.8, X[:, 1] > 1.0]
    targets = torch.tensor([1.3, -1.3, 1.1])
    levels = [[("box", cones.Box(-1.0, 1.0), n)], [("parity", cones.Zero(), 1)], [("targets", cones.Zero(), 3)]]

    def residuals(z: Tensor) -> dict[str, Tensor]:
        means = torch.stack([z[s].mean() for s in subsets])
        return {"box": z, "parity": (z[group].mean() - z[~group].mean()).reshape(1),
                "targets": means - targets.to(z.dtype)}  # fmt: skip

    def full(m: torch.nn.Module) -> tuple[Tensor, dict[str, Tensor]]:
        z = m(X).squeeze(1)
        return (z - y).square().mean(), residuals(z)

    yn = y.double().numpy()
    solve = functools.partial(linear_answer, levels, residuals, _with_bias(X), lambda z: cp.sum_squares(z - yn) / n,
                              lambda z: (z - y.double()).square().mean())  # fmt: skip
    return Case("box-regression", levels, lambda: torch.nn.Linear(d, 1), full, lambda m, idx: full(m),
                solve, lr=1e-2, sgd=(3e-3, 3e-2),
                data={"X": X, "y": y, "group": group, "subsets": subsets, "targets": targets})  # fmt: skip


def indexed_cap_floor() -> Case:
    """Issue 33's item 4's kind (see the module's docstring)."""
    import cvxpy as cp

    g = torch.Generator().manual_seed(303)
    n, m_floor, given = 32, 8, 8
    y = torch.rand(n, generator=g) * 2.5 - 1.0
    floor_rows = torch.randperm(n, generator=g)[:m_floor].sort().values
    b = 0.5 + 0.5 * torch.rand(m_floor, generator=g)
    floor_of = torch.full((n,), -1, dtype=torch.long)
    floor_of[floor_rows] = torch.arange(m_floor)
    levels = [[("cap", cones.Nonpositive(), n)], [("floor", cones.Nonnegative(), m_floor)]]

    def residuals(x: Tensor) -> dict[str, Tensor]:
        return {"cap": x, "floor": x[floor_rows] - b.to(x.dtype)}

    def full(m: torch.nn.Module) -> tuple[Tensor, dict[str, Tensor]]:
        x = m()
        return 0.5 * (x - y).square().mean(), residuals(x)

    def update(m: torch.nn.Module, idx: Tensor | None) -> Residuals:
        x = m()
        if idx is None:
            return residuals(x)
        rows = floor_of[idx]
        mine = rows >= 0  # the floor's rows among the samples given (none, on some updates)
        return {"cap": (x[idx], idx), "floor": (x[idx][mine] - b[rows[mine]], rows[mine])}

    yn = y.double().numpy()
    solve = functools.partial(linear_answer, levels, residuals, torch.eye(n),
                              lambda x: 0.5 * cp.sum_squares(x - yn) / n,
                              lambda x: 0.5 * (x - y.double()).square().mean())  # fmt: skip
    return Case("indexed-cap-floor", levels, lambda: Direct(n), full, lambda m, idx: full(m), solve,
                lr=1e-2, sgd=(3e-3, 3e-2), update=update,
                update_index=lambda gen: torch.randperm(n, generator=gen)[:given].sort().values,
                data={"y": y, "b": b, "floor_rows": floor_rows})  # fmt: skip


def _small(name: str, c: list[float], levels: Levels, residuals: Callable) -> Case:
    """A problem on x directly with objective ``0.5 ||x - c||^2``."""
    import cvxpy as cp

    target = torch.tensor(c)

    def full(m: torch.nn.Module) -> tuple[Tensor, dict[str, Tensor]]:
        x = m()
        return 0.5 * (x - target).square().sum(), residuals(x)

    cn = np.array(c)
    solve = functools.partial(linear_answer, levels, residuals, torch.eye(len(c)),
                              lambda x: 0.5 * cp.sum_squares(x - cn),
                              lambda x: 0.5 * (x - target.double()).square().sum())  # fmt: skip
    return Case(name, levels, lambda: Direct(len(c)), full, lambda m, idx: full(m), solve, lr=1e-2,
                sgd=(3e-3, 3e-2), data={"c": target})  # fmt: skip


def stall_small() -> Case:
    """Issue 33's item 5's kind: case 7 of the reference cases (see the module's docstring)."""
    levels = [[("sum", cones.Nonnegative(), 1)], [("low", cones.Nonpositive(), 2)]]
    return _small("stall-small", [1.0, 2.0, 3.0], levels,
                  lambda x: {"sum": (x[0] + x[1] - 2).reshape(1),
                             "low": torch.stack([x[0] + x[1], x[2] + 1])})  # fmt: skip


def two_level() -> Case:
    """Issue 33's item 6's kind (see the module's docstring)."""
    levels = [[("cap", cones.Nonpositive(), 1)], [("floor", cones.Nonnegative(), 1), ("cap1", cones.Nonpositive(), 1)]]
    return _small("two-level", [5.0, 5.0], levels,
                  lambda x: {"cap": x[:1], "floor": x[:1] - 1, "cap1": x[1:]})  # fmt: skip


CASES: dict[str, Callable[[], Case]] = {
    **{name: (lambda make=make: mlp_case(make())) for name, make in mlp.PROBLEMS.items()},
    "logistic-fair": logistic_fair,
    "box-regression": box_regression,
    "indexed-cap-floor": indexed_cap_floor,
    "stall-small": stall_small,
    "two-level": two_level,
}
"""Every problem by name: a fresh :class:`Case` (the exact answers are solved once per process, on first use)."""


@functools.cache
def case(name: str) -> Case:
    """The problem ``name``, built once per process (so that its exact answer is solved once)."""
    return CASES[name]()
