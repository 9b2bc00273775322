"""Problems at a practical budget: a small MLP, Adam, lexalm's defaults (no reduction, penalty or tolerance set).

Each fits y = sin(2x) with a 1-64-1 tanh MLP (Adam, lr 3e-3) under prioritized constraints whose exact
lexicographic answer is known in function space: which levels are feasible, and the lowest infeasible level's
optimal shift. The budget is the quickstart's: 30 outer iterations of 200 Adam steps, the learning rate constant
(``anneal=False``, the quickstart's loop) or a cosine to lr/10 within every inner loop (``anneal=True``).

- ``quickstart``: f <= 0.5 on 201 points (priority 0) over f >= 0.8 on the 26 points of [0.5, 1] (priority 1):
  the cap holds, the floor misses by 0.3 on each row (shift sqrt(26) 0.3).
- ``mono-cap-eq``: f nondecreasing on [0, 2] (100 differences) over f <= 0.5 (201 rows) over f(1) = 0.8 (one
  row): the levels above hold, the equality misses by 0.3.
- ``eq-cap-band``: the reverse row counts: f(0) >= 0.2 (one row) over f <= 0.5 (200 rows) over f = 0.8 on the 100
  grid points nearest x = 1: the band misses by 0.3 on each row (shift 3).
- ``minibatch``: 2000 samples, minibatches of 200 given by index: f <= 0.5 per sample over f >= 0.8 on the samples
  of [0.5, 1]; every multiplier updated on the full set.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones


@dataclass
class Problem:
    name: str
    x: torch.Tensor
    levels: list[list[tuple[str, cones.ConvexSet, int]]]
    residuals: object  # f (predictions at x) -> {name: residual}; with index: (f, index) -> {name: (rows, index)}
    feasible: list[bool]  # per level
    shift: float  # the lowest infeasible level's optimal shift norm
    batch: int | None = None
    indexed: object = None
    extra: dict = field(default_factory=dict)

    @property
    def lowest_infeasible(self) -> int:
        return max(k for k, f in enumerate(self.feasible) if not f)


def quickstart() -> Problem:
    x = torch.linspace(-2, 2, 201).unsqueeze(1)
    xs = x.squeeze(1)
    floor = (xs >= 0.5) & (xs <= 1.0)
    n = int(floor.sum())
    return Problem("quickstart", x, [[("cap", cones.Nonpositive(), 201)], [("floor", cones.Nonnegative(), n)]],
                   lambda f: {"cap": f - 0.5, "floor": f[floor] - 0.8}, [True, False], 0.3 * math.sqrt(n))  # fmt: skip


def mono_cap_eq() -> Problem:
    x = torch.linspace(-2, 2, 201).unsqueeze(1)
    xs = x.squeeze(1)
    right, at1 = (xs >= 0).nonzero().squeeze(1), int((xs - 1.0).abs().argmin())

    def res(f):
        r = f[right]
        return {"mono": r[1:] - r[:-1], "cap": f - 0.5, "eq": (f[at1] - 0.8).reshape(1)}

    levels = [[("mono", cones.Nonnegative(), 100)], [("cap", cones.Nonpositive(), 201)], [("eq", cones.Zero(), 1)]]
    return Problem("mono-cap-eq", x, levels, res, [True, True, False], 0.3)


def eq_cap_band() -> Problem:
    x = torch.linspace(-2, 2, 200).unsqueeze(1)
    xs = x.squeeze(1)
    at0, band = int(xs.abs().argmin()), (xs - 1.0).abs().argsort()[:100].sort().values

    def res(f):
        return {"top": (f[at0] - 0.2).reshape(1), "cap": f - 0.5, "band": f[band] - 0.8}

    levels = [[("top", cones.Nonnegative(), 1)], [("cap", cones.Nonpositive(), 200)], [("band", cones.Zero(), 100)]]
    return Problem("eq-cap-band", x, levels, res, [True, True, False], 3.0)


def minibatch() -> Problem:
    g = torch.Generator().manual_seed(100)
    x = torch.rand(2000, 1, generator=g) * 4 - 2
    xs = x.squeeze(1)
    floor_rows = ((xs >= 0.5) & (xs <= 1.0)).nonzero().squeeze(1)
    floor_of = torch.full((2000,), -1, dtype=torch.long)
    floor_of[floor_rows] = torch.arange(len(floor_rows))

    def res(f):
        return {"cap": f - 0.5, "floor": f[floor_rows] - 0.8}

    def indexed(f, idx):
        rows = floor_of[idx]
        given = rows >= 0
        return {"cap": (f - 0.5, idx), "floor": (f[given] - 0.8, rows[given])}

    n = len(floor_rows)
    levels = [[("cap", cones.Nonpositive(), 2000)], [("floor", cones.Nonnegative(), n)]]
    return Problem("minibatch", x, levels, res, [True, False], 0.3 * math.sqrt(n), batch=200, indexed=indexed)


PROBLEMS = {p.__name__.replace("_", "-"): p for p in (quickstart, mono_cap_eq, eq_cap_band, minibatch)}


def train(problem: Problem, seed: int = 0, anneal: bool = False, outer: int = 30, inner: int = 200, **alm_kw):
    """The training loop with lexalm's defaults (``alm_kw``: other settings, e.g. ``method=lexalm.IALM()``); returns
    the ALM, its report after every outer iteration and the final objective mean (f - y)^2 over every point."""
    torch.manual_seed(seed)
    model = torch.nn.Sequential(torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    blocks = [ConstraintBlock(n, c, priority=k, shape=(m,)) for k, lv in enumerate(problem.levels) for n, c, m in lv]
    alm = HierarchicalALM(opt, blocks, **alm_kw)
    cosine = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts
    lr = cosine(alm, T_0=inner, eta_min=3e-4) if anneal else None
    y = torch.sin(2 * problem.x).squeeze(1)
    g = torch.Generator().manual_seed(seed + 200)
    reports = []
    for _ in range(outer):
        for _ in range(inner):
            if problem.batch is None:
                f = model(problem.x).squeeze(1)
                lag = alm.lagrangian((f - y).square().mean(), problem.residuals(f))
            else:
                idx = torch.randperm(len(problem.x), generator=g)[: problem.batch]
                f = model(problem.x[idx]).squeeze(1)
                lag = alm.lagrangian((f - y[idx]).square().mean(), problem.indexed(f, idx))
            alm.zero_grad()
            lag.backward()
            alm.step()
            if lr is not None:
                lr.step()
        with torch.no_grad():
            alm.update_multipliers(problem.residuals(model(problem.x).squeeze(1)))
        reports.append(alm.report())
    with torch.no_grad():
        final = float((model(problem.x).squeeze(1) - y).square().mean())
    return alm, reports, final


def outcome(problem: Problem, reports: list, objective: float | None = None) -> dict:
    """The targets' figures: the largest violation of the levels above the lowest infeasible one, the lowest
    infeasible level's shift against the exact one, the final statuses, the status changes after i = 10, and
    (given the final ``objective``) its error against the exact lexicographic objective (:func:`exact`)."""
    last = reports[-1]
    k = problem.lowest_infeasible
    truth = ["feasible" if f else "infeasible" for f in problem.feasible]
    statuses = [[lv.status for lv in r.levels] for r in reports]
    changes = [sum(a[j] != b[j] for a, b in itertools.pairwise(statuses[9:])) for j in range(len(truth))]
    return {
        "above": max(last.levels[j].violation_max for j in range(k)),
        "shift_error": last.levels[k].shift_norm / problem.shift - 1,
        "statuses": statuses[-1],
        "verdict": _verdict(statuses[-1], truth),
        "changes_after_10": changes,
        "objective_error": math.nan if objective is None else objective / exact(problem)[0] - 1,
    }


_EXACT: dict[str, tuple[float, list[float]]] = {}
_POINTS: dict[str, object] = {}  # the answers f* (numpy, float64) of the problems solved so far


def exact(problem: Problem) -> tuple[float, list[float]]:
    """The exact lexicographic answer in function space (the predictions at the points free), by cvxpy level by
    level (:func:`exact.lexicographic`): the objective mean (f - y)^2 at the answer and each level's least violation.
    Every residual is affine in f: its rows and offsets are read off its Jacobian at f = 0. Solved once per problem
    (the problems are fixed by their names)."""
    if problem.name not in _EXACT:
        _EXACT[problem.name] = _solve(problem)
    return _EXACT[problem.name]


def exact_point(problem: Problem):
    """The answer :func:`exact` solves for: the predictions f* at every point of ``problem.x`` (a float64 numpy
    array), from which each row's least-violation shift is read (``problem.residuals`` at f*)."""
    exact(problem)
    return _POINTS[problem.name]


def _solve(problem: Problem) -> tuple[float, list[float]]:
    import numpy as np
    from exact import QPLevel, lexicographic

    y = torch.sin(2 * problem.x).squeeze(1).double()
    zero = torch.zeros_like(y)
    jac = torch.func.jacrev(lambda f: problem.residuals(f))(zero)
    offsets = problem.residuals(zero)
    levels = []
    n = y.numel()
    for lv in problem.levels:
        A, b, G, h = [np.zeros((0, n))], [np.zeros(0)], [np.zeros((0, n))], [np.zeros(0)]
        for name, cone, _ in lv:
            M, r0 = jac[name].numpy(), offsets[name].numpy()  # residual M f + r0
            if isinstance(cone, cones.Zero):
                A.append(M), b.append(-r0)
            elif isinstance(cone, cones.Nonpositive):
                G.append(M), h.append(-r0)
            else:  # Nonnegative
                G.append(-M), h.append(r0)
        levels.append(QPLevel(*(np.concatenate(v) for v in (A, b, G, h))))
    f, violations = lexicographic(y.numpy(), levels)
    _POINTS[problem.name] = f
    return float(np.mean((f - y.numpy()) ** 2)), violations


def _verdict(statuses: list[str], truth: list[str]) -> str:
    """right: every status is the truth's; wrong: a definite status (feasible, infeasible) that is not; else
    undecided (a level reads not settled)."""
    if statuses == truth:
        return "right"
    definite = ("feasible", "infeasible")
    return "wrong" if any(s in definite and s != t for s, t in zip(statuses, truth, strict=True)) else "undecided"
