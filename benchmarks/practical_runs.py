"""The loops, methods and figures of ``benchmarks/practical.py``, on lexalm's public API only.

A run trains one problem (:mod:`practical_problems`) with one method under one loop and one seed, and measures its
final iterate on all the data against the exact answer:

- methods: ``default`` (``HierarchicalALM(opt, blocks)``, nothing set), ``ialm`` (``method=IALM()``, the paper's
  schedules), ``oracle`` (``method=IALM()`` on the shifted, feasible problem: every infeasible level's sets
  :class:`lexalm.cones.Enlarged` by the exact per-row shifts, every block's penalty
  ``schedules.Constant(ORACLE_PENALTY)``, the same for every block; with every level feasible the priorities order
  nothing, so its ScheduleWarning is silenced). Where rows come by index, an enlarged set's radius is set to the
  given rows' radii before the call (an ``Enlarged`` has one radius per row it is given).
- loops (:data:`LOOPS`; ``NAME+idx`` gives every outer update a random quarter of each multi-row block's rows by
  index instead of all): Adam at the problem's rate, constant (``adam``) or a cosine to a tenth within every inner
  loop (``adam-cos``, tests/practical.py's ``anneal=True``), AdamW (weight decay 1e-2), SGD with momentum 0.9 at the
  problem's low and high rates (``sgd-lo``, ``sgd-hi``), LBFGS (strong Wolfe, 20 iterations a step, ``inner // 20``
  steps an inner loop, full batch) in float32, the problems' dtype. ``adam`` and ``adam-cos`` reproduce
  ``tests/practical.py``'s ``train`` on its problems bit for bit.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import torch
from practical_problems import Case, Residuals
from torch import Tensor

from lexalm import (
    IALM,
    ConstraintBlock,
    HierarchicalALM,
    Ladder,
    ScheduleWarning,
    ShiftAware,
    UnstableStepWarning,
    cones,
    schedules,
)

ORACLE_PENALTY = 100.0
"""The oracle's penalty, every block, every outer iteration."""
TOL, SHIFT_TOL, OBJECTIVE_TOL = 1e-3, 0.10, 0.02
"""The targets: the levels above at most TOL, the shift within 10%, the objective within 2%."""


@dataclass(frozen=True)
class Loop:
    """How a run trains: the optimizer, its rate (``lr``: the problem's Adam rate; ``sgd-lo``/``sgd-hi``), whether
    the rate follows a cosine within each inner loop, and whether outer updates give rows by index."""

    name: str
    optimizer: str
    rate: str = "lr"
    anneal: bool = False
    indexed: bool = False


LOOPS = {
    "adam": Loop("adam", "adam"),
    "adam-cos": Loop("adam-cos", "adam", anneal=True),
    "adamw": Loop("adamw", "adamw"),
    "sgd-lo": Loop("sgd-lo", "sgd", "sgd-lo"),
    "sgd-hi": Loop("sgd-hi", "sgd", "sgd-hi"),
    "lbfgs32": Loop("lbfgs32", "lbfgs"),
}
LBFGS_ITERATIONS = 20


def loop(name: str) -> Loop:
    """The loop ``name`` (one of :data:`LOOPS`, optionally ``+idx``)."""
    base, plus, suffix = name.partition("+")
    if base not in LOOPS or (plus and suffix != "idx"):
        raise ValueError(f"unknown loop {name!r}: one of {sorted(LOOPS)}, optionally with '+idx'")
    return Loop(**{**asdict(LOOPS[base]), "name": name, "indexed": bool(plus)})


def rate(case: Case, lp: Loop) -> float:
    return {"lr": case.lr, "sgd-lo": case.sgd[0], "sgd-hi": case.sgd[1]}[lp.rate]


def optimizer(case: Case, lp: Loop, model: torch.nn.Module) -> torch.optim.Optimizer:
    params, lr = list(model.parameters()), rate(case, lp)
    if lp.optimizer == "lbfgs":
        assert all(p.dtype == torch.float32 for p in params), "lbfgs32 runs in float32"
        return torch.optim.LBFGS(params, lr=1.0, max_iter=LBFGS_ITERATIONS, line_search_fn="strong_wolfe")
    make = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}.get(lp.optimizer)
    return make(params, lr=lr) if make else torch.optim.SGD(params, lr=lr, momentum=0.9)


# ---------------------------------------------------------------------------------------------------- methods
class Radii:
    """The oracle's enlarged sets and their full radii: :meth:`fit` gives each the radii of the rows a call gives."""

    def __init__(self, sets: dict[str, tuple[cones.Enlarged, Tensor]]) -> None:
        self.sets = sets

    def fit(self, residuals: Residuals) -> Residuals:
        for name, (enlarged, radius) in self.sets.items():
            given = residuals[name]
            enlarged.radius = radius[given[1]] if isinstance(given, tuple) else radius
        return residuals


def build(
    case: Case, method: str, opt: torch.optim.Optimizer, penalty: float = ORACLE_PENALTY, ladder: Ladder | None = None
) -> tuple[HierarchicalALM, Radii]:
    """The ALM of ``method`` (``default``, ``ialm``, ``oracle``) over ``opt``, and the oracle's radii (none else);
    ``penalty``: the oracle's; ``ladder``: the default's inexact regime, if not its own."""
    if method not in ("default", "ialm", "oracle"):
        raise ValueError(f"unknown method {method!r}: default, ialm or oracle")
    levels, sets = case.levels, {}
    if method == "oracle":
        exact = case.exact
        for k, lv in enumerate(levels):
            for name, cone, _ in lv:
                if not exact.feasible[k]:
                    radius = exact.shifts[name].to(torch.get_default_dtype())
                    sets[name] = (cones.Enlarged(cone, radius.clone()), radius)
    blocks = [ConstraintBlock(n, sets[n][0] if n in sets else c, priority=k, shape=(m,),
                              penalty=schedules.Constant(penalty) if method == "oracle" else None)
              for k, lv in enumerate(levels) for n, c, m in lv]  # fmt: skip
    if method == "default":
        kw = {} if ladder is None else {"method": ShiftAware(inexact=ladder)}
        return HierarchicalALM(opt, blocks, **kw), Radii({})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScheduleWarning)  # the oracle's equal constant penalties: every level feasible
        return HierarchicalALM(opt, blocks, method=IALM()), Radii(sets)


# ------------------------------------------------------------------------------------------------------- a run
@dataclass
class Run:
    """One run's figures on its final iterate (all the data, the original sets) and its reports' statuses."""

    problem: str
    method: str
    loop: str
    seed: int
    outer: int
    inner: int
    objective: float = math.nan
    above: list[float] = field(
        default_factory=list
    )  # max row violation per satisfiable level above the lowest infeasible
    violation: float = math.nan  # the lowest infeasible level's violation norm
    shift: float = math.nan  # the method's shift estimate of that level (its report)
    interval: tuple[float, float] = (math.nan, math.inf)  # the report's limit of that shift and its error
    statuses: list[str] = field(default_factory=list)
    wrong_at: int | None = None  # the first outer update from 10 on with a wrong definite status
    max_lambda: list[float] = field(default_factory=list)  # per level
    seconds: float = 0.0
    diverged: str | None = None
    warned: int | None = None  # the first outer update whose inner loop gave an UnstableStepWarning
    warned_finite: bool | None = None  # whether the Lagrangians that first warning read were all finite


def train(
    case: Case,
    method: str,
    lp: Loop,
    seed: int,
    outer: int | None = None,
    inner: int | None = None,
    penalty: float = ORACLE_PENALTY,
    ladder: Ladder | None = None,
) -> Run:
    """Train ``case`` with ``method`` under loop ``lp`` and measure it (see the module's docstring; ``penalty``: the
    oracle's; ``ladder``: the default's inexact regime, if not its own)."""
    outer, inner = outer or case.outer, inner or case.inner
    run, start = Run(case.name, method, lp.name, seed, outer, inner), time.perf_counter()
    torch.manual_seed(seed)
    model = case.model()
    alm, radii = build(case, method, optimizer(case, lp, model), penalty, ladder)
    steps = max(1, inner // LBFGS_ITERATIONS) if lp.optimizer == "lbfgs" else inner
    cosine = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts
    low = float(f"{rate(case, lp) / 10:.6g}")  # a tenth of the rate, as written (3e-4, not 3e-3 / 10)
    sched = cosine(alm, T_0=steps, eta_min=low) if lp.anneal else None
    batches = case.batches(torch.Generator().manual_seed(seed + 200)) if lp.optimizer != "lbfgs" else None
    rows = torch.Generator().manual_seed(seed + 300)
    reports, shown = [], set()
    try:
        for _ in range(outer):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", UnstableStepWarning)
                _inner(case, alm, radii, model, steps, batches, sched)
            _said(run, caught, len(reports) + 1, shown)
            with torch.no_grad():
                alm.update_multipliers(radii.fit(_update(case, lp, model, rows)))
            reports.append(alm.report())
            if not all(torch.isfinite(p).all() for p in model.parameters()):
                raise FloatingPointError(f"the parameters are not finite after outer update {len(reports)}")
    except (ValueError, RuntimeError, FloatingPointError) as err:
        run.diverged = f"at outer update {len(reports) + 1}: {str(err).splitlines()[0][:100]}"
    _measure(run, case, alm, model, reports, lp.indexed or case.update_index is not None, radii)
    run.seconds = time.perf_counter() - start
    return run


def _said(run: Run, caught: list[warnings.WarningMessage], update: int, shown: set[str]) -> None:
    """An inner loop's warnings: an unstable step's noted (the first update it came before), the rest shown once a
    run."""
    for w in caught:
        if issubclass(w.category, UnstableStepWarning):
            if run.warned is None:
                run.warned, run.warned_finite = update, "is not finite" not in str(w.message)
        elif str(w.message) not in shown:
            shown.add(str(w.message))
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def _inner(case, alm, radii, model, steps: int, batches: Iterator | None, sched) -> None:
    """One inner loop: ``steps`` optimizer steps (LBFGS: steps of a closure, full batch)."""
    for _ in range(steps):
        idx = None if batches is None else next(batches)

        def closure(idx: Tensor | None = idx) -> Tensor:
            objective, residuals = case.step(model, idx)
            lag = alm.lagrangian(objective, radii.fit(residuals))
            alm.zero_grad()
            lag.backward()
            return lag

        if isinstance(alm.optimizer, torch.optim.LBFGS):
            alm.step(closure)
        else:
            closure()
            alm.step()
        if sched is not None:
            sched.step()


def _update(case: Case, lp: Loop, model: torch.nn.Module, g: torch.Generator) -> Residuals:
    """The residuals of an outer update: the problem's own (its rows by index, for indexed-cap-floor), or under
    ``+idx`` a random quarter of each multi-row block's rows."""
    if case.update is not None:
        return case.update(model, case.update_index(g) if case.update_index else None)
    full = case.full(model)[1]
    if not lp.indexed:
        return full
    out = {}
    for name, values in full.items():
        n = values.shape[0]
        idx = torch.randperm(n, generator=g)[: math.ceil(n / 4)].sort().values if n > 1 else None
        out[name] = values if idx is None else (values[idx], idx)
    return out


def _measure(
    run: Run, case: Case, alm: HierarchicalALM, model: torch.nn.Module, reports: list, indexed: bool, radii: Radii
) -> None:
    """The run's figures; where the updates gave rows by index, its shift estimate is that of every row (the report
    of the full residuals: the last update's covers only the rows it gave, a quarter or fewer)."""
    exact, low = case.exact, case.exact.lowest_infeasible
    with torch.no_grad():
        objective, residuals = case.full(model)
        viol = {n: c.violation(residuals[n].detach().double()) for n, c in case.cones.items()}
    per_level = [[viol[n] for n, _, _ in lv] for lv in case.levels]
    run.objective = float(objective)
    run.above = [float(max(v.max() for v in per_level[k])) for k in range(low) if exact.feasible[k]]
    run.violation = float(torch.cat(per_level[low]).norm())
    run.max_lambda = [max(float(alm.multipliers(n).abs().max()) for n, _, _ in lv) for lv in case.levels]
    if not reports:
        return
    level = reports[-1].levels[low]
    if indexed and run.diverged is None:
        with torch.no_grad():
            level = alm.report(radii.fit(dict(residuals))).levels[low]
    run.shift, run.interval = level.shift_norm, (level.shift_limit, level.shift_limit_error)
    run.statuses = [lv.status for lv in reports[-1].levels]
    truth = truths(case, run.method)
    for i, report in enumerate(reports[9:], start=10):
        if any(s in ("feasible", "infeasible") and s != t for s, t in zip([lv.status for lv in report.levels], truth)):
            run.wrong_at = i
            break


def truths(case: Case, method: str) -> list[str]:
    """Each level's right status: the exact answer's, or for the oracle its shifted problem's (every level
    feasible)."""
    return ["feasible" if f or method == "oracle" else "infeasible" for f in case.exact.feasible]


# ----------------------------------------------------------------------------------------------------- targets
def targets(run: Run, case: Case, oracle: Run | None) -> dict[str, bool | None]:
    """Which targets a run meets (``None``: not applicable): the levels above held, the lowest infeasible level's
    violation and shift estimate within 10% of the exact least violation, the report's interval around its largest
    row's exact shift, the
    objective within 2% of the exact one, at most 2% above the oracle's on the same seed and loop with the levels
    above held, no wrong definite status from update 10 on, the final statuses right; a run that diverged was warned
    of an unstable step before, at finite Lagrangians (``None`` for the others), one that did not never was (``None``
    for the others)."""
    exact = case.exact
    v = exact.violations[exact.lowest_infeasible]
    ok, mine = run.diverged is None, run.method != "oracle"
    held = ok and all(a <= TOL for a in run.above)
    limit, error = run.interval  # the report's interval is the largest row's shift (the status rule fits that)
    row = max(float(exact.shifts[n].abs().max()) for n, _, _ in case.levels[exact.lowest_infeasible])
    beats = oracle is not None and oracle.diverged is None and run.objective <= (1 + OBJECTIVE_TOL) * oracle.objective
    return {
        "held": held,
        "violation": ok and abs(run.violation / v - 1) <= SHIFT_TOL,
        "shift": (ok and abs(run.shift / v - 1) <= SHIFT_TOL) if mine else None,
        "interval": (ok and abs(limit - row) <= error) if mine else None,
        "objective": ok and abs(run.objective / exact.objective - 1) <= OBJECTIVE_TOL,
        "vs oracle": (held and beats) if mine else None,
        "no wrong status": ok and run.wrong_at is None,
        "statuses right": ok and run.statuses == truths(case, run.method),
        "warned first": (run.warned is not None and bool(run.warned_finite)) if run.diverged else None,
        "no warning": None if run.diverged else run.warned is None,
    }
