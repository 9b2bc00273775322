r"""Ladder: every level in force from the first update, each weighted for itself; infeasibility certified, then
shifted away (the inexact regime of the default, :class:`~lexalm.methods.shift.ShiftAware`).

Under Adam or SGD on minibatches no inner solve is exact, and a method that decides one level at a time, from one
update's numbers, decides too late or wrongly. Here every level is an ALM constraint from the start:

- **Each level weighted for itself.** A row of level :math:`k` weighs :math:`\rho_k/N_k` in the Lagrangian's sum
  form, :math:`N_k` the level's rows, :math:`\rho_k = \rho_0 r^{-k} u` (a fixed ladder, ``penalty`` :math:`\rho_0`,
  ``ratio`` :math:`r`, :math:`u = (10^{-3}/\text{tol})^2` the units): the penalty a block gets makes up for its
  ``reduction`` (mean, sum or uniform give the same iterates) and no level's strength depends on how many rows the
  levels above it have. The weights never invert.
- **Evidence per row.** Each row's Chiche-Gilbert shift estimate :math:`c - P_{\mathcal K}(c-\lambda/\gamma)` is kept
  in a table, averaged over the updates that gave the row (``ema``); a row not given at an update is no evidence of
  it, and a level is read only once ``coverage`` of its rows were seen (all of them for "feasible").
- **Infeasibility certified by two tests**: its violation *stationary given the levels above* on the last
  ``probes`` updates (:math:`\kappa\le` ``eta``, :mod:`lexalm.methods.certificate`: a feasible level that is only
  pushed by a level below reads :math:`\kappa` of order 1), and its estimates' norm above ``floor`` tol and calm over
  ``window`` updates (within :math:`\max(\text{rtol}\cdot\text{mean}, \text{tol})`; with ``window`` of 2 or more,
  never bit-identical: a stalled solver is no evidence. At the default window of 1 the stationarity test carries
  that: a solver stopped short of a stationary point reads :math:`\kappa` of order 1). The ratio is measured in
  the first :data:`PROBES` Lagrangians after each update, where the residuals have their graph (a few backward passes
  each; none under ``torch.compile``, ``torch.func`` or ``no_grad``; under ``torch.distributed`` of every rank's rows
  together); a level given only some of its rows (a minibatch by index) has its pull's sampling variance taken away
  (:func:`~lexalm.methods.certificate.sampling_variance`), and its pull read in :data:`MORE` where the levels above
  are given all their rows (whose pushes are then the same rows at every call).
- **Held, then shifted.** A certified level's multipliers are held (the levels above, at the top rung's penalty,
  catch up the lag its growing push gave them) for at least ``hold`` updates and until every level above is quiet
  (its estimates within ``quiet`` tol, all rows seen), at most ``hold_max``; then its set becomes
  :math:`\operatorname{dist}(c_r,\mathcal K)\le(1+\text{margin})\lVert\hat s_r\rVert`
  (:class:`~lexalm.cones.Enlarged`), :math:`\hat s` its estimates, and its multipliers and those of the levels above
  start again at 0: a fresh ALM on a feasible problem, whose multipliers stay bounded (``restart=False`` keeps them
  warm instead: the frozen level's become those an update would give it, the levels above keep theirs, and a level
  above giving way certifies a stationary shifted level again). One level is held at a time, the highest certified
  first. A shifted level is certified again where its enlarged set still misses by more than ``rtol`` of its shift (a
  hold cut short by ``hold_max`` reads the shift low): its shift then grows by what it misses, its own multipliers
  start again and the levels above keep theirs.

Statuses: a shifted level "infeasible" (its largest frozen row shift above tol beyond its uncertainty: how far its
estimate still moved at the end of its hold, what its enlarged set still misses, and, once the levels above are
quiet and the last update gave all its rows, how far its largest row violation is from that shift: on the enlarged
set the violation is then a second estimate of it, and a frozen average lags); another level "feasible" once
every row was seen and its estimates and the last update's violation are within ``quiet`` tol, else "not settled".
Nothing here is proved beyond the ALM's convergence on the feasible problem once every infeasible level is shifted by
its exact shift; the thresholds and the hold are the prototype study's
(``shared/reference/stochastic-default-study.md``),
measured in ``benchmarks/practical.py``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .. import cones
from .. import functional as F
from .._checks import bounded_int, flag, positive_finite
from ..chunks import ChunkResult
from ..cones import ConvexSet, Enlarged, row_norms
from ..method import Advance, Method, View
from ..multipliers import Checked, put_rows
from ..problem import Problem
from ..report import Freeze, MethodInfo, RowStats
from ..residuals import Rows
from ..status import Decision, Limit, Status, decide
from ..tables import TablesView, Write
from ..weights import row_weight, table_rows
from .certificate import BUDGET, COLUMNS, Probe, Pushes, Sample, flat_grad, row_columns
from .evidence import largest_shift
from .ladder_state import LadderState, LevelState

if TYPE_CHECKING:
    from ..distributed import Sync

__all__ = ["MORE", "PROBES", "Evidence", "Ladder", "LadderState", "unit"]

PROBES = 4  # the Lagrangians of an inner loop whose rows' pulls and pushes a probe reads (minibatches: more pushes)
MORE = 16  # the Lagrangians whose pulls it reads of a level given in part under levels given whole (less variance)


def unit(view: View) -> float:
    r"""The penalties' unit :math:`u = (10^{-3}/\text{tol})^2`: residuals and tolerance scaled together by
    :math:`\sigma` scale every penalty by :math:`1/\sigma^2`, which leaves the iterates unchanged."""
    return (1e-3 / view.feasibility_tol) ** 2


@dataclass(frozen=True)
class Evidence:
    """What a level's tables say: the part of its rows seen, its estimates' 2-norm and largest row norm."""

    coverage: float
    norm: float
    top: float

    def quiet(self, bound: float) -> bool:
        return self.coverage >= 1.0 and self.top <= bound


def evidence(
    problem: Problem, tables: TablesView, level: Sequence[str], given: Mapping[str, Sequence[ChunkResult]] | None = None
) -> Evidence:
    """A level's :class:`Evidence` from its ``estimates`` and ``seen`` tables (a level of no rows: all seen, 0), as
    they would be with ``given``'s estimates written and their rows seen: read from the tables as they stand, none
    copied (the same figures as those of the tables written)."""
    rows = seen = 0
    sq = top = 0.0
    for n in level:
        shape = tables.shape(n)
        count = 0 if shape is None else table_rows(problem.blocks[n], shape)
        rows += count
        chunks = [c for c in (given or {}).get(n, ()) if c.estimate is not None]
        read = _written_norms(tables, n, count, chunks) if count else None
        if read is None:
            continue
        norms, flags = read
        seen += flags
        top = max(top, float(norms.amax()))
        sq += float(norms.square_().sum())
    return Evidence(seen / rows if rows else 1.0, math.sqrt(sq), top)


def _written_norms(
    tables: TablesView, name: str, count: int, chunks: Sequence[ChunkResult]
) -> tuple[Tensor, int] | None:
    """A block's estimates' row norms (float64, in table order) and how many of its rows were seen, after ``chunks``
    (of distinct rows, as an update's are) are written; ``None``: no estimate at all."""
    est, flags = tables.values("estimates", name), tables.values("seen", name)
    column = None if flags is None else flags.reshape(count, -1)[:, 0]
    if not chunks:
        return None if est is None or column is None else (row_norms(est).double(), int(column.sum()))
    whole = sum(count if c.index is None else c.index.numel() for c in chunks) == count  # (every row written)
    device = chunks[0].multipliers.device
    norms = torch.zeros(count, dtype=torch.float64, device=device) if whole or est is None else row_norms(est).double()
    seen = count if whole else 0 if column is None else int(column.sum())
    for c in chunks:
        new = row_norms(c.estimate).double()  # type: ignore[arg-type]
        if c.index is None:
            norms = new
            continue
        if not whole:
            seen += c.index.numel() if column is None else int((column.index_select(0, c.index) == 0).sum())
        put_rows(norms, c.index, new)
    return norms, seen


class Ladder(Method[LadderState]):
    r"""Every level in force, each weighted for itself; infeasible levels certified, held and shifted away (see the
    module text).

    Args:
        penalty, ratio: The ladder :math:`\rho_k = \text{penalty}\cdot\text{ratio}^{-k}` (in units of :math:`u`) of a
            level's mean over its own rows. 30 is a measured compromise: 100 held the levels above a little more
            often in ``benchmarks/practical.py`` (8 against 7 of 36 runs, ``--loops adam sgd-lo lbfgs32 adam+idx
            --seeds 0``), and took the toy car's steering away (off road in 27% of its 13 s rollouts against 0%,
            ``python -m examples.toy_car --seed 0 --methods lexalm`` and its ``lanes``); both measured with this
            default set to 100 here (``benchmarks/practical.py --ladder penalty=100`` now sets it; the toy car's
            command does not).
        window, rtol, floor: The calm window: ``window`` norms within ``max(rtol * mean, tol)``, the mean above
            ``floor * tol``.
        eta, probes: The stationarity test: :math:`\kappa\le` ``eta`` at the last ``probes`` probes.
        hold, hold_max: A certified level is held at least ``hold`` updates and until the levels above are quiet, at
            most ``hold_max``.
        quiet: Within ``quiet * tol``: a level above is quiet, an open level reads feasible.
        margin: How much more than its frozen shift a shifted level may violate a row by.
        ema: The weight of a row's earlier estimate in its table's average.
        coverage: The part of a level's rows seen before its calm window counts.
        growth: The ladder's ratio grows over outer iterations :math:`i`, :math:`\rho_k(i) = \rho_k
            (1+i)^{g(N-1-k)}` for :math:`N` levels, the lowest's constant: the weight of a row over a row above tends
            to 0 (the paper's Theorem 1), which holds the levels above more tightly under Adam but makes a fixed step
            (SGD) unstable sooner. 0 (the default): a fixed ladder. Measured in ``docs/source/theory.rst``.
        restart: At a freeze the frozen level's multipliers and, the first time, those above start again at 0 (the
            default). ``False``: its own become those an update gives it, the levels above keep theirs, and a level
            above giving way certifies a stationary shifted level again (``docs/source/theory.rst``).
    """

    name = "Ladder"
    schedules = False
    tables = ("shifts", "estimates", "seen")
    probes = True

    def __init__(
        self, *, penalty: float = 30.0, ratio: float = 10.0, window: int = 1, rtol: float = 0.05,
        floor: float = 10.0, eta: float = 0.1, probes: int = 2, hold: int = 3, hold_max: int = 9,
        quiet: float = 10.0, margin: float = 0.04, ema: float = 0.5, coverage: float = 0.9, growth: float = 0.0,
        restart: bool = True,
    ) -> None:  # fmt: skip
        self.penalty, self.ratio = positive_finite(penalty, "penalty"), positive_finite(ratio, "ratio")
        self.window, self.probe_count = bounded_int(window, "window", 1), bounded_int(probes, "probes", 1)
        self.hold, self.hold_max = bounded_int(hold, "hold", 1), bounded_int(hold_max, "hold_max", 1)
        if self.ratio < 1 or self.hold_max < self.hold:
            raise ValueError(f"ratio must be >= 1 (the weights never invert) and hold_max >= hold, got "
                             f"ratio={ratio!r}, hold={hold!r}, hold_max={hold_max!r}")  # fmt: skip
        self.rtol, self.floor, self.eta = (positive_finite(v, k) for k, v in (("rtol", rtol), ("floor", floor),
                                                                              ("eta", eta)))  # fmt: skip
        self.quiet, self.margin = positive_finite(quiet, "quiet"), positive_finite(margin, "margin")
        self.ema, self.coverage = _fraction(ema, "ema"), _fraction(coverage, "coverage")
        self.growth = positive_finite(growth, "growth") if growth != 0 else 0.0
        self.restart = flag(restart, "restart")

    def settings(self) -> dict[str, Any]:
        keys = ("penalty", "ratio", "window", "rtol", "floor", "eta", "probe_count", "hold", "hold_max", "quiet",
                "margin", "ema", "coverage", *("growth",) * bool(self.growth), *("restart",) * (not self.restart),
                )  # fmt: skip
        return {k: getattr(self, k) for k in keys}  # (growth and restart only where set: earlier state dicts load)

    def __repr__(self) -> str:
        more = (f", growth={self.growth:g}" if self.growth else "") + ("" if self.restart else ", restart=False")
        return f"Ladder(penalty={self.penalty:g}, ratio={self.ratio:g}{more})"

    # ------------------------------------------------------------------ the Lagrangian
    def initial(self, problem: Problem) -> LadderState:
        return LadderState(tuple(LevelState() for _ in problem.levels))

    def in_force(self, view: View, state: LadderState, penalties: Mapping[str, float]) -> dict[str, float]:
        """A block's penalty: a row of level :math:`k` weighs :math:`\\rho_k u/N_k` in the sum form, whatever its
        block's reduction (the penalty divided by what one of its rows weighs per unit penalty under it,
        :func:`lexalm.weights.row_weight`); while a level is held, the levels above it have the top rung's
        :math:`\\rho_0` (feasible constraints catching up the lag its push gave them: never above the top level's
        weight, so the weights never invert), each times :math:`(1+i)^{g(N-1-\\text{rung})}` (``growth``)."""
        problem, u = view.problem, unit(view)
        rows = {n: _rows(view, n) for n in problem.blocks}
        reference = max(1, *rows.values())
        held = next((k for k, s in enumerate(state.levels) if s.phase == "hold"), -1)
        out, grow, last = {}, 1.0 + view.outer.iteration, len(problem.levels) - 1
        for n in penalties:
            k = problem.level_of[n]
            level_rows = max(1, sum(rows[m] for m in problem.levels[k]))
            per_unit = row_weight(problem.blocks[n], 1.0, max(rows[n], 1), reference)
            rung = 0 if k < held else k  # the levels above a held one catch up at the top rung
            out[n] = (
                self.penalty * self.ratio**-rung * grow ** (self.growth * (last - rung)) * u / (level_rows * per_unit)
            )
        return out

    def term(self, view: View, state: LadderState, name: str, rows: Rows) -> Tensor:
        lam = view.tables.gather("multipliers", name, rows)
        cone, gamma = self._set(view, state, name, rows), view.penalties.tensors[name]
        return F.penalty_term(rows.values, lam, gamma, cone, view.problem.reduction(name))

    def evaluate(self, view: View, state: LadderState, name: str, rows: Rows) -> ChunkResult:
        """The rows' new multipliers (held: kept), their shift estimates averaged with the table's where seen before
        (a shifted level's: what its enlarged set still misses), and their figures."""
        phase = state.level(view.problem.level_of[name]).phase
        block, gamma = view.problem.blocks[name], view.penalties.tensors[name]
        lam = view.tables.gather("multipliers", name, rows)
        with torch.no_grad():
            c, cone = rows.values.detach(), self._set(view, state, name, rows)
            held = phase == "hold"
            step = F.multiplier_step(c, lam, gamma, cone)
            new = lam.to(block.dtype, copy=True) if held else step.multipliers.to(block.dtype)
            estimate = step.shift.to(block.dtype)
            old, seen = view.tables.gather("estimates", name, rows), view.tables.gather("seen", name, rows)
            estimate = torch.where(seen > 0, self.ema * old + (1 - self.ema) * estimate, estimate)
            shifted = state.level(view.problem.level_of[name]).shifted
            shift = view.tables.gather("shifts", name, rows) + estimate if shifted else estimate
            return ChunkResult(rows.index, new, RowStats.of(block.cone.displacement(c), shift), estimate=estimate)

    def probe(
        self, view: View, state: LadderState, rows: Mapping[str, Rows], before: Probe | None, sync: Sync | None = None
    ) -> Probe | None:
        """The pulls of the open levels and the pushes of the rows above them at one Lagrangian's rows, added to
        ``before`` (the first :data:`PROBES` Lagrangians of an inner loop, so that a minibatch's rows are not the only
        pushes seen; up to :data:`MORE` the pulls of the levels given only some of their rows under levels given all
        of theirs, whose sampling variance falls as the calls grow); complete with each open level's
        :math:`\\kappa` at the last (every rank's, under ``sync``; or at the update, :meth:`conclude`). ``None``
        where nothing is open or has a gradient."""
        if before is not None and before.kappas is not None:
            return before
        calls = before.calls if before is not None else 0
        params = [p for p in view.parameters() if p.requires_grad]
        part = _in_part(view, rows, sync)
        live = [k for k, level in enumerate(view.problem.levels) if any(_live(rows.get(n)) for n in level)]
        open_ = [k for k in live if state.level(k).phase == "open" and (calls < PROBES or (
                 k in before.samples and not any(part[:k])))]  # type: ignore[union-attr]  # fmt: skip
        size = sum(p.numel() for p in params)
        limit = max(1, min(COLUMNS, BUDGET // max(1, size)))
        if not params or not open_:  # (past the first calls: nothing more to read)
            done = before is not None and calls >= PROBES
            return before.complete(len(view.problem.levels), sync, limit) if done else before  # type: ignore[union-attr]
        above = [n for j in live if j < max(open_) for n in view.problem.levels[j] if _live(rows.get(n))]
        sets = {n: self._set(view, state, n, rows[n]) for n in above} if calls < PROBES else {}
        pushes = [_pushes(view, rows[n], n, cone, params, limit) for n, cone in sets.items()]
        seed = view.outer.iteration * PROBES + calls if calls < PROBES else 2**32 + view.outer.iteration * MORE + calls
        pulls, samples = {}, {}
        for k in open_:
            noise = flat_grad(self._pull(view, state, rows, k, seed), params)
            pull = flat_grad(self._pull(view, state, rows, k, None), params)
            if part[k]:  # an estimate of the level's pull: its sampling variance is taken away
                given, whole = _given(view, rows, k)
                samples[k] = Sample(pull, noise.clone(), given, given / whole)
            noise = noise if sync is None else sync.mean_(noise)  # (the union's: each row's sign its own)
            pulls[k] = (pull, float(noise.square().sum()))
        probe = (before or Probe()).add(pulls, pushes, size, limit, samples)
        more = [k for k in samples if not any(part[:k])]  # (the pushes kept from the first calls: the same rows)
        done = probe.calls >= MORE or (probe.calls >= PROBES and not more)
        return probe.complete(len(view.problem.levels), sync, limit) if done else probe

    def conclude(self, view: View, state: LadderState, probe: Probe | None, sync: Sync | None = None) -> Probe | None:
        """A probe cut short by the update (an inner loop of fewer Lagrangians) completed with what it read."""
        if probe is None or probe.kappas is not None:
            return probe
        limit = max(1, min(COLUMNS, BUDGET // max(1, probe.columns.shape[0])))  # type: ignore[union-attr]
        return probe.complete(len(view.problem.levels), sync, limit)

    def _pull(self, view: View, state: LadderState, rows: Mapping[str, Rows], k: int, seed: int | None) -> Tensor:
        r""":math:`\sum_r w_r\langle d_r, c_r\rangle` over level ``k``'s rows (:math:`d` detached, each row's sign
        random where a ``seed`` is given), :math:`w` making it the level's mean over all its rows: its gradient is
        :math:`J^\top d`."""
        problem, total = view.problem, []
        level_rows = max(1, sum(_rows(view, n) for n in problem.levels[k]))
        for n in problem.levels[k]:
            r = rows.get(n)
            if not _live(r):
                continue
            c = r.values  # type: ignore[union-attr]
            d = self._set(view, state, n, r).displacement(c.detach())  # type: ignore[arg-type]
            if seed is not None:  # each row's sign a hash of its number and the seed: the same on every rank
                flip = _mixed(_keys(view, n, r), seed) & 1  # type: ignore[arg-type]
                d = d * (2 * flip - 1).to(d.device, d.dtype).reshape(-1, *[1] * (c.ndim - 1))
            total.append((d * c).sum() * (table_rows(problem.blocks[n], r.shape) / (r.count * level_rows)))  # type: ignore[union-attr]
        return torch.stack(total).sum()

    def _set(self, view: View, state: LadderState, name: str, rows: Rows) -> ConvexSet:
        """A block's set in force: its cone, or for a shifted level the cone enlarged by its rows' frozen shift
        norms times 1 + margin."""
        cone = view.problem.blocks[name].cone
        if not state.level(view.problem.level_of[name]).shifted:
            return cone
        shift = view.tables.gather("shifts", name, rows)
        return Enlarged(cone, (row_norms(shift) if shift.ndim else shift.abs()) * (1 + self.margin))

    # ------------------------------------------------------------------ advance
    def advance(
        self, view: View, state: LadderState, results: Mapping[str, list[ChunkResult]], gradient: Tensor | None
    ) -> Advance[LadderState]:
        """Keep the rows' estimates; add each level's norm and probe to its evidence; hold the highest certified
        level, or freeze the held one once the levels above are quiet."""
        problem, tol = view.problem, view.feasibility_tol
        writes = [w for n, chunks in results.items() for c in chunks if c.estimate is not None
                  for w in (Write.allocate("estimates", n, view.tables.shape(n)),  # type: ignore[arg-type]
                            Write.rows("estimates", n, c.index, c.estimate),
                            Write.allocate("seen", n, view.tables.shape(n)),  # type: ignore[arg-type]
                            Write.rows("seen", n, c.index, torch.ones_like(c.estimate)))]  # fmt: skip
        tables = view.tables.then(writes)  # (read only where a level is frozen)
        found = [evidence(problem, view.tables, level, results) for level in problem.levels]
        levels = [self._observed(state.level(k), found[k], view.probe, k) for k in range(len(problem.levels))]
        held = next((k for k, s in enumerate(levels) if s.phase == "hold"), None)
        if held is not None:
            count = levels[held].held + 1
            quiet = all(found[j].quiet(self.quiet * tol) for j in range(held))
            if (count >= self.hold and quiet) or count >= self.hold_max:
                return self._freeze(view, tables, state, levels, held, writes)
            levels[held] = replace(levels[held], held=count)
        else:
            for k, s in enumerate(levels):
                again = not self.restart and _giving(s, found[:k], self.quiet * tol, self.probe_count, self.eta)
                if again or self._certified(s, tol, _shift_norm(view.tables, problem.levels[k]) if s.shifted else 0.0):
                    levels[k] = replace(s, phase="hold", held=0, norms=())
                    break
        return Advance(replace(state, levels=tuple(levels)), tuple(writes))

    def _observed(self, s: LevelState, found: Evidence, probe: Any, k: int) -> LevelState:
        """An open level's window and probes after an update; a held level's norms over its hold."""
        if s.phase == "hold" and found.coverage >= self.coverage:
            return replace(s, norms=(*s.norms, found.norm))
        if s.phase != "open":
            return s
        norms = (*s.norms, found.norm)[-self.window :] if found.coverage >= self.coverage else s.norms
        kappas = probe.kappas if isinstance(probe, Probe) else None
        kappa = float(kappas[k]) if kappas is not None and k < kappas.numel() else math.nan
        kappas = (*s.kappas, kappa)[-self.probe_count :] if math.isfinite(kappa) else s.kappas
        return replace(s, norms=norms, kappas=kappas)

    def _certified(self, s: LevelState, tol: float, shift: float) -> bool:
        """Whether an open level is certified infeasible: its window calm, above ``floor`` tol (a shifted level's
        miss also above ``rtol`` of its ``shift``'s norm: the margin covers less) and not stalled, and its violation
        stationary at its last probes."""
        if s.phase != "open" or len(s.norms) < self.window or len(s.kappas) < self.probe_count:
            return False
        mean, spread = sum(s.norms) / len(s.norms), max(s.norms) - min(s.norms)
        stalled = len(s.norms) > 1 and spread == 0.0  # bit-identical: a solver that stopped moving, not a calm one
        calm = spread <= max(self.rtol * mean, tol) and mean > max(self.floor * tol, self.rtol * shift) and not stalled
        return calm and max(s.kappas) <= self.eta

    def _freeze(
        self, view: View, tables: TablesView, state: LadderState, levels: list[LevelState], k: int, writes: list[Write]
    ) -> Advance[LadderState]:
        """Level ``k``'s estimates become its frozen shifts (a shifted level's are added to them), the multipliers are
        :func:`_restarted`'s, and its evidence starts again (the other levels' averages follow their rows from here)."""
        problem, more = view.problem, []
        for n in problem.levels[k]:
            est, before = tables.values("estimates", n), tables.values("shifts", n)
            if est is not None:  # (a shifted level's estimates are what its enlarged set still misses)
                shift = _refined(est, before if levels[k].shifted else None, self.restart)
                more += [Write.allocate("shifts", n, tables.shape(n)), Write.rows("shifts", n, None, shift)]  # type: ignore[arg-type]
        more += _restarted(view, tables, k, not levels[k].shifted, self.restart)
        for n in problem.levels[k]:  # its estimates now measure what its enlarged set misses: they start again
            more += [Write.load("estimates", n, Checked(None, None)), Write.load("seen", n, Checked(None, None))]
        held = levels[k].norms
        spread = abs(held[-1] - held[-2]) if len(held) > 1 else 0.0  # how far it still moved at the end of the hold
        levels = [replace(s, norms=(), kappas=()) for s in levels]
        levels[k] = replace(levels[k], phase="open", shifted=True, held=0, spread=spread)
        freezes = (*state.freezes, (k, view.outer.iteration, "certified"))
        return Advance(LadderState(tuple(levels), freezes), (*writes, *more))

    # ------------------------------------------------------------------ the report
    def decisions(self, view: View, state: LadderState) -> list[Decision]:
        """A shifted level by its frozen shift; another by its tables and the last update's figures."""
        problem, outer, tol = view.problem, view.outer, view.feasibility_tol
        out: list[Decision] = []
        found_all = [evidence(problem, view.tables, level) for level in problem.levels]
        for k, level in enumerate(problem.levels):
            if outer.iteration == 0 or not outer.given(level):
                out.append(decide((), tol))
                continue
            s, found = state.level(k), found_all[k]
            figures = [outer.figures[n].floats() for n in level]
            violation = max(f.violation_max for f in figures)
            whole = all(outer.figures[n].rows == _rows(view, n) for n in level)
            if s.shifted:
                # its frozen shift, give or take how far it still moved, what its enlarged set still misses and, once
                # the levels above are quiet, how far its violation (then a second estimate of it) is from it
                top = largest_shift(view.tables, level)
                settled = whole and all(f.quiet(self.quiet * tol) for f in found_all[:k])
                off = abs(violation - top) if settled else 0.0
                shift = Limit(top, s.spread + found.top + off)
                status: Status = "infeasible" if shift.lower > tol else "feasible" if shift.upper <= tol else (
                    "not settled")  # fmt: skip
                out.append((status, shift, shift))
                continue
            bound = self.quiet * tol
            feasible = found.quiet(bound) and (violation <= bound or not whole)
            error = bound if feasible else math.inf  # (read within quiet * tol, or no estimate)
            out.append(("feasible" if feasible else "not settled", Limit(found.top, error), Limit(violation, error)))
        return out

    def info(self, view: View, state: LadderState) -> MethodInfo:
        held = [k for k, s in enumerate(state.levels) if s.phase == "hold"]
        frozen = [k for k, s in enumerate(state.levels) if s.shifted]
        phase = "every level in force" + (f"; level {held[0]} certified infeasible, held while the levels above catch "
                                          "up" if held else "")  # fmt: skip
        phase += f"; levels {frozen} shifted by their frozen least violations" if frozen else ""
        freezes = tuple(Freeze(k, i, why) for k, i, why in state.freezes)
        return MethodInfo(phase, held[0] if held else None, "inexact", freezes, self.name)


def _restarted(view: View, tables: TablesView, k: int, first: bool, restart: bool) -> list[Write]:
    r"""The multipliers a freeze of level ``k`` writes (``tables``: after the update's writes). ``restart``: its own
    and, the ``first`` time (a refinement's push was only what its enlarged set missed), those above start again at 0.
    Else its own become :math:`\lambda-\gamma\hat s` (:func:`~lexalm.functional.multipliers_from_shift`, its
    estimates :math:`\hat s`) and the levels above keep theirs."""
    out = []
    for n, j in view.problem.level_of.items():
        lam, est = tables.values("multipliers", n), tables.values("estimates", n)
        if lam is None or j > k or (j < k and not (first and restart)):
            continue
        if restart:
            out.append(Write.rows("multipliers", n, None, torch.zeros_like(lam)))
        elif est is not None:
            warm = F.multipliers_from_shift(lam, est, view.penalties.tensors[n]).to(lam.dtype)
            out.append(Write.rows("multipliers", n, None, warm))
    return out


def _giving(s: LevelState, above: Sequence[Evidence], bound: float, probes: int, eta: float) -> bool:
    """Warm (``restart=False``): whether a shifted level is certified again because a level above gives way (not
    quiet) while it is stationary at its last ``probes``: the shifted problem still infeasible, its rest split by the
    penalties, the level's own miss only its share."""
    stationary = s.phase == "open" and s.shifted and len(s.kappas) >= probes and max(s.kappas) <= eta
    return stationary and not all(found.quiet(bound) for found in above)


def _refined(est: Tensor, before: Tensor | None, restart: bool) -> Tensor:
    """A frozen level's shifts: its estimates, or a shifted level's ``before`` plus what they miss; warm (not
    ``restart``), only the rows that miss outward (along their frozen shift): a row inside its enlarged set reads the
    margin's slack there, which is no miss."""
    if before is None:
        return est.clone()
    if restart:
        return before + est
    out = (est * before).reshape(est.shape[0], -1).sum(1) > 0 if est.ndim else est * before > 0
    return before + torch.where(out.reshape(-1, *[1] * (est.ndim - 1)) if est.ndim else out, est, 0.0)


def _pushes(view: View, rows: Rows, name: str, cone: ConvexSet, params: list[Tensor], limit: int) -> Pushes:
    """The pushes of a block's strongest rows under its set in force ``cone``
    (:func:`~lexalm.methods.certificate.row_columns`), keyed by the block's place among the blocks and the row's
    number."""
    problem = view.problem
    lam = view.tables.gather("multipliers", name, rows).to(rows.values.dtype)
    force = F.penalized_displacement(rows.values.detach(), lam, view.penalties.tensors[name], cone)
    columns, strength, at = row_columns(rows.values, force, params, limit)
    keys = _keys(view, name, rows)[at]
    m = strength.numel()
    free = isinstance(problem.blocks[name].cone, cones.Zero)
    return Pushes(columns, torch.full((m,), problem.level_of[name]), torch.full((m,), free), strength, keys)


def _rows(view: View, name: str) -> int:
    """How many rows a block has (0 before its shape is known)."""
    shape = view.tables.shape(name)
    return 0 if shape is None else table_rows(view.problem.blocks[name], shape)


def _keys(view: View, name: str, rows: Rows) -> Tensor:
    """The rows' numbers among every block's rows (the blocks in order): which row a push or a sign is."""
    offset = sum(_rows(view, n) for n in itertools.takewhile(lambda n: n != name, view.problem.blocks))
    return offset + (torch.arange(rows.count) if rows.index is None else rows.index.cpu())


def _given(view: View, rows: Mapping[str, Rows], k: int) -> tuple[int, int]:
    """How many of level ``k``'s rows a Lagrangian gave, and how many it has."""
    names = view.problem.levels[k]
    return sum(r.count for n in names if _live(r := rows.get(n))), sum(_rows(view, n) for n in names)  # type: ignore[union-attr]


def _in_part(view: View, rows: Mapping[str, Rows], sync: Sync | None) -> list[bool]:
    """Per level, whether a Lagrangian gave only some of its rows (under ``sync``, the ranks' rows together: the same
    on every rank)."""
    given = [_given(view, rows, k) for k in range(len(view.problem.levels))]
    counts = torch.tensor([float(g) for g, _ in given], dtype=torch.float64)
    if sync is not None:
        counts = sync.mean_(counts.to(view.device)).cpu() * sync.world
    return [round(float(c)) < whole for c, (_, whole) in zip(counts, given)]


def _live(rows: Rows | None) -> bool:
    return rows is not None and rows.count > 0 and rows.values.requires_grad


def _fraction(value: float, name: str) -> float:
    value = positive_finite(value, name) if value != 0 else 0.0
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return value


def _shift_norm(tables: TablesView, level: Sequence[str]) -> float:
    """The 2-norm of a level's frozen shifts (0 for none)."""
    shifts = [tables.values("shifts", n) for n in level]
    return math.sqrt(sum(float(t.double().square().sum()) for t in shifts if t is not None))


def _mixed(keys: Tensor, seed: int) -> Tensor:
    """SplitMix64 of each key and the seed (int64, wrapping): bits with no pattern between neighbouring rows (a sign
    pattern that alternated would cancel the pushes of smooth neighbouring rows in Hutchinson's estimate)."""
    golden, mix1, mix2 = (torch.tensor(c, dtype=torch.int64) for c in (_GOLDEN, _MIX1, _MIX2))
    z = keys.long() + torch.tensor(seed, dtype=torch.int64) * golden
    z = (z ^ (z >> 30)) * mix1
    z = (z ^ (z >> 27)) * mix2
    return (z ^ (z >> 31)) >> 33


_GOLDEN, _MIX1, _MIX2 = (c - 2**64 for c in (0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB))
