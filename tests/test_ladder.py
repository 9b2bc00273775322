"""The default's inexact regime (lexalm.methods.ladder) the way users run it, against hand-computed and closed-form
answers: each level weighted for itself (penalties by hand), the iterates the same under any reduction, the
certificate's ratio on an infeasible and on a pushed feasible level, and a cap over a floor under Adam with rows by
index whose answer is known in closed form."""

from __future__ import annotations

import math

import pytest
import torch

from lexalm import ConstraintBlock, HierarchicalALM, Ladder, ShiftAware, cones


def _blocks(reduction: str, rows: int = 8, dtype: torch.dtype = torch.float32) -> list[ConstraintBlock]:
    kw = {"reduction": reduction, "dtype": dtype}
    return [ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(rows,), **kw),
            ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(1,), **kw)]  # fmt: skip


def test_a_level_s_penalty_does_not_depend_on_the_rows_of_the_levels_above():
    """A row of level k weighs 30 * 10^-k / N_k in the sum form: a one-row level gets 3 under a cap of 8 rows or of
    2000 (the old default gave it 15 / 2000 under the larger: each of its rows weighed like one row above)."""
    for rows in (8, 2000):
        x = torch.zeros(rows, requires_grad=True)
        alm = HierarchicalALM(torch.optim.Adam([x], lr=0.01), _blocks("mean", rows))
        assert alm.penalty("floor") == pytest.approx(3.0) and alm.penalty("cap") == pytest.approx(30.0)


@pytest.mark.parametrize("reduction, cap, floor", [("mean", 30.0, 3.0), ("sum", 30.0 / 8, 3.0),
                                                   ("uniform", 30.0, 3.0 * 8)])  # fmt: skip
def test_a_block_s_penalty_makes_up_for_its_reduction(reduction, cap, floor):
    """Under "sum" a row weighs its penalty (so 30 / 8 for the cap's 8 rows); under "uniform" the penalty over the
    ALM's most rows (8), so the one-row floor needs 3 * 8."""
    x = torch.zeros(8, requires_grad=True)
    alm = HierarchicalALM(torch.optim.Adam([x], lr=0.01), _blocks(reduction))
    assert (alm.penalty("cap"), alm.penalty("floor")) == (pytest.approx(cap), pytest.approx(floor))


def _three_levels(growth: float) -> tuple[torch.Tensor, HierarchicalALM]:
    x = torch.zeros(8, requires_grad=True)
    blocks = [ConstraintBlock("top", cones.Nonpositive(), priority=0, shape=(8,)),
              ConstraintBlock("mid", cones.Nonpositive(), priority=1, shape=(2,)),
              ConstraintBlock("low", cones.Nonnegative(), priority=2, shape=(1,))]  # fmt: skip
    return x, HierarchicalALM(torch.optim.Adam([x], lr=0.01), blocks, method=ShiftAware(inexact=Ladder(growth=growth)))


def _updates(x: torch.Tensor, alm: HierarchicalALM, n: int) -> None:
    for _ in range(n):  # (no Lagrangian: no probe, so no level is certified or held)
        alm.update_multipliers({"top": x.detach(), "mid": x.detach()[:2], "low": x.detach()[:1] - 1})


@pytest.mark.parametrize("growth", [1.0, 0.5])
def test_a_growing_ladder_raises_each_level_by_the_iterations_to_the_levels_below_it(growth):
    """Level k of N at outer iteration i: 30 * 10^-k * (1 + i)^(growth (N - 1 - k)); after 3 updates of 3 levels with
    growth 1, the top 30 * 16 = 480, the middle 3 * 4 = 12, the lowest 0.3 as at the start: a row's weight over a row
    above shrinks as 1 / (10 (1 + i)^growth), never inverting."""
    x, alm = _three_levels(growth)
    assert [alm.penalty(n) for n in ("top", "mid", "low")] == pytest.approx([30.0, 3.0, 0.3])
    _updates(x, alm, 3)
    want = [30.0 * 4 ** (2 * growth), 3.0 * 4**growth, 0.3]
    assert [alm.penalty(n) for n in ("top", "mid", "low")] == pytest.approx(want)
    assert repr(alm.method.inexact) == f"Ladder(penalty=30, ratio=10, growth={growth:g})"


def test_a_ladder_without_growth_keeps_its_penalties_and_its_earlier_settings():
    """growth=0 (the default): the same penalties at every update, and the settings of state dicts written before the
    option (no "growth" key), so that they still load."""
    x, alm = _three_levels(0.0)
    _updates(x, alm, 3)
    assert [alm.penalty(n) for n in ("top", "mid", "low")] == pytest.approx([30.0, 3.0, 0.3])
    assert "growth" not in Ladder().settings() and Ladder(growth=1).settings()["growth"] == 1.0
    state = alm.state_dict()
    _, fresh = _three_levels(0.0)
    fresh.load_state_dict(state)
    _, grown = _three_levels(1.0)
    with pytest.raises(ValueError, match=r"ran with other settings.*growth"):
        grown.load_state_dict(state)


def _capfloor(
    reduction: str, outer: int = 12, steps: int = 100, dtype: torch.dtype = torch.float64, restart: bool = True
):
    """x in R^8 under Adam: x <= 0 (priority 0) over sum(x) >= 4 (priority 1), objective ||x - 1||^2 / 16: the answer
    x = 0, the floor's least violation 4."""
    torch.manual_seed(0)
    x = (torch.randn(8, dtype=dtype) * 0.1).requires_grad_(True)
    method = ShiftAware(inexact=Ladder(restart=restart))
    alm = HierarchicalALM(torch.optim.Adam([x], lr=0.01), _blocks(reduction, dtype=dtype), method=method)
    for _ in range(outer):
        for _ in range(steps):
            alm.zero_grad()
            alm.lagrangian((x - 1).square().sum() / 16, {"cap": x, "floor": (x.sum() - 4).reshape(1)}).backward()
            alm.step()
        alm.update_multipliers({"cap": x.detach(), "floor": (x.detach().sum() - 4).reshape(1)})
    return x.detach(), alm


def test_the_iterates_do_not_depend_on_the_blocks_reductions():
    """The same problem with every block averaged, summed or uniform: the same iterates (float64, to round-off)."""
    x_mean, _ = _capfloor("mean")
    for reduction in ("sum", "uniform"):
        x, _ = _capfloor(reduction)
        assert float((x - x_mean).abs().max()) <= 1e-9, reduction


@pytest.mark.parametrize("restart", [True, False], ids=["restarted", "warm"])
def test_a_floor_over_a_cap_is_certified_held_and_shifted_away(restart):
    """Float32 Adam, 30 x 100: the floor's violation is stationary given the cap (kappa small), the cap's is not (it
    is only pushed): the floor is certified, held and shifted, certified again where its enlarged set still misses (a
    hold cut short reads the shift low), and ends within 10% of its least violation 4; the cap is never read
    infeasible and ends within 0.03 (4 = 8 x 0.5: what the floor asked of each row at first). Warm
    (restart=False), the second shift also read low left the cap at 0.037 on every row, the floor's miss only its
    share of what the ALM split: now the cap giving way certifies the floor again, and the cap ends at 0.021."""
    statuses = []
    x, alm = _capfloor("mean", outer=30, dtype=torch.float32, restart=restart)
    for k in range(1, 31):
        _, run = _capfloor("mean", outer=k, dtype=torch.float32, restart=restart) if k in (5, 10, 20) else (None, None)
        if run is not None:
            statuses.append(run.report().levels[0].status)
    assert "infeasible" not in statuses
    freezes = [(k, why) for k, _, why in alm.method_state.ladder.freezes]
    assert freezes and set(freezes) == {(1, "certified")}
    assert float(x.max()) <= 0.03
    report = alm.report()
    assert report.levels[0].status != "infeasible" and report.levels[1].status == "infeasible"
    assert report.levels[1].shift_norm == pytest.approx(4.0, rel=0.1)


def _capfloor_across_the_freeze(seed: int, given: int, restart: bool) -> tuple[float, float, list[float], float]:
    """x in R^8, objective mean (x - y)^2 / 2 with y in [0.5, 1.5], x <= 0 (priority 0) over x >= b > 0 (priority 1) on
    every row (x* = 0, the floor's least violation ||b||); Adam, 30 x 100, each update given ``given`` random rows of
    both by index. Returns how far the freeze moved the Lagrangian's gradient at the iterate and the constraints' part
    of that gradient before it (both max abs), the cap's largest violation at each update from the freeze on, and
    max(y)."""
    g = torch.Generator().manual_seed(seed)
    y, b = torch.rand(8, generator=g) + 0.5, torch.rand(8, generator=g) + 0.5
    x = torch.zeros(8, requires_grad=True)
    alm = HierarchicalALM(torch.optim.Adam([x], lr=0.02), [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(8,)),
        ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(8,))],
        method=ShiftAware(inexact=Ladder(restart=restart)))  # fmt: skip

    def gradient() -> torch.Tensor:
        x.grad = None
        alm.lagrangian(0.5 * (x - y).square().mean(), {"cap": x, "floor": x - b}).backward()
        return x.grad.clone()  # type: ignore[union-attr]

    moved = pull = math.nan
    caps: list[float] = []
    for _ in range(30):
        for _ in range(100):
            alm.zero_grad()
            alm.lagrangian(0.5 * (x - y).square().mean(), {"cap": x, "floor": x - b}).backward()
            alm.step()
        before, shifted = gradient(), alm.method_state.ladder.levels[1].shifted
        idx = torch.randperm(8, generator=g)[:given].sort().values
        alm.update_multipliers({"cap": (x.detach()[idx], idx), "floor": ((x.detach() - b)[idx], idx)})
        if not shifted and alm.method_state.ladder.levels[1].shifted:  # this update froze the floor
            moved = float((gradient() - before).abs().max())
            pull = float((before - (x.detach() - y) / 8).abs().max())
        if alm.method_state.ladder.levels[1].shifted:
            caps.append(float(x.detach().max()))
    return moved, pull, caps, float(y.max())


@pytest.mark.parametrize("seed, given", [(0, 8), (1, 8), (0, 4), (3, 4)])
def test_a_warm_freeze_keeps_the_pull_the_hold_balanced(seed, given):
    """Ladder(restart=False): at the freeze the floor's multipliers become those an update gives, lambda - gamma s, and
    the cap keeps its own: the Lagrangian's gradient at the iterate moves by the margin's part of the floor's pull
    only (measured 0.017-0.025 against a constraints' part of 0.15-0.17), and the cap the hold brought to x* stays
    there (largest violation after the freeze 2e-5 to 2e-3)."""
    moved, pull, caps, _ = _capfloor_across_the_freeze(seed, given, restart=False)
    assert caps, "the floor was never frozen"
    assert moved <= 0.2 * pull
    assert max(caps) <= 1e-2


@pytest.mark.parametrize("seed, given", [(0, 8), (0, 4)])
def test_the_default_freeze_starts_the_multipliers_again(seed, given):
    """The default (restart=True): both levels' multipliers start again at 0, so the gradient moves by the whole
    constraints' part and the next inner loop solves the cap's term alone, x = y / (1 + 30) (a row weighs 1/8 in the
    objective, 30/8 in the cap): the cap's largest violation right after the freeze is max(y) / 31."""
    moved, pull, caps, top = _capfloor_across_the_freeze(seed, given, restart=True)
    assert moved == pytest.approx(pull, rel=0.02)
    assert caps[1] == pytest.approx(top / 31, rel=0.02)


@pytest.mark.filterwarnings("ignore:ShiftAware.*no gradients")
def test_a_warm_ladder_is_a_setting_of_its_own():
    """restart=False is in the settings (a state dict of one refuses the other, naming it) and in the repr; the default
    has no "restart" key, so earlier state dicts load; a value other than a bool is refused."""
    assert "restart" not in Ladder().settings() and Ladder(restart=False).settings()["restart"] is False
    assert repr(Ladder(restart=False)) == "Ladder(penalty=30, ratio=10, restart=False)"
    x = torch.zeros(8, requires_grad=True)
    warm = HierarchicalALM(torch.optim.Adam([x], lr=0.01), _blocks("mean"),
                           method=ShiftAware(inexact=Ladder(restart=False)))  # fmt: skip
    warm.update_multipliers({"cap": x.detach(), "floor": (x.detach().sum() - 4).reshape(1)})
    default = HierarchicalALM(torch.optim.Adam([x], lr=0.01), _blocks("mean"))
    with pytest.raises(ValueError, match=r"ran with other settings.*restart"):
        default.load_state_dict(warm.state_dict())
    with pytest.raises(TypeError, match="restart must be True or False"):
        Ladder(restart=0)  # type: ignore[arg-type]


def test_the_certificate_reads_a_pushed_feasible_level_as_not_stationary():
    """At a point where the floor pushes the cap (x > 0): the cap's ratio is of order 1 (nothing above it balances
    its violation), the floor's near 0 (the cap's rows balance it), over the probes of four Lagrangians."""
    ladder = Ladder()
    x = torch.full((8,), 0.3, requires_grad=True)
    alm = HierarchicalALM(torch.optim.Adam([x], lr=0.01), _blocks("mean"), method=ladder)
    with torch.no_grad():
        alm.update_multipliers({"cap": x.detach(), "floor": (x.detach().sum() - 4).reshape(1)})  # (multipliers)
    for _ in range(4):
        alm.lagrangian((x - 1).square().sum() / 16, {"cap": x, "floor": (x.sum() - 4).reshape(1)})
    cap, floor = alm._probe.kappas.tolist()  # (the shell keeps what the method measured: no public reader)
    assert cap >= 0.5 and floor <= 0.05


def test_a_bit_identical_window_is_a_stalled_solver_not_a_calm_one():
    """With a window of 2, a level whose estimate's norm repeats exactly (float32 LBFGS repeating its iterate) is not
    certified however stationary it reads; one that moves a little is."""
    from lexalm.methods.ladder_state import LevelState

    ladder = Ladder(window=2)
    stalled = LevelState(norms=(0.5, 0.5), kappas=(0.0, 0.0))
    assert not ladder._certified(stalled, 1e-3, 0.0)  # (the rule is private: no public reader of a level's window)
    assert ladder._certified(LevelState(norms=(0.5, 0.501), kappas=(0.0, 0.0)), 1e-3, 0.0)


def test_no_probe_is_taken_without_gradients():
    x = torch.zeros(8, requires_grad=True)
    alm = HierarchicalALM(torch.optim.Adam([x], lr=0.01), _blocks("mean"))
    with torch.no_grad():
        alm.lagrangian(x.sum(), {"cap": x, "floor": (x.sum() - 4).reshape(1)})
    assert alm._probe is None
    alm.lagrangian(x.sum(), {"cap": x, "floor": (x.sum() - 4).reshape(1)})
    assert alm._probe is not None and alm._probe.calls == 1


def test_bad_ladder_settings_name_what_is_wrong():
    for kw, what in (({"ratio": 0.5}, "ratio"), ({"hold": 5, "hold_max": 3}, "hold_max"), ({"ema": 1.5}, "ema"),
                     ({"eta": -1.0}, "eta"), ({"growth": -1.0}, "growth"),
                     ({"growth": math.inf}, "growth")):  # fmt: skip
        with pytest.raises((ValueError, TypeError), match=what):
            Ladder(**kw)
    with pytest.raises(TypeError, match=r"inexact must be a lexalm\.Ladder"):
        ShiftAware(inexact=0.1)  # type: ignore[arg-type]


def test_indexed_updates_under_adam_reach_the_closed_form_answer():
    """x in R^32, objective mean (x - y)^2 / 2, x <= 0 (priority 0) over x_r >= b_r on 8 rows (priority 1, b > 0):
    x* = min(y, 0) off the floor's rows and 0 on them, the floor's least violation ||b||. Every outer update is
    given 16 random rows of each block by index: the floor is certified with no wrong status, its violation within
    10% of ||b||, the cap within 0.05 (the indexed budget: a row's multiplier moves at half the updates)."""
    g = torch.Generator().manual_seed(1)
    y, b = torch.randn(32, generator=g), torch.rand(8, generator=g) + 0.5
    on = torch.arange(8) * 4
    x = torch.zeros(32, requires_grad=True)
    alm = HierarchicalALM(torch.optim.Adam([x], lr=0.02), [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(32,)),
        ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(8,))])  # fmt: skip
    wrong = []
    for _ in range(30):
        for _ in range(100):
            alm.zero_grad()
            alm.lagrangian(0.5 * (x - y).square().mean(), {"cap": x, "floor": x[on] - b}).backward()
            alm.step()
        idx, fidx = torch.randperm(32, generator=g)[:16].sort().values, torch.randperm(8, generator=g)[:4].sort().values
        alm.update_multipliers({"cap": (x.detach()[idx], idx), "floor": ((x.detach()[on] - b)[fidx], fidx)})
        wrong.append(alm.report().levels[0].status == "infeasible")
    assert not any(wrong)
    assert float(x.detach().max()) <= 0.05
    assert float((b - x.detach()[on]).clamp(min=0).norm()) == pytest.approx(float(b.norm()), rel=0.1)
    assert [lv.status for lv in alm.report().levels][1] == "infeasible"
    assert math.isfinite(alm.report().levels[1].shift_limit)


def _mean_over_floor(seed: int, lo: float, optimizer: str, outer: int = 30, steps: int = 100):
    """x in R^50, objective 0.05 mean over a minibatch of (x - c)^2; mean(x) = 1 (priority 0) over x >= lo on every
    row (priority 1), its rows given to the Lagrangian by index, 10 a step (a per-sample constraint under
    minibatches); every row given at an update. lo = 1.5: infeasible, the answer x = 1 (by symmetry), the floor's
    least violation 0.5 sqrt(50); lo = 0.8: feasible. Returns x, the ALM and each update's statuses."""
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(50, generator=g) * 2
    x = torch.zeros(50, requires_grad=True)
    opt = torch.optim.Adam([x], lr=0.02) if optimizer == "adam" else torch.optim.SGD([x], lr=0.01, momentum=0.9)
    alm = HierarchicalALM(opt, [ConstraintBlock("mean", cones.Zero(), priority=0, shape=(1,)),
                                ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(50,))])  # fmt: skip
    statuses = []
    for _ in range(outer):
        for _ in range(steps):
            idx = torch.randperm(50, generator=g)[:10]
            alm.zero_grad()
            alm.lagrangian(0.05 * (x[idx] - c[idx]).square().mean(),
                           {"mean": (x.mean() - 1).reshape(1), "floor": (x[idx] - lo, idx)}).backward()  # fmt: skip
            alm.step()
        with torch.no_grad():
            alm.update_multipliers({"mean": (x.mean() - 1).reshape(1), "floor": x - lo})
        statuses.append([lv.status for lv in alm.report().levels])
    return x.detach(), alm, statuses


@pytest.mark.parametrize("seed, optimizer", [(0, "adam"), (1, "adam"), (0, "sgd"), (1, "sgd")])
def test_a_per_sample_floor_given_by_index_in_the_lagrangian_is_certified(seed, optimizer):
    """A minibatch's pull of the floor is an estimate of the level's, and its sampling variance (about 0.45 in kappa
    at 10 of 50 rows) hid the stationarity: the floor was never certified, the multipliers of both levels grew and
    mean(x) ended 4e-2 from 1. With the variance taken away and the pulls of 16 Lagrangians read (the mean, above,
    is given whole): certified by update 6, mean(x) within 1e-3, the floor's violation within 7% of 0.5 sqrt(50)
    (4% is the enlarged set's margin). Measured on seeds 0-3 under both optimizers: certified on 6 of 8 (seed 3 not
    within 30 updates, reading not settled: its x spreads, and the level's ratio stays 0.1-0.2)."""
    x, _, statuses = _mean_over_floor(seed, 1.5, optimizer)
    assert statuses[-1] == ["feasible", "infeasible"]
    assert all(s[0] != "infeasible" for s in statuses)
    assert abs(float(x.mean()) - 1) <= 1e-3
    assert float((1.5 - x).clamp(min=0).norm()) == pytest.approx(0.5 * math.sqrt(50), rel=0.07)


@pytest.mark.parametrize("seed, optimizer", [(0, "adam"), (2, "sgd")])
def test_a_feasible_per_sample_floor_given_by_index_is_never_read_infeasible(seed, optimizer):
    """The same with x >= 0.8 (feasible): taking the sampling variance away must not make the floor, pushed by the
    objective and not balanced by the mean, look stationary: never "infeasible", never frozen."""
    _, alm, statuses = _mean_over_floor(seed, 0.8, optimizer)
    assert all("infeasible" not in s for s in statuses)
    assert not alm.method_state.ladder.freezes


def test_an_inner_loop_shorter_than_the_probes_is_still_read():
    """Two Lagrangians an update (fewer than the probes' four): the probe completes at the update with what it read,
    and the floor over the cap (the capfloor problem above) is certified and shifted (before, never: no ratio)."""
    _, alm = _capfloor("mean", outer=40, steps=2, dtype=torch.float32)
    assert [k for k, _, _ in alm.method_state.ladder.freezes][:1] == [1]
    assert alm.report().levels[1].status == "infeasible"


@pytest.mark.parametrize("row", [(), (3,)], ids=["scalar rows", "rows of 3"])
def test_a_level_s_evidence_after_an_update_is_that_of_the_tables_it_writes(row):
    """The Ladder reads a level's evidence (rows seen, its estimates' 2-norm and largest row norm) after an update
    from the tables as they stand and the update's chunks, without copying the tables: the same figures, to the bit,
    as those of the tables written row by row here (a first update, rows by index in parts, every row by a
    permutation, a dense chunk, and none)."""
    from lexalm.chunks import ChunkResult
    from lexalm.methods.ladder import evidence
    from lexalm.problem import Problem
    from lexalm.report import RowStats
    from lexalm.tables import Tables, Write

    n, g = 50, torch.Generator().manual_seed(0)
    blocks = [ConstraintBlock(b, cones.Zero()) for b in ("a", "b")]  # (no shape=: no table before a first update)
    kinds = ("multipliers", "estimates", "seen")
    problem, tables = Problem(blocks), Tables({b.name: b for b in blocks}, torch.device("cpu"), kinds)
    est, seen = {b: torch.zeros(n, *row) for b in "ab"}, {b: torch.zeros(n, *row) for b in "ab"}  # the truth
    allocated = False
    parts = [torch.randperm(n, generator=g)[:20], None, torch.randperm(n, generator=g)]
    for step, updates in enumerate([{"a": [parts[0]]}, {"a": [torch.arange(30, 40), torch.arange(5)], "b": [None]},
                                    {"a": [parts[2]], "b": [parts[0]]}, {}]):  # fmt: skip
        given = {}
        for b, indices in updates.items():
            given[b] = []
            for index in indices:
                values = torch.randn(n if index is None else index.numel(), *row, generator=g)
                at = slice(None) if index is None else index
                est[b][at], seen[b][at] = values, 1.0
                stats = RowStats.of(values, values)
                given[b].append(ChunkResult(index, values, stats, estimate=values))
        shapes = [Write.allocate("multipliers", b, (n, *row)) for b in "ab"]  # (as the update's view knows them)
        found = evidence(problem, tables.preview(shapes), ("a", "b"), given)
        if not given and not allocated:
            assert found.coverage == 0.0
        norms = torch.cat([(est[b] if not row else est[b].norm(dim=1)).abs().double() for b in "ab"])
        want_seen = sum(int(seen[b].reshape(n, -1)[:, 0].sum()) for b in "ab")
        assert found.coverage == want_seen / (2 * n), step
        assert found.top == float(norms.amax()), step
        assert found.norm == math.sqrt(sum(float(norms[k * n : (k + 1) * n].square().sum()) for k in range(2))), step
        writes = [w for b, chunks in given.items() for c in chunks
                  for w in (Write.allocate("estimates", b, (n, *row)), Write.rows("estimates", b, c.index, c.estimate),
                            Write.allocate("seen", b, (n, *row)),
                            Write.rows("seen", b, c.index, torch.ones_like(c.estimate)))]  # fmt: skip
        tables.apply([*shapes, *writes])
        allocated = allocated or bool(writes)
