r"""Whether a level is feasible, infeasible, or not settled yet: from the history of its figures, not one value.

The theory says how a level's figures approach their limits. A feasible level above
an infeasible one keeps a violation (and a closest-feasible shift estimate) of about
:math:`\nu\,w_{\text{below},i}/w_{i}`, the ratio of a row's weight on the level below
to a row's weight on this one, and the lag of the level above moves a level's residual
in proportion to the ratio from above. Call those ratios the level's *rates*
:math:`x_{k,i}` (they tend to 0). Over the last half of the run the report fits

.. math:: y_i \approx y_\infty + \textstyle\sum_k b_k\,x_{k,i} + c\,x_{1,i}^2

to the level's largest shift and largest violation (least squares), and takes
:math:`y_\infty` as the limit, with an uncertainty of three standard errors of the
fit (noisy inner solves widen it). Then

- **infeasible**: the limit shift is above ``tol`` beyond its uncertainty by the fit
  over the window, the fit over its newer half puts it above ``tol`` too (a law the
  figures do not follow yet gives the two different limits; the newer half's fit
  uses the first rate only), the median of the shifts over the window
  is above ``tol`` too, and so is the limit violation beyond its uncertainty (on an
  infeasible level both tend to the level's optimal shift; a feasible level under
  a noisy inner loop can keep a shift estimate above ``tol``, the noise of its
  boundary rows, while its violation falls to 0 at some updates), and the shift
  holds as a standing verdict's must (below: it does not fall from the window's
  older half to its newer half the way a feasible level's lag falls with its
  rates; a feasible level whose lag follows another law, the objective's pull on
  the lowest level or the lag of a level further up, falls faster than its shift
  could if it were infeasible);
- **feasible**: the limit shift and the limit violation are both below ``tol``
  beyond their uncertainties, by both fits (the current violation may still be above
  it: it falls with the rate), or the medians of the shifts and violations over the window
  are below ``tol`` and the limit shift is not above it beyond its uncertainty
  (noisy inner solves, whose spikes the medians ignore: the figures are there already);
- **not settled**: neither can be said yet (fewer than 5 points in the window, too
  noisy, or a limit near ``tol``);
- **unknown**: no figures (no update yet, no rows at the last one, or figures that
  are not finite).

A verdict, once reached at an update, stands where the rule reads "not settled" while
the window's medians agree with it (:func:`stands`): one spike of a stochastic inner
loop widens the fit's uncertainty for half a run, but not the medians, so the status
no longer flickers. A feasible verdict stands while the medians of the shifts and
violations are within ``tol``; an infeasible one while the median shift of the window's
newer half is above ``tol`` and has not fallen further than a feasible level's lag
would: a lag, which a fit can take for infeasibility, falls with the level's rates, to
:math:`r` of its median from one half of the window to the next; the shift must keep
:math:`\sqrt r` of it, and at most 0.9 (made to stand on the median alone, a wrong early
verdict on the quickstart's cap lasted 13 updates; with the trend condition 2, against 1
without standing verdicts; with 0.9 alone, an infeasible band falling from 0.55 toward
its 0.3 lapsed after a spike).
Neither stands where the fits contradict it: a feasible verdict lapses once the fit over
the window and the fit over its newer half both put a limit above ``tol`` beyond its
uncertainty (a level whose violation was 0 while a level above lagged, and rises as
that lag closes), an infeasible one once every fit puts both limits below ``tol``.
A verdict that lapsed does not come back until the rule reaches it again. The limits
printed beside a status are the current fit's. "Unknown" always shows.

This is a heuristic built on the theory's asymptotics, not a theorem: a level whose
figures follow another law than :math:`y_\infty + b x_i` over the window can be
misread; the limits and their uncertainties are printed beside the current values so
that a reader can judge. When the rate stops changing (constant penalties on every
level, or a single level) the fit degenerates to "has the value stopped changing", the
uncertainty being the spread over the window. The pull of the objective, which fades
like :math:`1/\sum_j\gamma_j` on the lowest level, is not modelled: over half a run it
changes too little to extrapolate from, and on an infeasible level it is small beside
the shift; a feasible lowest level reads feasible once its figures stop moving below
``tol``.
"""

from __future__ import annotations

import math
import operator
import statistics
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from .state import OuterState

__all__ = [
    "VERDICTS",
    "Decision",
    "Limit",
    "Point",
    "Status",
    "decide",
    "frozen_decisions",
    "history_decisions",
    "keep",
    "limit",
    "limits",
    "observe",
    "stands",
]

Status = Literal["feasible", "infeasible", "not settled", "unknown"]
VERDICTS = ("feasible", "infeasible")  # the rule's verdicts (one stands while the window's medians agree: stands)

SPREAD = 3.0  # the uncertainty is this many standard errors of the fitted limit
MIN_POINTS = 3  # for a fit
VERDICT_POINTS = 5  # for a verdict: a window of fewer points can follow the law's early transient
DISTINCT = 1e-3  # a fit's column must differ from the span of the columns before it by this part of its norm
HOLDS = 0.9  # the most of the older half's median shift that an infeasible verdict needs kept (_holding)
REACH = 2.0  # a verdict's limit lies at most this many times the window's spread beyond its last value


@dataclass(frozen=True)
class Point:
    r"""One level's figures at one outer update.

    Attributes:
        iteration: The outer iteration the update ended (1 for the first update).
        rates: The level's rates :math:`x_i` in the inner loop that produced the figures: the ratio of row weights
            to the level below and from the level above, where there is one (:func:`lexalm.weights.level_rates`).
        shift: The level's largest shift estimate over the rows given.
        violation: The level's largest violation over the rows given.
    """

    iteration: int
    rates: tuple[float, ...]
    shift: float
    violation: float


@dataclass(frozen=True)
class Limit:
    """A fitted limit and its uncertainty (``inf``: not determined)."""

    value: float
    error: float

    @property
    def upper(self) -> float:
        return self.value + self.error

    @property
    def lower(self) -> float:
        return self.value - self.error


Decision = tuple[Status, Limit, Limit]
"""A level's status, its limit shift and its limit violation (:func:`decide`)."""


def limit(rates: Sequence[Sequence[float]], y: Sequence[float]) -> Limit:
    r"""The limit of ``y`` as every rate tends to 0: least squares :math:`y \approx a + \sum_k b_k x_k + c\,x_1^2`.

    A column enters only if the points tell it apart from the columns before it (the intercept first): its part
    outside their span is more than :data:`DISTINCT` of its norm. A rate that barely moves over the points, or one
    proportional to another, is left out, so the intercept is never traded against a near-constant column. The
    quadratic term of the first rate comes in from two points of slack on. Never below 0. When no rate enters,
    the limit is the last value and its uncertainty the points' spread (has the value stopped changing?).

    Example:
        >>> from lexalm.status import limit
        >>> lim = limit([[1.0], [0.5], [0.25]], [3.0, 2.0, 1.5])   # y = 1 + 2x exactly
        >>> round(lim.value, 9), round(lim.error, 9)
        (1.0, 0.0)
    """
    return limits(rates, [y])[0]


def limits(rates: Sequence[Sequence[float]], ys: Sequence[Sequence[float]]) -> list[Limit]:
    """:func:`limit` of each of ``ys`` over the same ``rates``: the columns are chosen once, from the rates.

    Plain float64 arithmetic on the host (a window holds at most about 72 points and 4 columns): an outer update
    fits every level's window twice, and tensors this small would cost more to dispatch than to compute.
    """
    n = len(ys[0])
    if n < MIN_POINTS:
        return [Limit(max(y[-1], 0.0) if n else math.nan, math.inf) for y in ys]
    candidates = []
    for column in zip(*rates, strict=True):  # well-scaled: in [-1, 1]
        scale = max(max(map(abs, column)), 1e-300)
        candidates.append([v / scale for v in column])
    if candidates and n >= len(candidates) + 4:
        candidates.append([v * v for v in candidates[0]])
    columns, basis = [[1.0] * n], [[1.0 / math.sqrt(n)] * n]
    for c in candidates:  # Gram-Schmidt: the part of c outside the span of the columns taken
        rest = list(c)
        for q in basis:
            dot = _dot(q, rest)
            rest = [r - dot * v for r, v in zip(rest, q, strict=True)]
        left = math.sqrt(_dot(rest, rest))
        if left > DISTINCT * math.sqrt(_dot(c, c)):
            columns.append(c)
            basis.append([r / left for r in rest])
    if len(columns) == 1:
        return [Limit(max(y[-1], 0.0), max(abs(yi - y[-1]) for yi in y)) for y in ys]
    out = []
    for y, (value, se) in zip(ys, _fit(columns, ys), strict=True):
        floor = 1e-12 * max(map(abs, y))  # rounding: exact fits stay exact
        out.append(Limit(max(value, 0.0), SPREAD * se + floor))
    return out


def _dot(a: Sequence[float], b: Sequence[float]) -> float:
    return sum(map(operator.mul, a, b))


def _fit(columns: list[list[float]], ys: Sequence[Sequence[float]]) -> list[tuple[float, float]]:
    r"""Least squares on the full-rank columns (the intercept's first) for each of ``ys``: the intercept and its
    standard error, :math:`\hat\beta = (A^\top A)^{-1} A^\top y`, :math:`\operatorname{se} = (\hat\sigma^2
    [(A^\top A)^{-1}]_{00})^{1/2}`."""
    inverse = _inverse([[_dot(a, b) for b in columns] for a in columns])
    dof = len(columns[0]) - len(columns)
    out = []
    for y in ys:
        aty = [_dot(a, y) for a in columns]
        coef = [_dot(row, aty) for row in inverse]
        rest = list(y)
        for c, a in zip(coef, columns, strict=True):
            rest = [r - c * v for r, v in zip(rest, a, strict=True)]
        sq = _dot(rest, rest)
        out.append((coef[0], math.sqrt(max((sq / dof if dof > 0 else math.inf) * inverse[0][0], 0.0))))
    return out


def _inverse(g: list[list[float]]) -> list[list[float]]:
    """The inverse of a small symmetric positive definite matrix (Gauss-Jordan, partial pivoting)."""
    k = len(g)
    m = [[*row, *(1.0 if i == j else 0.0 for j in range(k))] for i, row in enumerate(g)]
    for col in range(k):
        pivot = max(range(col, k), key=lambda r: abs(m[r][col]))
        m[col], m[pivot] = m[pivot], m[col]
        top = m[col][col]
        m[col] = [v / top for v in m[col]]
        for r in range(k):
            if r != col and m[r][col] != 0.0:
                factor = m[r][col]
                m[r] = [v - factor * w for v, w in zip(m[r], m[col], strict=True)]
    return [row[k:] for row in m]


def window(points: Sequence[Point]) -> Sequence[Point]:
    """The points the fit uses: those of the last half of the run (at least the last :data:`MIN_POINTS`)."""
    if not points:
        return points
    last = points[-1].iteration
    half = [p for p in points if p.iteration >= last / 2]
    return half if len(half) >= MIN_POINTS else points[-MIN_POINTS:]


def keep(points: Sequence[Point]) -> tuple[Point, ...]:
    """The points worth keeping for later fits: the last half of the run, thinned to at most about 72.

    Later windows start later, so earlier points are never needed again. Inside, the last 8 points are kept and
    the others at multiples of a power-of-two step that grows with the run (a point kept at one step stays kept
    at the next), so a run of any length holds a bounded history.
    """
    if not points:
        return ()
    last = points[-1].iteration
    step = 1 << max(0, int(math.log2(max(last / 64, 1))))
    kept = [p for p in points if p.iteration >= last / 2 and (p.iteration % step == 0 or p.iteration > last - 8)]
    return tuple(kept)


def decide(points: Sequence[Point], tol: float) -> tuple[Status, Limit, Limit]:
    """A level's status, limit shift and limit violation from its history (the newest point last).

    Example:
        >>> from lexalm.status import Point, decide
        >>> rates = [(1 / (3 * (i + 1)),) for i in range(12)]
        >>> feasible = [Point(i + 1, r, 2 * r[0], 2 * r[0]) for i, r in enumerate(rates)]   # -> 0
        >>> decide(feasible, 1e-3)[0]
        'feasible'
        >>> infeasible = [Point(i + 1, r, 2.0 - r[0], 2.0 - r[0]) for i, r in enumerate(rates)]   # -> 2
        >>> status, shift, _ = decide(infeasible, 1e-3)
        >>> status, round(shift.value, 9)
        ('infeasible', 2.0)
    """
    nan = Limit(math.nan, math.inf)
    if not points:
        return "unknown", nan, nan
    last = points[-1]
    if not (math.isfinite(last.shift) and math.isfinite(last.violation)):
        return "unknown", nan, nan
    use = window(points)
    if len(use) < VERDICT_POINTS:
        shift, violation = _limits(use)
        return "not settled", shift, violation
    newer = use[len(use) // 2 :]  # the window's newer half: a fit that the data follow agrees with itself there
    shift, violation = _limits(use)
    shift_new, violation_new = _limits(newer, first_rate=True)
    recent_shift = statistics.median(p.shift for p in use)  # robust to the spikes of stochastic inner solves
    recent_violation = statistics.median(p.violation for p in use)
    shifts, violations = [p.shift for p in use], [p.violation for p in use]
    above = shift.lower > tol and violation.lower > tol and shift_new.value > tol and recent_shift > tol
    if above and _reached(shift, shifts) and _holding(use):
        return "infeasible", shift, violation
    settling = (  # falls below tol
        max(shift.upper, violation.upper, shift_new.upper, violation_new.upper) <= tol
        and _reached(shift, shifts)
        and _reached(violation, violations)
    )
    there = recent_shift <= tol and recent_violation <= tol and shift.lower <= tol  # below tol already
    if settling or there:
        return "feasible", shift, violation
    return "not settled", shift, violation


def stands(verdict: str, points: Sequence[Point], tol: float) -> bool:
    """Whether an earlier verdict still stands where :func:`decide` reads "not settled".

    A feasible one while the medians of the window's shifts and violations are at most ``tol`` (the figures are
    there already), unless the fits over the window and over its newer half both put a limit above ``tol``
    beyond its uncertainty. An infeasible one, unless every fit puts both limits below ``tol``, while the median
    shift of the window's newer half is above ``tol`` and keeps enough of the older half's (:func:`_holding`):
    an infeasible level's shift tends to a positive limit, while a feasible level's lag
    above ``tol``, which can look the same to a fit, falls with its rates.
    """
    use = window(points)
    if verdict not in VERDICTS or len(use) < VERDICT_POINTS:
        return False
    newer = use[len(use) // 2 :]
    fits, fits_new = _limits(use), _limits(newer, first_rate=True)  # as in decide: a verdict needs both
    if verdict == "feasible":
        medians = max(statistics.median(p.shift for p in use), statistics.median(p.violation for p in use))
        contradicted = max(f.lower for f in fits) > tol and max(f.lower for f in fits_new) > tol
        return medians <= tol and not contradicted
    contradicted = max(f.upper for f in (*fits, *fits_new)) <= tol
    return statistics.median(p.shift for p in newer) > tol and _holding(use) and not contradicted


def _holding(use: Sequence[Point]) -> bool:
    r"""Whether the median shift of the window's newer half keeps enough of the older half's for infeasibility.

    A feasible level's lag falls with its rates: from one half of the window to the next by at most about
    :math:`r`, the largest ratio of a rate's newer median to its older one (the slowest rate). An infeasible
    level's shift tends to a positive limit and falls by less (approaching its limit from above). The shift must
    keep :math:`\min(0.9, \sqrt r)` of its median (:data:`HOLDS`; the geometric middle between falling with the
    slowest rate and not falling), 0.9 for a level without rates.
    """
    older, newer = use[: len(use) // 2], use[len(use) // 2 :]
    falls = []
    for j in range(min(len(p.rates) for p in use)):
        before = statistics.median(p.rates[j] for p in older)
        if before > 0:
            falls.append(statistics.median(p.rates[j] for p in newer) / before)
    part = min(HOLDS, math.sqrt(max(falls))) if falls else HOLDS
    return statistics.median(p.shift for p in newer) >= part * statistics.median(p.shift for p in older)


def _reached(fit: Limit, y: Sequence[float]) -> bool:
    r"""Whether the fitted limit lies within :data:`REACH` times the window's spread of its last value.

    Along the law :math:`y \approx y_\infty + b\,x` with rates falling at least like :math:`1/i` over a window of
    the run's last half, the way left to the limit, :math:`b\,x_{last}`, is at most about the way the window came,
    :math:`b\,(x_{first} - x_{last})`. A limit much further than that is the fit extrapolating a jump of the last
    points (a stochastic inner loop's), not a trend the window shows.
    """
    spread = max(y) - min(y)
    return abs(fit.value - y[-1]) <= REACH * spread + 1e-12 * max(abs(v) for v in y)


def _limits(points: Sequence[Point], first_rate: bool = False) -> tuple[Limit, Limit]:
    x = [p.rates[:1] if first_rate else p.rates for p in points]
    shift, violation = limits(x, [[p.shift for p in points], [p.violation for p in points]])
    return shift, violation


# ---------------------------------------------------------------------- the rule over an ALM's levels
def observe(history: tuple[Point, ...], verdict: str, point: Point | None, tol: float) -> tuple[tuple[Point, ...], str]:
    """A level's history and standing verdict after an update that gave it ``point`` (``None``: no rows of it, which
    changes nothing): the point kept (:func:`keep`), a verdict :func:`decide` reaches taken, one that no longer
    :func:`stands` dropped (``""``; a verdict that lapsed does not come back until the rule reaches it again)."""
    if point is None:
        return history, verdict
    history = keep((*history, point))
    status = decide(history, tol)[0]
    if status in VERDICTS:
        return history, status
    return history, verdict if stands(verdict, history, tol) else ""


def history_decisions(outer: OuterState, levels: Sequence[Sequence[str]], tol: float) -> list[Decision]:
    """Each level's status and limits by :func:`decide` over its history (unknown: no rows at the last update);
    where the rule reads "not settled", the level's verdict, if it still stood at the last update. The rule of a
    method whose levels are all in force (the paper's)."""
    out: list[Decision] = []
    for k, level in enumerate(levels):
        history = outer.history[k] if k < len(outer.history) else ()
        if not outer.given(level):
            history = ()
        elif not history:  # figures without a history (a format-1 checkpoint): the rule starts over from them
            figures = [outer.figures[n].floats() for n in level if outer.figures[n].rows > 0]
            shift, violation = max(f.shift_max for f in figures), max(f.violation_max for f in figures)
            history = (Point(outer.iteration, (), shift, violation),)
        status, shift_limit, violation_limit = decide(history, tol)
        verdict = outer.verdicts[k] if k < len(outer.verdicts) else ""  # standing, as of the update
        out.append((verdict if status == "not settled" and verdict else status, shift_limit, violation_limit))  # type: ignore[arg-type]
    return out


def frozen_decisions(
    outer: OuterState,
    levels: Sequence[Sequence[str]],
    stage: int,
    frozen: Sequence[float],
    spreads: Mapping[int, float],
    capped: Collection[int],
    tol: float,
) -> list[Decision]:
    """Each level's status from its frozen shift, for a method that finds the levels' shifts one at a time.

    Args:
        outer: The outer state (the last update's figures).
        levels: The block names per level.
        stage: The first level whose shift is not frozen yet (``len(levels)``: all are).
        frozen: Each frozen level's largest frozen row shift (2-norm of a row), for the levels before ``stage``.
        spreads: The uncertainty a level's freeze left its shift (a calm window's spread), where there is one.
        capped: The levels frozen on a cap: how far from settled their shift is, is not known.
        tol: The tolerance.

    A frozen level is infeasible if its frozen shift is above ``tol`` by more than its uncertainty (the larger of
    its spread and how far the current figures' largest shift moved from it), feasible if below by as much, else
    not settled; a level not yet frozen is not settled; one without rows at the last update unknown.
    """
    out: list[Decision] = []
    for k, level in enumerate(levels):
        if outer.iteration == 0 or not outer.given(level):
            out.append(decide((), tol))
            continue
        figures = [outer.figures[n].floats() for n in level]
        now = Limit(max(f.shift_max for f in figures), math.inf)
        if k >= stage:
            out.append(("not settled", now, Limit(max(f.violation_max for f in figures), math.inf)))
        elif k in capped:
            out.append(("not settled", Limit(frozen[k], math.inf), Limit(frozen[k], math.inf)))
        else:
            shift = Limit(frozen[k], max(abs(now.value - frozen[k]), spreads.get(k, 0.0)))
            status: Status = "not settled"
            if shift.lower > tol or shift.upper <= tol:
                status = "infeasible" if shift.lower > tol else "feasible"
            out.append((status, shift, shift))
    return out
