"""What a user reads of a method: its state (read-only), its info in the report, the status rule of frozen shifts,
and the tolerance fixed at construction. Expected values are worked by hand."""

from __future__ import annotations

import math
import pickle

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, StagedALM, cones
from lexalm.report import Freeze, MethodInfo, RowStats
from lexalm.state import OuterState
from lexalm.status import Point, frozen_decisions, observe


def _stats(violation_max: float, shift_max: float) -> RowStats:
    return RowStats(torch.tensor([violation_max, violation_max, shift_max, shift_max], dtype=torch.float64), 1)


def _outer(shifts: dict[str, float]) -> OuterState:
    return OuterState(7, {n: _stats(s, s) for n, s in shifts.items()})


LEVELS = [["a"], ["b"], ["c"]]


def test_frozen_decisions_read_a_frozen_level_by_its_shift_within_its_uncertainty():
    # level 0 frozen at 0 with the figures at 0: feasible (0 <= tol with no uncertainty); level 1 frozen at 0.5,
    # the figures' shift at 0.52: infeasible with uncertainty 0.02 (0.5 - 0.02 > tol); level 2 still open
    outer = _outer({"a": 0.0, "b": 0.52, "c": 0.3})
    out = frozen_decisions(outer, LEVELS, 2, [0.0, 0.5], {}, (), 1e-3)
    assert [d[0] for d in out] == ["feasible", "infeasible", "not settled"]
    assert out[1][1].value == 0.5 and out[1][1].error == pytest.approx(0.02)
    assert out[2][1].value == 0.3 and math.isinf(out[2][1].error)


def test_frozen_decisions_leave_a_shift_near_tol_or_frozen_on_a_cap_not_settled():
    outer = _outer({"a": 0.0015, "b": 0.4, "c": 0.3})
    # level 0: frozen 0.0015 with a calm spread 0.001 -> [0.0005, 0.0025] straddles tol 1e-3; level 1 capped
    out = frozen_decisions(outer, LEVELS, 3, [0.0015, 0.4, 0.3], {0: 0.001}, {1}, 1e-3)
    assert [d[0] for d in out] == ["not settled", "not settled", "infeasible"]
    assert math.isinf(out[1][1].error)


def test_frozen_decisions_say_unknown_without_rows_at_the_last_update():
    assert [d[0] for d in frozen_decisions(OuterState(), LEVELS, 0, [], {}, (), 1e-3)] == ["unknown"] * 3
    empty = RowStats(torch.zeros(4, dtype=torch.float64), 0)
    outer = OuterState(3, {"a": _stats(0.0, 0.0), "b": empty, "c": _stats(1.0, 1.0)})
    assert [d[0] for d in frozen_decisions(outer, LEVELS, 1, [0.0], {}, (), 1e-3)][1] == "unknown"


def test_observe_keeps_history_unchanged_for_a_level_given_no_rows():
    history = (Point(1, (0.5,), 2.0, 2.0),)
    assert observe(history, "infeasible", None, 1e-3) == (history, "infeasible")


def test_observe_drops_a_verdict_the_window_no_longer_supports():
    # a level read infeasible whose shift then collapses to 0: the infeasible verdict lapses
    points = tuple(Point(i, (1 / (i + 1),), 1.0 if i < 6 else 0.0, 1.0 if i < 6 else 0.0) for i in range(1, 12))
    history, verdict = (), "infeasible"
    for p in points:
        history, verdict = observe(history, verdict, p, 1e-3)
    assert verdict != "infeasible"


def _two_levels(**kw):
    x = torch.zeros(2, requires_grad=True)
    blocks = [ConstraintBlock("a", cones.Nonpositive(), priority=0, shape=(1,)),
              ConstraintBlock("b", cones.Nonnegative(), priority=1, shape=(1,))]  # fmt: skip
    return x, HierarchicalALM(torch.optim.Adam([x], lr=0.05), blocks, **kw)


def _residuals(x):  # x0 + x1 <= 1 over x0 + x1 >= 2: level 1 infeasible by exactly 1
    return {"a": (x[0] + x[1] - 1).reshape(1), "b": (x[0] + x[1] - 2).reshape(1)}


def _train(x, alm, outer=30):
    for _ in range(outer):
        for _ in range(100):
            alm.zero_grad()
            alm.lagrangian((x - 3).square().sum(), _residuals(x)).backward()
            alm.step()
        alm.update_multipliers(_residuals(x.detach()))


def test_the_default_reports_where_it_stands():
    x, alm = _two_levels()
    assert alm.report().info == MethodInfo("every level in force", None, "inexact", (), "ShiftAware")
    _train(x, alm)
    info = alm.report().info
    assert info.regime == "inexact" and info.open_level is None  # nothing held at the end
    assert [(f.level, f.why) for f in info.freezes] == [(1, "certified")]  # level 1 (infeasible by 1) shifted away
    assert info.freezes == tuple(Freeze(k, i, why) for k, i, why in alm.method_state.ladder.freezes)
    flat = alm.report().to_dict()
    assert "method/open_level" not in flat and flat["method/exact_regime"] == 0.0
    assert flat["method/level1/frozen_at"] == float(info.freezes[0].iteration)
    text = str(alm.report())
    assert "ShiftAware (inexact regime): every level in force; levels [1] shifted by their frozen least" in text
    assert f"level 1 frozen at outer iteration {info.freezes[0].iteration}: infeasible" in text


def test_the_paper_method_reports_no_info():
    x, alm = _two_levels(method=IALM())
    _train(x, alm, 3)
    assert alm.report().info is None and alm.method_state is None
    assert not any(k.startswith("method/") for k in alm.report().to_dict())


def test_staged_alm_says_which_stage_it_is_in():
    x = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    blocks = [ConstraintBlock("a", cones.Nonpositive(), priority=0, shape=(1,), dtype=torch.float64),
              ConstraintBlock("b", cones.Nonnegative(), priority=1, shape=(1,), dtype=torch.float64)]  # fmt: skip
    alm = StagedALM(torch.optim.SGD([x], lr=0.1), blocks)
    info = alm.report().info
    assert info.phase == "stage 0: level 0's least violation being found" and info.open_level == 0


def test_a_write_of_feasibility_tol_is_refused_changing_nothing():
    _, alm = _two_levels(feasibility_tol=1e-2)
    before = alm.penalty("a")
    with pytest.raises(AttributeError, match=r"feasibility_tol is fixed at construction \(0.01\)"):
        alm.feasibility_tol = 1e-3
    assert alm.feasibility_tol == 1e-2 and alm.penalty("a") == before


def test_a_pickled_alm_keeps_its_tolerance():
    _, alm = _two_levels(feasibility_tol=1e-2)
    assert pickle.loads(pickle.dumps(alm)).feasibility_tol == 1e-2
